"""Store statistics (stats.json, Store.stats, compute_stats) and normalisation."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tempsample_rs.cli import main as cli_main
from tempsample_rs.errors import (
    InvalidArgumentError,
    ResumeStateError,
    StoreCorruptError,
    StoreFormatError,
    StoreNotFoundError,
    UnknownFeatureError,
)
from tempsample_rs.stats import (
    MAX_TASK_STATS_ELEMENTS,
    Normalizer,
    compute_stats,
    normalize_arrays,
    unnormalize,
)
from tempsample_rs.store import FORMAT_VERSION, READ_VERSIONS, Store, StoreWriter, verify

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [3]},
    "action": {"dtype": "float64", "shape": [2, 2]},
    "gripper": {"dtype": "float16", "shape": []},
    "joint.ticks": {"dtype": "int16", "shape": [2]},
    "counter": {"dtype": "int64", "shape": []},
    "observation.image": {"dtype": "uint8", "shape": [4, 4, 3]},
    "contact": {"dtype": "bool", "shape": [2]},
}
TASKS = ["pick", "push", "pick", "stack", "pick", "push", "pick", "stack", "push"]


def _episode(rng: np.random.Generator, n: int) -> dict:
    return {
        "observation.state": (rng.normal(5.0, 2.0, (n, 3)) + 1e4).astype(np.float32),
        "action": rng.uniform(-3, 3, (n, 2, 2)),
        "gripper": rng.uniform(0, 1, n).astype(np.float16),
        "joint.ticks": rng.integers(-30000, 30000, (n, 2)).astype(np.int16),
        "counter": rng.integers(-(2**40), 2**40, n),
        "observation.image": rng.integers(0, 256, (n, 4, 4, 3)).astype(np.uint8),
        "contact": rng.random((n, 2)) < 0.3,
    }


def _write(path: Path, seed: int = 0, **kw):
    """A store over several shards; returns the raw episodes with their tasks."""
    rng = np.random.default_rng(seed)
    eps = []
    with StoreWriter(path, FEATURES, shard_bytes=2048, fsync=False, **kw) as w:
        for task in TASKS:
            data = _episode(rng, int(rng.integers(1, 40)))
            w.add_episode(task, data)
            eps.append((task, data))
    return eps


def _expect(arrays: list) -> dict:
    x = np.concatenate(arrays).astype(np.float64)
    return {
        "count": len(x),
        "mean": x.mean(0),
        "std": x.std(0),
        "min": x.min(0),
        "max": x.max(0),
    }


def _close(entry: dict, want: dict, what: str) -> None:
    assert entry["count"] == want["count"], what
    for k in ("mean", "std", "min", "max"):
        got = np.asarray(entry[k], dtype=np.float64)
        assert got.shape == want[k].shape, f"{what}.{k}"
        scale = max(1.0, float(np.abs(want["mean"]).max()))
        np.testing.assert_allclose(
            got, want[k], rtol=1e-10, atol=1e-10 * scale, err_msg=f"{what}.{k}"
        )


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    path = tmp_path_factory.mktemp("stats") / "store"
    eps = _write(path)
    return path, eps


def test_stats_match_numpy_overall_and_per_task(written):
    path, eps = written
    store = Store.open(path)
    assert len(store.manifest["shards"]) > 2, "episodes must spread over several shards"
    assert store.manifest["version"] == FORMAT_VERSION == 2 and READ_VERSIONS == (1, 2)
    stats = store.stats
    assert set(stats) == {"features", "tasks"}
    assert list(stats["features"]) == list(FEATURES), "schema order"
    for name in FEATURES:
        _close(stats["features"][name], _expect([d[name] for _, d in eps]), name)
    assert set(stats["tasks"]) == set(TASKS)
    for task in set(TASKS):
        for name in FEATURES:
            want = _expect([d[name] for t, d in eps if t == task])
            _close(stats["tasks"][task][name], want, f"{task}/{name}")
    # Layout: nested lists in the feature shape, a plain number for scalars.
    a = stats["features"]["action"]
    assert isinstance(a["mean"], list) and isinstance(a["mean"][0], list)
    assert isinstance(stats["features"]["gripper"]["mean"], float)
    assert stats["features"]["contact"]["max"] == [1.0, 1.0]
    assert store.verify() == []


def test_compute_stats_agrees_with_the_writer(written):
    path, _ = written
    store = Store.open(path)
    stored, computed = store.stats, compute_stats(store)
    assert list(computed["features"]) == list(stored["features"])
    for name, entry in stored["features"].items():
        for k in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(
                np.asarray(computed["features"][name][k], dtype=float),
                np.asarray(entry[k], dtype=float),
                rtol=1e-12,
                atol=1e-9,
            )
    assert computed["tasks"].keys() == stored["tasks"].keys()
    with pytest.raises(UnknownFeatureError, match="nope"):
        compute_stats(store, features=["nope"])


def test_big_features_have_overall_stats_only(tmp_path):
    spec = {"img": {"dtype": "uint8", "shape": [33, 32]}, "s": {"dtype": "float32", "shape": [2]}}
    assert 33 * 32 > MAX_TASK_STATS_ELEMENTS
    with StoreWriter(tmp_path / "s", spec, fsync=False) as w:
        w.add_episode(
            "a", {"img": np.ones((3, 33, 32), np.uint8), "s": np.ones((3, 2), np.float32)}
        )
    stats = Store.open(tmp_path / "s").stats
    assert np.asarray(stats["features"]["img"]["mean"]).shape == (33, 32)
    assert list(stats["tasks"]["a"]) == ["s"]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cuts=st.lists(st.integers(1, 199), max_size=12, unique=True),
    offset=st.sampled_from([0.0, 1e6, -3e9]),
    seed=st.integers(0, 2**16),
    tasks=st.integers(1, 3),
)
def test_chunk_merge_matches_numpy_over_random_splits(cuts, offset, seed, tasks):
    """Any split of the same frames into episodes (and shards) gives numpy's statistics."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1 + rng.random() * 10, (200, 3)) + offset
    bounds = [0, *sorted(cuts), 200]
    spec = {"x": {"dtype": "float64", "shape": [3]}}
    with tempfile.TemporaryDirectory() as d:
        with StoreWriter(
            Path(d) / "s", spec, shard_bytes=1 + int(rng.integers(1, 3000)), fsync=False
        ) as w:
            labels = []
            for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
                labels.append(f"t{i % tasks}")
                w.add_episode(labels[-1], {"x": x[a:b]})
        stats = Store.open(Path(d) / "s").stats
    _close(stats["features"]["x"], _expect([x]), "overall")
    for t in set(labels):
        parts = [x[a:b] for (a, b), lab in zip(zip(bounds[:-1], bounds[1:]), labels) if lab == t]
        _close(stats["tasks"][t]["x"], _expect(parts), t)


