"""LeRobot v2.x / v3.0 import: fixture datasets written with pyarrow, every value compared."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs.cli import main as cli_main
from tempsample_rs.ingest import combine
from tempsample_rs.ingest.lerobot import LeRobotReader

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

TASKS = ["pick the cube", "open the drawer", "push the button"]
INFO_FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
    "action": {"dtype": "float32", "shape": [2], "names": None},
    "observation.grid": {"dtype": "int16", "shape": [2, 2], "names": None},
    "next.done": {"dtype": "bool", "shape": [1], "names": None},
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "observation.images.top": {
        "dtype": "video",
        "shape": [48, 64, 3],
        "names": ["height", "width", "channels"],
    },
    "observation.image": {"dtype": "image", "shape": [8, 8, 3], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
IMPORTED = ["observation.state", "action", "observation.grid", "next.done", "timestamp"]


def episode_arrays(e: int, length: int, start: int):
    """Deterministic per-episode values: every number encodes (episode, frame)."""
    t = np.arange(length)
    base = (e * 1000 + t).astype(np.float32)
    return {
        "observation.state": np.stack([base, base + 0.25, base + 0.5], 1).astype(np.float32),
        "action": np.stack([-base, base * 2], 1).astype(np.float32),
        "observation.grid": (np.arange(4)[None, :] + 10 * t[:, None] + e)
        .reshape(-1, 2, 2)
        .astype(np.int16),
        "next.done": (t == length - 1).reshape(-1, 1),
        "timestamp": (t / 10.0).astype(np.float32).reshape(-1, 1),
        "frame_index": t.astype(np.int64),
        "index": np.arange(start, start + length, dtype=np.int64),
    }


def episode_table(e: int, task_index: int, arrays, drop=(), patch=None):
    cols = {
        "observation.state": pa.array(
            arrays["observation.state"].tolist(), type=pa.list_(pa.float32())
        ),
        "action": pa.array(arrays["action"].tolist(), type=pa.list_(pa.float32(), 2)),
        "observation.grid": pa.array(
            arrays["observation.grid"].tolist(), type=pa.list_(pa.list_(pa.int16(), 2), 2)
        ),
        "next.done": pa.array(arrays["next.done"][:, 0]),
        "timestamp": pa.array(arrays["timestamp"][:, 0]),
        "observation.image": pa.array(
            [{"bytes": b"\x89PNG", "path": None}] * len(arrays["frame_index"]),
            type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
        ),
        "frame_index": pa.array(arrays["frame_index"]),
        "episode_index": pa.array(np.full(len(arrays["frame_index"]), e, dtype=np.int64)),
        "index": pa.array(arrays["index"]),
        "task_index": pa.array(np.full(len(arrays["frame_index"]), task_index, dtype=np.int64)),
    }
    if patch:
        cols.update(patch(cols))
    for d in drop:
        cols.pop(d)
    return pa.table(cols)


def make_lerobot(root: Path, version: str, episodes, fps=10, drop=(), patch=None):
    """Writes a LeRobot dataset; ``episodes`` is [(episode_index, task_index, length)].

    Returns the expected arrays per source episode index.
    """
    root.mkdir(parents=True)
    meta = root / "meta"
    meta.mkdir()
    expected = {}
    start = 0
    tables = []
    for e, ti, length in episodes:
        arrays = episode_arrays(e, length, start)
        expected[e] = (TASKS[ti], arrays)
        tables.append((e, ti, length, start, episode_table(e, ti, arrays, drop, patch)))
        start += length
    info = {
        "codebase_version": version,
        "robot_type": "koch",
        "fps": fps,
        "total_episodes": len(episodes),
        "total_frames": start,
        "total_tasks": len(TASKS),
        "chunks_size": 2,
        "features": INFO_FEATURES,
    }
    if version.startswith("v2"):
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        with open(meta / "tasks.jsonl", "w") as f:
            for i, t in enumerate(TASKS):
                f.write(json.dumps({"task_index": i, "task": t}) + "\n")
        with open(meta / "episodes.jsonl", "w") as f:
            for e, ti, length, _, table in tables:
                f.write(json.dumps({"episode_index": e, "tasks": [TASKS[ti]], "length": length}))
                f.write("\n")
                path = root / info["data_path"].format(episode_chunk=e // 2, episode_index=e)
                path.parent.mkdir(parents=True, exist_ok=True)
                pq.write_table(table, path)
    else:
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        # two episodes per data file, files numbered within chunks of 2 files
        rows = []
        groups = [tables[i : i + 2] for i in range(0, len(tables), 2)]
        for g, group in enumerate(groups):
            chunk, file = divmod(g, 2)
            path = root / info["data_path"].format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.concat_tables([t for *_, t in group]), path)
            for e, ti, length, st, _ in group:
                rows.append(
                    {
                        "episode_index": e,
                        "tasks": [TASKS[ti]],
                        "length": length,
                        "data/chunk_index": chunk,
                        "data/file_index": file,
                        "dataset_from_index": st,
                        "dataset_to_index": st + length,
                        "stats/action/mean": [0.0, 0.0],
                    }
                )
        (meta / "episodes" / "chunk-000").mkdir(parents=True)
        half = (len(rows) + 1) // 2
        for k, part in enumerate((rows[:half], rows[half:])):
            if part:
                pq.write_table(
                    pa.Table.from_pylist(part), meta / f"episodes/chunk-000/file-{k:03d}.parquet"
                )
        pq.write_table(
            pa.table({"__index_level_0__": TASKS, "task_index": np.arange(3, dtype=np.int64)}),
            meta / "tasks.parquet",
        )
    (meta / "info.json").write_text(json.dumps(info, indent=2))
    return expected


EPISODES = [(0, 0, 7), (2, 1, 4), (3, 0, 9), (5, 2, 3), (6, 1, 5)]


def check_store(store: ts.Store, expected, name: str, first_episode: int = 0):
    order = sorted(expected)
    for k, e in enumerate(order):
        task, arrays = expected[e]
        ep = first_episode + k
        start = int(store.episode_starts[ep])
        length = int(store.episode_lengths[ep])
        assert length == len(arrays["frame_index"])
        got = store.gather(np.arange(start, start + length))
        for f in IMPORTED:
            np.testing.assert_array_equal(got[f], arrays[f], err_msg=f"episode {e} {f}")
            assert got[f].dtype == np.dtype(INFO_FEATURES[f]["dtype"])
        np.testing.assert_array_equal(got["frame_index"], np.arange(length))
        ti = int(store.episode_tasks[ep])
        assert store.task_names[ti] == f"{name}/{task}"
        assert store.task_instructions[ti] == task


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_import_every_value(tmp_path, version):
    expected = make_lerobot(tmp_path / "koch_pick", version, EPISODES)
    reader = LeRobotReader(tmp_path / "koch_pick")
    assert set(reader.features) == set(IMPORTED)
    assert set(reader.skipped) == {"observation.images.top", "observation.image"}
    assert "video" in reader.skipped["observation.images.top"]
    report = combine.ingest_sources([reader], tmp_path / "store", progress=False, fsync=False)
    assert report.num_episodes == len(EPISODES)
    store = ts.Store.open(tmp_path / "store")
    assert store.num_frames == sum(n for *_, n in EPISODES)
    assert store.features["observation.grid"] == {"dtype": "int16", "shape": [2, 2]}
    assert store.manifest["features"]["observation.state"]["names"] == ["x", "y", "z"]
    check_store(store, expected, "koch_pick")
    meta = combine.read_sources(store)
    assert meta["sources"][0]["metadata"]["fps"] == 10
    assert meta["sources"][0]["metadata"]["codebase_version"] == version
    np.testing.assert_array_equal(meta["source_episodes"], [[0, e] for e, *_ in EPISODES])
    assert store.verify() == []


def test_cli_two_sources(tmp_path, capsys):
    a = make_lerobot(tmp_path / "a", "v2.0", EPISODES[:2])
    b = make_lerobot(tmp_path / "b", "v3.0", EPISODES[2:])
    rc = cli_main(
        [
            "ingest",
            "lerobot",
            f"alpha={tmp_path / 'a'}",
            str(tmp_path / "b"),
            "--dataset-name",
            "alpha",
            "--dataset-name",
            "beta",
            "--out",
            str(tmp_path / "store"),
            "--no-progress",
            "--no-fsync",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "skipping feature 'observation.images.top'" in out.err
    store = ts.Store.open(tmp_path / "store")
    check_store(store, a, "alpha")
    check_store(store, b, "beta", first_episode=2)
    # the same task string in two datasets stays two tasks
    assert "alpha/pick the cube" in store.task_names and "beta/pick the cube" in store.task_names
    names, of_task = combine.task_datasets(store)
    assert names == ["alpha", "beta"]
    assert [names[d] for d in of_task] == [t.split("/")[0] for t in store.task_names]


def test_max_episodes_and_no_namespace(tmp_path):
    make_lerobot(tmp_path / "d", "v3.0", EPISODES)
    reader = LeRobotReader(tmp_path / "d", max_episodes=3)
    combine.ingest_sources([reader], tmp_path / "s", namespace=False, progress=False, fsync=False)
    store = ts.Store.open(tmp_path / "s")
    assert store.num_episodes == 3
    assert set(store.task_names) == {TASKS[0], TASKS[1]}


def _ingest(root):
    return combine.ingest_sources([LeRobotReader(root)], root.parent / "out", progress=False)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_missing_column(tmp_path, version):
    make_lerobot(tmp_path / "d", version, EPISODES, drop=("action",))
    with pytest.raises(ts.IngestError, match=r"\.parquet: missing column 'action'"):
        _ingest(tmp_path / "d")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_frame_index_gap(tmp_path, version):
    def patch(cols):
        fi = cols["frame_index"].to_numpy().copy()
        if cols["episode_index"].to_numpy()[0] == 3:
            fi[4:] += 1
        return {"frame_index": pa.array(fi)}

    make_lerobot(tmp_path / "d", version, EPISODES, patch=patch)
    with pytest.raises(
        ts.IngestError, match=r"episode 3: field frame_index is 5 at row \d+, expected 4"
    ):
        _ingest(tmp_path / "d")


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_wrong_row_shape(tmp_path, version):
    def patch(cols):
        if cols["episode_index"].to_numpy()[0] != 5:
            return {}
        rows = cols["observation.state"].to_pylist()
        rows[1] = rows[1] + [0.0]
        return {"observation.state": pa.array(rows, type=pa.list_(pa.float32()))}

    make_lerobot(tmp_path / "d", version, EPISODES, patch=patch)
    with pytest.raises(
        ts.IngestError,
        match=r"episode 5, row \d+: field 'observation.state': row holds 4 values .* expected 3",
    ):
        _ingest(tmp_path / "d")


def test_length_mismatch_v2(tmp_path):
    make_lerobot(tmp_path / "d", "v2.1", EPISODES)
    path = tmp_path / "d" / "meta" / "episodes.jsonl"
    lines = path.read_text().splitlines()
    row = json.loads(lines[1])
    row["length"] += 1
    lines[1] = json.dumps(row)
    path.write_text("\n".join(lines) + "\n")
    info = json.loads((tmp_path / "d/meta/info.json").read_text())
    info["total_frames"] += 1
    (tmp_path / "d/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        ts.IngestError, match=r"episode_000002.parquet: episode 2: 4 rows, but field length = 5"
    ):
        _ingest(tmp_path / "d")


def test_length_mismatch_v3(tmp_path):
    make_lerobot(tmp_path / "d", "v3.0", EPISODES)
    path = tmp_path / "d/meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(path).to_pylist()
    t[0]["length"] -= 1
    pq.write_table(pa.Table.from_pylist(t), path)
    with pytest.raises(ts.IngestError, match=r"field total_frames = 28, but the episodes metadata"):
        _ingest(tmp_path / "d")
    info = json.loads((tmp_path / "d/meta/info.json").read_text())
    info.pop("total_frames")
    (tmp_path / "d/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        ts.IngestError, match=r"file-000.parquet: episode 0: 7 rows, but field length = 6"
    ):
        _ingest(tmp_path / "d")


def test_index_mismatch_v3(tmp_path):
    make_lerobot(tmp_path / "d", "v3.0", EPISODES)
    path = tmp_path / "d/meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(path).to_pylist()
    t[1]["dataset_from_index"] += 1
    pq.write_table(pa.Table.from_pylist(t), path)
    with pytest.raises(ts.IngestError, match=r"episode 2: field index is 7 at row 7, expected 8"):
        _ingest(tmp_path / "d")


def test_bad_metadata(tmp_path):
    make_lerobot(tmp_path / "d", "v2.1", EPISODES)
    info_path = tmp_path / "d/meta/info.json"
    info = json.loads(info_path.read_text())
    info["codebase_version"] = "v1.6"
    info_path.write_text(json.dumps(info))
    with pytest.raises(ts.IngestError, match="codebase_version 'v1.6' is not supported"):
        LeRobotReader(tmp_path / "d")
    info["codebase_version"] = "v2.1"
    info["features"]["action"]["shape"] = [3]
    info_path.write_text(json.dumps(info))
    with pytest.raises(ts.IngestError, match=r"episode 0, row 0: field 'action'.*expected 3"):
        _ingest(tmp_path / "d")
    with pytest.raises(ts.IngestError, match="info.json: file not found"):
        LeRobotReader(tmp_path)


def test_null_and_bad_dtype(tmp_path):
    def patch(cols):
        if cols["episode_index"].to_numpy()[0] != 2:
            return {}
        done = cols["next.done"].to_pylist()
        done[2] = None
        return {"next.done": pa.array(done, type=pa.bool_())}

    make_lerobot(tmp_path / "d", "v2.1", EPISODES, patch=patch)
    with pytest.raises(ts.IngestError, match=r"episode 2, row 2: field 'next.done': null value"):
        _ingest(tmp_path / "d")


def test_exception_importable():
    from tempsample_rs.errors import IngestError, TempsampleError

    assert issubclass(IngestError, TempsampleError)


# -- what an import tells the user about tasks ------------------------------------------------


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_episodes_that_change_task_are_reported(tmp_path, version, capsys):
    def patch(cols):
        ti = cols["task_index"].to_numpy().copy()
        if cols["episode_index"].to_numpy()[0] == 3:
            ti[6:] = 2  # the last 3 of episode 3's 9 frames name another task
        return {"task_index": pa.array(ti)}

    make_lerobot(tmp_path / "d", version, EPISODES, patch=patch)
    reader = LeRobotReader(tmp_path / "d", name="koch")
    report = combine.ingest_sources([reader], tmp_path / "s", progress=False, fsync=False)
    assert reader.metadata["multi_task_episodes"] == [3]
    (warning,) = report.sources[0]["warnings"]
    assert "1 episode(s) change task within the episode (3 frames)" in warning
    assert f"episode 3: 3 of 9 frames had {TASKS[2]!r}, labelled {TASKS[0]!r}" in warning
    assert "warning: koch: 1 episode(s) change task" in report.summary()
    assert combine.read_sources(tmp_path / "s")["sources"][0]["warnings"] == [warning]
    # on the command line: on stderr while it runs and in the final report
    capsys.readouterr()
    rc = cli_main(
        [
            "ingest",
            "lerobot",
            f"koch={tmp_path / 'd'}",
            "--out",
            str(tmp_path / "c"),
            "--no-progress",
            "--no-fsync",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0
    assert "warning: koch: 1 episode(s) change task" in out.err
    assert "warning: koch: 1 episode(s) change task" in out.out


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_source_task_index_is_kept(tmp_path, version):
    # LeRobot task 2 appears first, so it is the store's task 0 (first appearance).
    make_lerobot(tmp_path / "d", version, [(0, 2, 5), (1, 0, 4), (2, 1, 3), (4, 2, 2)])
    report = combine.ingest_sources(
        [LeRobotReader(tmp_path / "d", name="k")], tmp_path / "s", progress=False, fsync=False
    )
    store = ts.Store.open(tmp_path / "s")
    assert store.task_names == [f"k/{TASKS[2]}", f"k/{TASKS[0]}", f"k/{TASKS[1]}"]
    mapping = combine.read_sources(store)["sources"][0]["source_task_index"]
    assert mapping == {"0": [2], "1": [0], "2": [1]}
    assert report.sources[0]["source_task_index"] == mapping


def test_v3_quantile_stats_are_kept(tmp_path):
    from tempsample_rs.stats import Normalizer

    make_lerobot(tmp_path / "d", "v3.0", EPISODES)
    q = {
        "q01": [-1.0, -2.0],
        "q10": [0.0, 0.0],
        "q50": [1.0, 1.0],
        "q90": [2.0, 2.0],
        "q99": [3.0, 4.0],
    }
    stats = {
        "action": {
            "mean": [0.5, 0.5],
            "std": [1.0, 1.0],
            "min": [-5.0, -5.0],
            "max": [5.0, 5.0],
            "count": [28],
            **q,
        },
        "observation.images.top": {"mean": [[[0.5]], [[0.5]], [[0.5]]]},
        "timestamp": {"mean": [0.1, 0.2]},  # wrong shape: left out
    }
    (tmp_path / "d" / "meta" / "stats.json").write_text(json.dumps(stats))
    combine.ingest_sources(
        [LeRobotReader(tmp_path / "d", name="k")], tmp_path / "s", progress=False, fsync=False
    )
    store = ts.Store.open(tmp_path / "s")
    kept = combine.source_stats(store)
    assert set(kept["features"]) == {"action"}
    assert kept["features"]["action"]["q99"] == [3.0, 4.0]
    assert kept["features"]["action"]["count"] == 28
    n = Normalizer(kept, {"action": "quantiles"}, features=store.features)
    out = n.normalize({"action": np.array([[-1.0, -2.0], [3.0, 4.0]])})["action"]
    np.testing.assert_allclose(out, [[-1.0, -1.0], [1.0, 1.0]])
    with pytest.raises(ts.InvalidArgumentError, match="no source 'x'"):
        combine.source_stats(store, "x")
