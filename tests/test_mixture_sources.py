"""Several datasets in one store, and mixtures over datasets / tasks with per-dataset weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs.cli import main as cli_main
from tempsample_rs.ingest import combine
from tempsample_rs.ingest.combine import SourceEpisode

STATE = {"dtype": "float32", "shape": [3]}


class ArrayReader:
    """An in-memory source: ``episodes`` is [(task, length)]."""

    format = "arrays"

    def __init__(self, name, episodes, features=None, instruction=None):
        self.name = name
        self.path = f"/mem/{name}"
        self.features = features or {"state": STATE}
        self.skipped = {"camera": "test: not imported"}
        self.metadata = {"fps": 15}
        self._episodes = episodes
        self._instruction = instruction
        self.num_episodes = len(episodes)

    def episodes(self):
        for i, (task, n) in enumerate(self._episodes):
            data = {
                k: np.full((n, *v["shape"]), i, dtype=v["dtype"]) for k, v in self.features.items()
            }
            yield SourceEpisode(task, self._instruction or task, data, source_index=10 + i)


# dataset sizes in frames: bridge 60 + 20 = 80, fractal 30, aloha 5 + 5 = 10
SOURCES = {
    "bridge": [("pick", 30), ("pick", 30), ("place", 20)],
    "fractal": [("pick", 30)],
    "aloha": [("insert", 5), ("fold", 5)],
}


@pytest.fixture
def mixed(tmp_path):
    readers = [ArrayReader(n, eps) for n, eps in SOURCES.items()]
    combine.ingest_sources(readers, tmp_path / "mix", progress=False, fsync=False)
    return ts.Store.open(tmp_path / "mix")


def test_namespaced_tasks_and_sidecar(mixed):
    assert mixed.task_names == [
        "bridge/pick",
        "bridge/place",
        "fractal/pick",
        "aloha/insert",
        "aloha/fold",
    ]
    assert mixed.task_instructions == ["pick", "place", "pick", "insert", "fold"]
    names, of_task = combine.task_datasets(mixed)
    assert names == ["bridge", "fractal", "aloha"]
    assert of_task.tolist() == [0, 0, 1, 2, 2]
    assert combine.dataset_sizes(mixed) == {"bridge": 80, "fractal": 30, "aloha": 10}
    assert combine.dataset_sizes(mixed, "episodes") == {"bridge": 3, "fractal": 1, "aloha": 2}
    meta = combine.read_sources(mixed)
    assert [s["episodes"] for s in meta["sources"]] == [[0, 3], [3, 4], [4, 6]]
    assert meta["sources"][2]["tasks"] == [3, 4]
    assert meta["sources"][0]["skipped_features"] == {"camera": "test: not imported"}
    assert meta["source_episodes"].tolist() == [
        [0, 10],
        [0, 11],
        [0, 12],
        [1, 10],
        [2, 10],
        [2, 11],
    ]
    # values of each source's episodes landed in order
    got = mixed.gather(mixed.episode_starts)["state"][:, 0]
    assert got.tolist() == [0, 1, 2, 0, 0, 1]


def test_prefix_fallback_without_sidecar(tmp_path):
    with ts.StoreWriter(tmp_path / "s", {"state": STATE}) as w:
        for task, n in [("a/x", 3), ("b/y", 4), ("a/z/w", 2), ("plain", 1)]:
            w.add_episode(task, {"state": np.zeros((n, 3), np.float32)})
    names, of_task = combine.task_datasets(tmp_path / "s")
    assert names == ["a", "b", "plain"]
    assert of_task.tolist() == [0, 1, 0, 2]
    assert combine.read_sources(tmp_path / "s") is None


def test_feature_policies(tmp_path):
    a = ArrayReader("a", [("t", 3)], {"state": STATE, "action": {"dtype": "float32", "shape": [2]}})
    b = ArrayReader(
        "b",
        [("t", 4)],
        {"state": STATE, "action": {"dtype": "float32", "shape": [7]}, "extra": STATE},
    )
    report = combine.ingest_sources([a, b], tmp_path / "c", progress=False, fsync=False)
    assert list(report.features) == ["state"]
    assert report.sources[1]["dropped_features"] == ["action", "extra"]
    assert "dropped action: not common" in report.summary()
    with pytest.raises(ts.IngestError, match="have different features"):
        combine.ingest_sources([a, b], tmp_path / "d", features="all", progress=False)
    with pytest.raises(ts.IngestError, match=r"'action' is action float32\[2\] in 'a' but"):
        combine.ingest_sources([a, b], tmp_path / "e", features=["action"], progress=False)
    with pytest.raises(ts.IngestError, match="source 'a' .* has no feature 'extra'"):
        combine.ingest_sources([a, b], tmp_path / "f", features=["extra"], progress=False)
    c = ArrayReader("c", [("t", 2)], {"other": STATE})
    with pytest.raises(ts.IngestError, match="share no feature"):
        combine.ingest_sources([a, c], tmp_path / "g", progress=False)
    with pytest.raises(ts.IngestError, match="same dataset name"):
        combine.ingest_sources([a, ArrayReader("a", [("t", 1)])], tmp_path / "h", progress=False)
    for p in "defgh":
        assert not (tmp_path / p).exists()


def test_instruction_kept_once_per_task(tmp_path):
    r = ArrayReader("x", [("t", 2), ("t", 3)])
    r2 = ArrayReader("y", [("t", 2)], instruction="something else")
    combine.ingest_sources([r, r2], tmp_path / "s", progress=False, fsync=False)
    s = ts.Store.open(tmp_path / "s")
    assert s.task_instructions == ["t", "something else"]


# -- mixtures: probabilities against the formulas --------------------------------------------

TASK_SIZES = np.array([60.0, 20.0, 30.0, 5.0, 5.0])
DATASET_OF_TASK = np.array([0, 0, 1, 2, 2])
TABLE = {"bridge": 1.0, "fractal": 0.5, "aloha": 2.0}
W = np.array([1.0, 0.5, 2.0])


def normalized(x):
    return x / x.sum()


@pytest.mark.parametrize("tau", [0.5, 1.0, 3.0])
def test_task_level_with_base_weights(mixed, tau):
    got = combine.mixture_over_sources(mixed, TABLE, level="task", tau=tau).probabilities()
    want = normalized((W[DATASET_OF_TASK] * TASK_SIZES) ** (1 / tau))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    plain = combine.mixture_over_sources(mixed, level="task", tau=tau).probabilities()
    np.testing.assert_allclose(plain, normalized(TASK_SIZES ** (1 / tau)), rtol=1e-12)


def test_task_level_schedule(mixed):
    sched = ts.Schedule.cosine(1.0, 5.0)
    mix = combine.mixture_over_sources(mixed, TABLE, level="task", tau=sched)
    for progress in (0.0, 0.3, 1.0):
        tau = sched.temperature(progress)
        want = normalized((W[DATASET_OF_TASK] * TASK_SIZES) ** (1 / tau))
        np.testing.assert_allclose(mix.probabilities(progress), want, rtol=1e-9)


@pytest.mark.parametrize("tau", [1.0, 2.0, float("inf")])
def test_dataset_level(mixed, tau):
    got = combine.mixture_over_sources(mixed, TABLE, level="dataset", tau=tau).probabilities()
    big = np.array([80.0, 30.0, 10.0])
    p_d = np.ones(3) / 3 if tau == float("inf") else normalized((W * big) ** (1 / tau))
    want = p_d[DATASET_OF_TASK] * TASK_SIZES / big[DATASET_OF_TASK]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    per_dataset = np.bincount(DATASET_OF_TASK, weights=got)
    np.testing.assert_allclose(per_dataset, p_d, rtol=1e-12)


def test_dataset_level_octo_table_and_zero_weight(mixed):
    # tau = 1: the Octo/OpenVLA mixture, p_d ∝ w_d N_d; weight 0 leaves a dataset out
    table = {"bridge": 1.0, "fractal": 0.0, "aloha": 3.0}
    got = combine.mixture_over_sources(mixed, table, level="dataset").probabilities()
    np.testing.assert_allclose(got, np.array([60, 20, 0, 15, 15]) / 110, rtol=1e-12)
    by_episodes = combine.mixture_over_sources(mixed, level="dataset", tau=1.0, unit="episodes")
    np.testing.assert_allclose(by_episodes.probabilities(), np.array([2, 1, 1, 1, 1]) / 6)


def test_sampler_follows_mixture(mixed):
    mix = combine.mixture_over_sources(mixed, TABLE, level="dataset", tau=2.0)
    n = 40_000
    sampler = ts.IndexSampler(
        mixed.episode_lengths, mixed.episode_tasks, mix, total_samples=n, seed=3, replacement=True
    )
    tasks = sampler.sample(0, n)["task_index"]
    freq = np.bincount(tasks, minlength=5) / n
    np.testing.assert_allclose(freq, mix.probabilities(), atol=0.01)


def test_mixture_errors(mixed):
    with pytest.raises(ts.InvalidArgumentError, match="unknown: droid; missing: aloha"):
        combine.mixture_over_sources(mixed, {"bridge": 1, "fractal": 1, "droid": 1})
    with pytest.raises(ts.InvalidArgumentError, match="finite and >= 0"):
        combine.mixture_over_sources(mixed, {**TABLE, "aloha": -1})
    with pytest.raises(ts.InvalidArgumentError, match="every dataset has weight 0"):
        combine.mixture_over_sources(mixed, dict.fromkeys(TABLE, 0.0))
    with pytest.raises(ts.InvalidArgumentError, match="level='dataset' takes a float tau"):
        combine.mixture_over_sources(mixed, level="dataset", tau=ts.Schedule.cosine(1, 5))
    with pytest.raises(ts.InvalidArgumentError, match="level = 'episode'"):
        combine.mixture_over_sources(mixed, level="episode")
    with pytest.raises(ts.InvalidArgumentError, match="tau must be > 0"):
        combine.mixture_over_sources(mixed, level="dataset", tau=0.0)


# -- mixed formats through the CLI -------------------------------------------------------------


def small_rlds(root):
    """An RLDS dataset whose features match the LeRobot fixture's state and action."""
    from test_ingest_rlds import FEATURES_JSON, example, feature, frame, scalar, tensor

    spec = json.loads(json.dumps(FEATURES_JSON))
    steps = spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]
    steps["features"] = {
        "observation": {"featuresDict": {"features": {"state": tensor([3], "float32")}}},
        "action": tensor([2], "float32"),
        "is_first": scalar("bool"),
        "language_instruction": steps["features"]["language_instruction"],
    }
    root.mkdir(parents=True)
    (root / "features.json").write_text(json.dumps(spec))
    data = b""
    for e, (t, text) in enumerate([(4, b"put carrot in pot"), (3, b"pick the cube")]):
        data += frame(
            example(
                {
                    "steps/observation/state": feature("float", [float(e)] * 3 * t),
                    "steps/action": feature("float", [float(-e)] * 2 * t),
                    "steps/is_first": feature("int64", [1] + [0] * (t - 1)),
                    "steps/language_instruction": feature("bytes", [text] * t),
                }
            )
        )
    (root / "bridge-train.tfrecord-00000-of-00001").write_bytes(data)


