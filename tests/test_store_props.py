"""Property test: for random schemas, episodes and deltas, gather equals a plain-numpy reference."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tempsample_rs.store import Store, StoreWriter

DTYPES = [
    *("float16", "float32", "float64", "int8", "int16", "int32", "int64"),
    *("uint8", "uint16", "uint32", "uint64", "bool"),
]


def random_array(rng: np.random.Generator, dtype: str, shape: tuple) -> np.ndarray:
    if dtype == "bool":
        return rng.integers(0, 2, shape).astype(bool)
    if dtype.startswith("float"):
        return rng.standard_normal(shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, shape, dtype=dtype, endpoint=True)


@st.composite
def stores(draw):
    n_features = draw(st.integers(1, 3))
    features = {}
    for i in range(n_features):
        shape = draw(st.lists(st.integers(1, 4), min_size=0, max_size=2))
        features[f"f{i}.x"] = {"dtype": draw(st.sampled_from(DTYPES)), "shape": shape}
    lengths = draw(st.lists(st.integers(1, 9), min_size=1, max_size=8))
    tasks = [draw(st.integers(0, 2)) for _ in lengths]
    shard_bytes = draw(st.sampled_from([1, 64, 1000, 1 << 20]))
    deltas = {}
    for name in features:
        if draw(st.booleans()):
            deltas[name] = draw(st.lists(st.integers(-12, 12), min_size=1, max_size=6))
    seed = draw(st.integers(0, 2**32 - 1))
    return features, lengths, tasks, shard_bytes, deltas, seed


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stores(), st.data())
def test_gather_matches_numpy_reference(spec, data):
    features, lengths, tasks, shard_bytes, deltas, seed = spec
    rng = np.random.default_rng(seed)
    tmp = Path(tempfile.mkdtemp(prefix="tempsample-prop-"))
    try:
        episodes = []
        with StoreWriter(tmp / "s", features, shard_bytes=shard_bytes, fsync=False) as w:
            for n, task in zip(lengths, tasks):
                ep = {
                    k: random_array(rng, f["dtype"], (n, *f["shape"])) for k, f in features.items()
                }
                w.add_episode(f"task{task}", ep)
                episodes.append(ep)
        store = Store.open(tmp / "s")
        total = sum(lengths)
        flat = {k: np.concatenate([e[k] for e in episodes]) for k in features}
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        ends = starts + np.array(lengths) - 1
        idx = np.array(
            data.draw(st.lists(st.integers(0, total - 1), min_size=0, max_size=20)), dtype=np.int64
        )
        threads = data.draw(st.sampled_from([1, 2]))
        got = store.gather(idx, deltas=deltas, threads=threads)

        ep = np.searchsorted(starts, idx, side="right") - 1
        for name, f in features.items():
            ref = flat[name]
            if name in deltas:
                # Reference: a per-item __getitem__ with the clamp-to-episode rule.
                d = np.array(deltas[name])
                want = idx[:, None] + d[None, :]
                lo, hi = starts[ep][:, None], ends[ep][:, None]
                rows = np.clip(want, lo, hi)
                expected = ref[rows.reshape(-1)].reshape(len(idx), len(d), *f["shape"])
                np.testing.assert_array_equal(got[f"{name}_is_pad"], (want < lo) | (want > hi))
            else:
                expected = ref[idx]
                assert f"{name}_is_pad" not in got
            assert got[name].dtype == np.dtype(f["dtype"])
            assert got[name].shape == expected.shape
            # Compare bytes: NaN-free here, but -0.0 vs 0.0 and float16 should match exactly.
            assert got[name].tobytes() == expected.tobytes(), name
        np.testing.assert_array_equal(got["episode_index"], ep)
        np.testing.assert_array_equal(got["frame_index"], idx - starts[ep])
        np.testing.assert_array_equal(got["task_index"], store.episode_tasks[ep])
        np.testing.assert_array_equal(got["index"], idx)
        assert store.verify() == []
    finally:
        shutil.rmtree(tmp)