def test_non_finite_values_give_null(tmp_path):
    spec = {"x": {"dtype": "float32", "shape": [2]}}
    with StoreWriter(tmp_path / "s", spec, allow_nan=True, fsync=False) as w:
        w.add_episode("a", {"x": np.array([[1, np.nan], [2, 3]], np.float32)})
        w.add_episode("a", {"x": np.array([[np.inf, 1]], np.float32)})
    store = Store.open(tmp_path / "s")
    raw = json.loads((tmp_path / "s" / "stats.json").read_text())
    assert raw["features"]["x"]["mean"] == [None, None]
    # The format says null for every statistic of an element that held NaN / inf: a std of 0
    # would pass as a valid (constant) element and normalise it to 0.
    assert raw["features"]["x"]["std"] == [None, None]
    assert raw["tasks"]["a"]["x"]["std"] == [None, None]
    assert compute_stats(store)["features"]["x"]["std"] == [None, None]
    assert raw["features"]["x"]["min"] == [1.0, None]  # element 0 saw inf, never NaN
    assert store.stats["features"]["x"]["max"] == [None, None]
    with pytest.raises(InvalidArgumentError, match="not finite"):
        Normalizer(store.stats, "mean_std", features=store.features)


def test_stores_without_stats_still_open(tmp_path):
    _write(tmp_path / "off", stats=False)
    store = Store.open(tmp_path / "off")
    assert store.stats is None and not store.has_stats
    assert "stats" not in store.manifest and not (tmp_path / "off" / "stats.json").exists()
    assert compute_stats(store)["features"]["action"]["count"] == store.num_frames
    # A version-1 store (written before stats existed) opens, and has no stats.
    m = json.loads((tmp_path / "off" / "manifest.json").read_text())
    m["version"] = 1
    (tmp_path / "off" / "manifest.json").write_text(json.dumps(m))
    assert Store.open(tmp_path / "off").stats is None and verify(tmp_path / "off") == []
    # ... but a version-1 manifest cannot carry a stats entry.
    _write(tmp_path / "on")
    m = json.loads((tmp_path / "on" / "manifest.json").read_text())
    m["version"] = 1
    (tmp_path / "on" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StoreFormatError, match="version 2"):
        Store.open(tmp_path / "on")
    m["version"] = 3
    (tmp_path / "on" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StoreFormatError, match="version.*1 or 2"):
        Store.open(tmp_path / "on")


