"""Every shard the writer produces is a valid safetensors file: the reference reader
(`safetensors.safe_open`) opens it and returns, tensor by tensor, exactly what we stored."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs.store import DTYPES

safetensors = pytest.importorskip("safetensors")


def _values(dtype: str, shape, rng) -> np.ndarray:
    if dtype == "bool":
        return rng.integers(0, 2, shape).astype(bool)
    if dtype.startswith(("int", "uint")):
        info = np.iinfo(dtype)
        return rng.integers(info.min, info.max, shape, dtype=dtype, endpoint=True)
    return rng.standard_normal(shape).astype(dtype)


def test_every_shard_opens_with_the_reference_reader(tmp_path):
    rng = np.random.default_rng(7)
    features = {
        f"f_{d}": {"dtype": d, "shape": [3] if i % 2 else [2, 2]} for i, d in enumerate(DTYPES)
    }
    features["scalar"] = {"dtype": "float32", "shape": []}
    episodes = []
    # Small shards, so there are several, and episodes of uneven length.
    with ts.StoreWriter(tmp_path / "s", features, shard_bytes=2000, fsync=False) as w:
        for e in range(9):
            t = 3 + 5 * (e % 4)
            data = {k: _values(v["dtype"], (t, *v["shape"]), rng) for k, v in features.items()}
            w.add_episode(f"task{e % 3}", data)
            episodes.append(data)
    store = ts.Store.open(tmp_path / "s")
    manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert len(manifest["shards"]) > 1
    expected = {k: np.concatenate([ep[k] for ep in episodes]) for k in features}
    start = 0
    for shard in manifest["shards"]:
        n = shard["num_frames"]
        with safetensors.safe_open(str(tmp_path / "s" / shard["file"]), framework="numpy") as f:
            assert set(f.keys()) >= set(features)
            for name in features:
                tensor = f.get_tensor(name)
                want = expected[name][start : start + n]
                assert tensor.dtype == want.dtype and tensor.shape == want.shape, name
                np.testing.assert_array_equal(tensor, want, err_msg=f"{shard['file']} {name}")
        start += n
    assert start == store.num_frames