def test_cli_lerobot_plus_rlds(tmp_path, capsys):
    from test_ingest_lerobot import EPISODES, make_lerobot

    make_lerobot(tmp_path / "koch", "v3.0", EPISODES[:2])
    small_rlds(tmp_path / "bridge")
    rc = cli_main(
        [
            "ingest",
            "lerobot",
            str(tmp_path / "koch"),
            "--add",
            f"rlds:{tmp_path / 'bridge'}",
            "--out",
            str(tmp_path / "mix"),
            "--no-progress",
            "--no-fsync",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    store = ts.Store.open(tmp_path / "mix")
    assert sorted(store.features) == ["action", "observation.state"]
    assert store.task_names == [
        "koch/pick the cube",
        "koch/open the drawer",
        "bridge/put carrot in pot",
        "bridge/pick the cube",
    ]
    names, _ = combine.task_datasets(store)
    assert names == ["koch", "bridge"]
    got = store.gather(np.arange(store.num_frames))
    tail = got["observation.state"][-7:, 0]
    assert tail.tolist() == [0] * 4 + [1] * 3
    mix = combine.mixture_over_sources(store, {"koch": 1.0, "bridge": 2.0}, level="dataset", tau=1)
    sizes = combine.dataset_sizes(store)
    p_bridge = 2 * sizes["bridge"] / (sizes["koch"] + 2 * sizes["bridge"])
    np.testing.assert_allclose(mix.probabilities()[2:].sum(), p_bridge)


def test_cli_errors(tmp_path, capsys):
    from test_ingest_lerobot import EPISODES, make_lerobot

    make_lerobot(tmp_path / "koch", "v2.1", EPISODES[:2])
    rc = cli_main(
        [
            "ingest",
            "lerobot",
            str(tmp_path / "koch"),
            "--add",
            "mcap2:x",
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    assert rc == 1
    assert "unknown format 'mcap2'" in capsys.readouterr().err
    rc = cli_main(
        [
            "ingest",
            "lerobot",
            str(tmp_path / "koch"),
            str(tmp_path / "koch"),
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    assert rc == 1
    assert "same dataset name" in capsys.readouterr().err


def test_overwrite_replaces_sidecars(tmp_path):
    combine.ingest_sources([ArrayReader("a", [("t", 3)])], tmp_path / "s", progress=False)
    combine.ingest_sources(
        [ArrayReader("b", [("u", 2), ("v", 2)])], tmp_path / "s", progress=False, overwrite=True
    )
    store = ts.Store.open(tmp_path / "s")
    assert store.task_names == ["b/u", "b/v"]
    assert combine.read_sources(store)["datasets"] == ["b"]
    assert store.verify() == []


# -- what the command line and the report tell a user ------------------------------------------


def test_cli_errors_name_flags_not_python_keywords(tmp_path, capsys):
    from test_ingest_lerobot import EPISODES, make_lerobot

    make_lerobot(tmp_path / "koch", "v3.0", EPISODES[:2])
    args = ["ingest", "lerobot", str(tmp_path / "koch"), "--out", str(tmp_path / "o")]
    assert cli_main(args + ["--no-progress", "--no-fsync"]) == 0
    capsys.readouterr()
    assert cli_main(args + ["--no-progress", "--no-fsync"]) == 1
    err = capsys.readouterr().err
    assert "--overwrite" in err and "overwrite=True" not in err, err


def test_cli_wording_of_python_keywords():
    import argparse

    from tempsample_rs.cli import cli_wording

    args = argparse.Namespace(allow_nan=False, overwrite=False, features=None)
    msg = "value nan at frame 3, element 0 is not finite; pass allow_nan=True to store it"
    assert cli_wording(msg, args).endswith("pass --allow-nan to store it")
    hint = "pass features='common' or a list"
    assert cli_wording(hint, args) == "pass --features common or a list"
    # A keyword this command has no flag for is not passed off as a flag.
    no_flag = cli_wording(msg, argparse.Namespace(overwrite=False))
    assert "allow_nan=True (Python API; this command has no --allow-nan)" in no_flag
    assert cli_wording("task name='x' is odd", args) == "task name='x' is odd"


def test_report_says_why_features_were_dropped(tmp_path):
    a = ArrayReader("a", [("t", 3)], {"state": STATE, "action": {"dtype": "float32", "shape": [2]}})
    b = ArrayReader("b", [("t", 2)], {"state": STATE, "action": {"dtype": "float32", "shape": [2]}})
    report = combine.ingest_sources(
        [a, b], tmp_path / "s", features=["state"], progress=False, fsync=False
    )
    # `action` is common to both; the user deselected it.
    assert "dropped action: not selected (--features)" in report.summary()
    assert "not common" not in report.summary()
    c = ArrayReader("c", [("t", 2)], {"state": STATE, "action": {"dtype": "int64", "shape": [2]}})
    d = ArrayReader("d", [("t", 2)], {"state": STATE})
    report = combine.ingest_sources([a, c, d], tmp_path / "u", progress=False, fsync=False)
    assert report.sources[0]["dropped_why"] == {"action": "not common to all sources (d lack it)"}


def test_no_namespace_counts_shared_tasks_for_every_source(tmp_path, capsys):
    a = ArrayReader("a", [("pick", 3), ("place", 2)])
    b = ArrayReader("b", [("pick", 2), ("push", 2)])
    report = combine.ingest_sources(
        [a, b], tmp_path / "s", namespace=False, progress=False, fsync=False
    )
    store = ts.Store.open(tmp_path / "s")
    assert store.task_names == ["pick", "place", "push"]
    assert [s["tasks"] for s in report.sources] == [[0, 1], [0, 2]]
    assert "b (arrays, /mem/b): 2 episodes, 4 frames, 2 tasks" in report.summary()