def test_damaged_stats_are_found(tmp_path):
    path = tmp_path / "s"
    _write(path)
    f = path / "stats.json"
    good = f.read_bytes()
    # Same size, one digit changed: open is fine (cheap checks), reading and verify are not.
    i = good.index(b'"count":') + len(b'"count":')
    f.write_bytes(good[:i] + bytes([good[i] ^ 1]) + good[i + 1 :])
    store = Store.open(path)
    with pytest.raises(StoreCorruptError, match="stats.json.*checksum"):
        _ = store.stats
    assert any("stats.json" in p and "checksum" in p for p in verify(path))
    f.write_bytes(good + b" ")
    with pytest.raises(StoreCorruptError, match="stats.json.*size"):
        Store.open(path)
    f.unlink()
    with pytest.raises(StoreNotFoundError, match="stats.json"):
        Store.open(path)
    assert any("stats.json" in p for p in verify(path))


def test_inspect_shows_stats(written, capsys):
    path, _ = written
    assert cli_main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "statistics (overall" in out and "observation.state" in out.split("statistics")[1]
    assert cli_main(["inspect", "--json", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    st_state = info["stats"]["features"]["observation.state"]
    assert st_state["elements"] == 3 and len(st_state["per_element"]["mean"]) == 3


# -- normalisation ------------------------------------------------------------------------------


def test_normalize_arrays_against_numpy(written):
    path, _ = written
    store = Store.open(path)
    stats = store.stats
    batch = store.gather(np.arange(0, store.num_frames, 3), deltas={"action": [-2, 0, 1]})
    out = normalize_arrays(stats, batch, "mean_std", features=store.features)
    for name in ("observation.state", "action", "gripper"):
        f = stats["features"][name]
        mean, std = np.asarray(f["mean"]), np.maximum(np.asarray(f["std"]), 1e-8)
        want = (batch[name].astype(np.float64) - mean) / std
        assert out[name].dtype == batch[name].dtype
        # float32 state ~1e4 has a resolution of ~1e-3 (5e-4 std units): compare at that.
        tol = {"gripper": 2e-2, "observation.state": 1e-3}.get(name, 1e-9)
        np.testing.assert_allclose(out[name], want, rtol=tol, atol=tol)
    # Integer and bool features and the metadata are untouched by a string mode.
    for name in ("joint.ticks", "observation.image", "contact", "action_is_pad", "index"):
        assert out[name] is batch[name]
    mm = normalize_arrays(stats, batch, {"action": "min_max", "joint.ticks": "min_max"})
    for name in ("action", "joint.ticks"):
        f = stats["features"][name]
        lo, hi = np.asarray(f["min"]), np.asarray(f["max"])
        want = 2 * (batch[name] - lo) / np.maximum(hi - lo, 1e-8) - 1
        np.testing.assert_allclose(mm[name], want, rtol=1e-5, atol=1e-5)
        assert mm[name].min() >= -1 - 1e-6 and mm[name].max() <= 1 + 1e-6
    assert mm["joint.ticks"].dtype == np.float32
    back = unnormalize(stats, {"action": mm["action"]}, {"action": "min_max"})
    np.testing.assert_allclose(back["action"], batch["action"], rtol=1e-9, atol=1e-9)


def test_normalizer_edge_cases(written):
    path, _ = written
    store = Store.open(path)
    stats = json.loads(json.dumps(store.stats))
    stats["features"]["action"]["std"] = [[0.0, 0.0], [0.0, 0.0]]  # a constant feature
    n = Normalizer(stats, {"action": "mean_std"}, features=store.features)
    x = np.asarray(stats["features"]["action"]["mean"])[None].repeat(4, 0)
    assert np.abs(n.normalize({"action": x})["action"]).max() == 0.0  # floored, not inf/NaN
    with pytest.raises(InvalidArgumentError, match="mode must be one of"):
        Normalizer(stats, "zscore")
    with pytest.raises(UnknownFeatureError, match="nope"):
        Normalizer(stats, {"nope": "mean_std"}, features=store.features)
    with pytest.raises(InvalidArgumentError, match="bool"):
        Normalizer(stats, {"contact": "min_max"}, features=store.features)
    with pytest.raises(InvalidArgumentError, match="feature shape"):
        n.normalize({"action": np.zeros((4, 3))})
    torch = pytest.importorskip("torch")
    t = torch.ones(5, 2, 2, dtype=torch.float32)
    y = n.normalize({"action": t})["action"]
    assert isinstance(y, torch.Tensor) and y.dtype == torch.float32
    back = n.unnormalize({"action": y})["action"]
    assert torch.allclose(back, t, atol=1e-5)


def test_dataset_normalize(written):
    torch = pytest.importorskip("torch")
    from tempsample_rs.torch import TemperatureSampledDataset

    path, _ = written
    store = Store.open(path)
    kw = dict(batch_size=8, total_steps=6, seed=3, deltas={"action": [-3, 0, 5]})
    plain = TemperatureSampledDataset(store, 1.0, **kw)
    norm = TemperatureSampledDataset(store, 1.0, normalize="mean_std", **kw)
    mixed = TemperatureSampledDataset(
        store, 1.0, normalize={"action": "min_max", "joint.ticks": "mean_std"}, **kw
    )
    stats = store.stats
    padded = 0
    for step in range(3):
        raw, got, mix = plain.batch_arrays(step), norm.batch_arrays(step), mixed.batch_arrays(step)
        want = normalize_arrays(stats, raw, "mean_std", features=store.features)
        for name in ("observation.state", "action", "gripper"):
            np.testing.assert_allclose(got[name], want[name], rtol=1e-6, atol=1e-6)
        # Padded window rows hold the replicated edge frame, normalised the same way.
        pad = raw["action_is_pad"]
        padded += int(pad.sum())
        np.testing.assert_allclose(got["action"][pad], want["action"][pad], rtol=1e-6, atol=1e-6)
        assert np.array_equal(got["observation.image"], raw["observation.image"])
        assert mix["joint.ticks"].dtype == np.float32
        np.testing.assert_allclose(
            mix["action"],
            normalize_arrays(stats, raw, {"action": "min_max"})["action"],
            rtol=1e-6,
            atol=1e-6,
        )
    assert padded > 0, "the windows should cross some episode edges"
    batch = next(iter(norm))
    assert batch["action"].dtype == torch.float64 and batch["action"].shape == (8, 3, 2, 2)
    # The mode is part of the configuration: a checkpoint of one does not resume the other.
    state = norm.state_dict(step=2)
    assert state["config"]["normalize"]["modes"]["action"] == "mean_std"
    with pytest.raises(ResumeStateError, match="normalize"):
        plain.load_state_dict(state)
    with pytest.raises(ResumeStateError, match="normalize"):
        mixed.load_state_dict(state)
    TemperatureSampledDataset(store, 1.0, normalize="mean_std", **kw).load_state_dict(state)
    with pytest.raises(InvalidArgumentError, match="mode must be one of"):
        TemperatureSampledDataset(store, 1.0, normalize="l2", **kw)


def test_dataset_normalize_needs_stats(tmp_path):
    pytest.importorskip("torch")
    from tempsample_rs.torch import TemperatureSampledDataset

    _write(tmp_path / "s", stats=False)
    store = Store.open(tmp_path / "s")
    with pytest.raises(InvalidArgumentError, match="compute_stats"):
        TemperatureSampledDataset(store, 1.0, batch_size=4, total_steps=2, normalize="mean_std")
    # A Normalizer built from computed statistics works for such a store.
    n = Normalizer(compute_stats(store), "min_max", features=store.features)
    ds = TemperatureSampledDataset(store, 1.0, batch_size=4, total_steps=2, normalize=n)
    x = ds.batch_arrays(0)["observation.state"]
    assert x.min() >= -1 - 1e-5 and x.max() <= 1 + 1e-5
