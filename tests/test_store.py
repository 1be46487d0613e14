"""Store writer, reader and gather: round trips, windows, errors, crash safety, fork safety."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from tempsample_rs.errors import (
    GatherIndexError,
    InvalidArgumentError,
    SchemaError,
    StoreCorruptError,
    StoreError,
    StoreExistsError,
    StoreNotFoundError,
    UnknownFeatureError,
)
from tempsample_rs.store import FORMAT_NAME, FORMAT_VERSION, Store, StoreWriter, verify

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [7]},
    "action": {"dtype": "float64", "shape": [2]},
    "observation.image": {"dtype": "uint8", "shape": [4, 4, 3]},
    "done": {"dtype": "bool", "shape": []},
}
LENGTHS = [5, 1, 12, 7, 3, 9, 2]
TASKS = ["pick", "place", "pick", "push", "place", "pick", "stack"]


def episode(e: int, start: int, n: int) -> dict:
    """Deterministic contents: the state row holds (global id, episode, frame, ...)."""
    t = np.arange(n)
    state = np.zeros((n, 7), np.float32)
    state[:, 0] = start + t
    state[:, 1] = e
    state[:, 2] = t
    return {
        "observation.state": state,
        "action": np.stack([start + t, -t], axis=1).astype(np.float64),
        "observation.image": (
            (start + t)[:, None, None, None] + np.arange(48).reshape(4, 4, 3)
        ).astype(np.uint8),
        "done": t == n - 1,
    }


def write(path: Path, shard_bytes: int = 600, **kw) -> Path:
    start = 0
    with StoreWriter(path, FEATURES, shard_bytes=shard_bytes, fsync=False, **kw) as w:
        for e, (n, task) in enumerate(zip(LENGTHS, TASKS)):
            instruction = "pick up the cube" if task == "pick" else None
            assert w.add_episode(task, episode(e, start, n), instruction=instruction) == e
            start += n
    return path


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    return write(tmp_path_factory.mktemp("store") / "s")


@pytest.fixture(scope="module")
def reference() -> dict:
    parts = []
    start = 0
    for e, n in enumerate(LENGTHS):
        parts.append(episode(e, start, n))
        start += n
    return {k: np.concatenate([p[k] for p in parts]) for k in FEATURES}


def test_metadata(store_path):
    s = Store.open(store_path)
    assert s.num_frames == sum(LENGTHS) == len(s)
    assert s.num_episodes == len(LENGTHS)
    assert s.task_names == ["pick", "place", "push", "stack"]
    assert s.num_tasks == 4
    assert s.task_instructions == ["pick up the cube", None, None, None]
    assert s.episode_lengths.dtype == np.int64
    assert s.episode_lengths.tolist() == LENGTHS
    assert s.episode_tasks.tolist() == [0, 1, 0, 2, 1, 0, 3]
    assert s.episode_starts.tolist() == np.concatenate([[0], np.cumsum(LENGTHS)[:-1]]).tolist()
    assert s.features == FEATURES
    assert list(s.features) == list(FEATURES), "declaration order is kept"
    assert s.path == store_path
    m = s.manifest
    assert m["format"] == FORMAT_NAME == "tempsample-store" and m["version"] == FORMAT_VERSION == 2
    assert m["totals"]["num_frames"] == sum(LENGTHS)
    assert len(m["shards"]) > 1, "the small shard_bytes must have split the store"
    with pytest.raises(ValueError):
        s.episode_lengths[0] = 3  # read-only views


def read_safetensors(path: Path) -> dict:
    """An independent reader of the safetensors format, to prove shards are valid files."""
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    assert (8 + n) % 8 == 0, "data starts 8-byte aligned"
    codes = {"F32": "<f4", "F64": "<f8", "U8": "u1", "BOOL": "?"}
    spans = sorted(tuple(v["data_offsets"]) for k, v in header.items() if k != "__metadata__")
    assert spans[0][0] == 0 and spans[-1][1] == len(raw) - 8 - n
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:])), "tensors are packed back to back"
    out = {}
    for name, v in header.items():
        if name == "__metadata__":
            continue
        b, e = v["data_offsets"]
        dtype = np.dtype(codes[v["dtype"]])
        assert (8 + n + b) % dtype.itemsize == 0, f"{name} is aligned to its element size"
        out[name] = np.frombuffer(raw[8 + n + b : 8 + n + e], dtype=dtype).reshape(v["shape"])
    return out


def test_shards_are_safetensors(store_path, reference):
    s = Store.open(store_path)
    offset = 0
    for entry in s.manifest["shards"]:
        tensors = read_safetensors(store_path / entry["file"])
        assert set(tensors) == set(FEATURES)
        n = entry["num_frames"]
        for name, arr in tensors.items():
            np.testing.assert_array_equal(arr, reference[name][offset : offset + n])
        offset += n
    assert offset == s.num_frames


def test_gather_rows(store_path, reference):
    s = Store.open(store_path)
    idx = np.array([0, 38, 5, 5, 17, 20], dtype=np.int32)
    b = s.gather(idx)
    for name in FEATURES:
        np.testing.assert_array_equal(b[name], reference[name][idx])
        assert b[name].dtype == reference[name].dtype
    starts = s.episode_starts
    ep = np.searchsorted(starts, idx, side="right") - 1
    assert b["index"].tolist() == idx.tolist()
    assert b["episode_index"].tolist() == ep.tolist()
    assert b["frame_index"].tolist() == (idx - starts[ep]).tolist()
    assert b["task_index"].tolist() == s.episode_tasks[ep].tolist()
    assert all(
        b[k].dtype == np.int64 for k in ("index", "episode_index", "frame_index", "task_index")
    )
    # Any integer dtype or a list works, and gives the same result.
    for alt in (idx.astype(np.uint8), idx.tolist(), idx.astype(np.int64)):
        np.testing.assert_array_equal(s.gather(alt)["action"], b["action"])
    # Episode hint gives the same rows.
    np.testing.assert_array_equal(s.gather(idx, episode_index=ep)["action"], b["action"])


def test_gather_windows_and_pads(store_path, reference):
    s = Store.open(store_path)
    deltas = {"observation.state": [-1, 0], "action": range(4)}
    idx = np.array([0, 5, 6, 17, 38])
    b = s.gather(idx, deltas=deltas)
    assert b["observation.state"].shape == (5, 2, 7)
    assert b["action"].shape == (5, 4, 2)
    assert b["observation.image"].shape == (5, 4, 4, 3), "no deltas: no time axis"
    assert b["observation.state_is_pad"].shape == (5, 2)
    assert "observation.image_is_pad" not in b
    # id 5 is the only frame of episode 1: every offset replicates it
    np.testing.assert_array_equal(b["action"][1, :, 0], [5, 5, 5, 5])
    assert b["action_is_pad"][1].tolist() == [False, True, True, True]
    assert b["observation.state_is_pad"][1].tolist() == [True, False]
    # id 0 is the first frame: -1 repeats frame 0
    np.testing.assert_array_equal(b["observation.state"][0, :, 0], [0, 0])
    # id 17 is the last frame of episode 2 (frames 6..17)
    np.testing.assert_array_equal(b["action"][3, :, 0], [17, 17, 17, 17])
    np.testing.assert_array_equal(b["action"][2, :, 0], [6, 7, 8, 9])
    assert not b["action_is_pad"][2].any()
    # numpy reference of the clamp rule
    ep = np.searchsorted(s.episode_starts, idx, side="right") - 1
    first, last = s.episode_starts[ep], s.episode_starts[ep] + s.episode_lengths[ep] - 1
    want = idx[:, None] + np.arange(4)[None]
    np.testing.assert_array_equal(
        b["action"], reference["action"][np.clip(want, first[:, None], last[:, None])]
    )


def test_out_reuses_buffers(store_path):
    s = Store.open(store_path)
    deltas = {"action": [0, 1, 2]}
    first = s.gather([1, 2, 3], deltas=deltas)
    again = s.gather([10, 20, 30], deltas=deltas, out=first)
    assert again["action"] is first["action"] and again["index"] is first["index"]
    np.testing.assert_array_equal(again["action"], s.gather([10, 20, 30], deltas=deltas)["action"])
    with pytest.raises(InvalidArgumentError, match="out\\['action'\\]"):
        s.gather([1, 2], deltas=deltas, out={"action": np.zeros((2, 3, 2), np.float32)})
    with pytest.raises(InvalidArgumentError, match="C-contiguous"):
        s.gather([1, 2], deltas=deltas, out={"action": np.zeros((2, 3, 4))[:, :, :2]})
    with pytest.raises(InvalidArgumentError, match="does not produce"):
        s.gather([1, 2], features=["done"], out={"action": np.zeros((2, 2))})


def test_features_selection_and_errors(store_path):
    s = Store.open(store_path)
    b = s.gather([3], features=["done"])
    assert set(b) == {"done", "index", "episode_index", "frame_index", "task_index"}
    with pytest.raises(UnknownFeatureError, match="observation.state, action") as e:
        s.gather([0], features=["nope"])
    assert isinstance(e.value, KeyError)
    with pytest.raises(UnknownFeatureError, match="nope"):
        s.gather([0], deltas={"nope": [0]})
    with pytest.raises(InvalidArgumentError, match="ints"):
        s.gather([0], deltas={"action": [0.5, 1.0]})
    with pytest.raises(InvalidArgumentError, match="non-empty"):
        s.gather([0], deltas={"action": []})
    with pytest.raises(InvalidArgumentError, match="not in features"):
        s.gather([0], features=["done"], deltas={"action": [0]})
    with pytest.raises(InvalidArgumentError, match="integers"):
        s.gather([0.0, 1.0])
    with pytest.raises(InvalidArgumentError, match="episode"):
        s.gather([6], episode_index=[1])


def test_out_of_range_ids(store_path):
    s = Store.open(store_path)
    n = s.num_frames
    with pytest.raises(GatherIndexError, match=f"index\\[1\\] = {n} .*{n} frames") as e:
        s.gather([0, n])
    assert isinstance(e.value, IndexError)
    with pytest.raises(GatherIndexError, match="-1"):
        s.gather([-1])
    with pytest.raises(GatherIndexError):
        s.gather(np.array([2**64 - 1], dtype=np.uint64))
    out = s.gather([], deltas={"action": [0, 1]})
    assert out["action"].shape == (0, 2, 2) and out["index"].shape == (0,)


def test_large_deltas_do_not_overflow(store_path):
    s = Store.open(store_path)
    b = s.gather([6], deltas={"action": [-(2**62), 2**62]})
    np.testing.assert_array_equal(b["action"][0, :, 0], [6, 17])
    assert b["action_is_pad"].all()


def test_schema_errors(tmp_path):
    good = episode(0, 0, 4)
    with StoreWriter(tmp_path / "s", FEATURES, fsync=False) as w:
        cases = [
            (
                {**good, "action": good["action"].astype(np.float32)},
                ".action..*float32.*expected float64",
            ),
            ({**good, "action": good["action"][:, :1]}, ".action..*\\[4, 1\\].*\\[T, 2\\]"),
            ({k: v for k, v in good.items() if k != "done"}, ".done..*missing"),
            ({**good, "reward": np.zeros(4)}, ".reward..*not in the store's schema"),
            ({k: v[:0] for k, v in good.items()}, "0 frames"),
            ({**good, "done": good["done"][:3]}, "3 frames.*4"),
            ({**good, "observation.image": good["observation.image"].astype(np.int64)}, "int64"),
            (
                {**good, "action": np.array([[0, 1], [2, np.nan], [0, 0], [1, 1]])},
                "NaN at frame 1, element 1.*allow_nan",
            ),
            ({**good, "action": np.full((4, 2), "x")}, "dtype"),
        ]
        for data, pattern in cases:
            with pytest.raises(SchemaError, match=pattern) as e:
                w.add_episode("pick", data)
            assert "episode 0" in str(e.value), str(e.value)
        # lists are converted to the declared dtype; failures above added nothing
        listed = {k: v.tolist() for k, v in good.items()}
        assert w.add_episode("pick", listed) == 0
        assert w.num_frames == 4
        with pytest.raises(SchemaError, match="episode 1"):
            w.add_episode("pick", {**good, "done": good["done"][:2]})
    s = Store.open(tmp_path / "s")
    np.testing.assert_array_equal(
        s.gather([0, 1, 2, 3])["observation.image"], good["observation.image"]
    )
    with pytest.raises(SchemaError, match="video"):
        StoreWriter(tmp_path / "v", {"cam": {"dtype": "video", "shape": [3]}})
    with pytest.raises(SchemaError, match="> 0"):
        StoreWriter(tmp_path / "v", {"x": {"dtype": "float32", "shape": [0]}})
    with pytest.raises(SchemaError):
        StoreWriter(tmp_path / "v", {})
    assert not (tmp_path / "v").exists(), "a rejected schema creates nothing"


def test_allow_nan(tmp_path):
    x = np.array([[np.nan], [np.inf], [1.0]], np.float16)
    with StoreWriter(
        tmp_path / "s", {"x": {"dtype": "float16", "shape": [1]}}, allow_nan=True, fsync=False
    ) as w:
        w.add_episode("t", {"x": x})
    got = Store.open(tmp_path / "s").gather([0, 1, 2])["x"]
    assert np.isnan(got[0, 0]) and np.isinf(got[1, 0]) and got[2, 0] == 1


def test_instruction_conflict(tmp_path):
    with StoreWriter(tmp_path / "s", {"x": {"dtype": "int8", "shape": []}}, fsync=False) as w:
        w.add_episode("t", {"x": np.zeros(2, np.int8)})
        w.add_episode("t", {"x": np.zeros(2, np.int8)}, instruction="later")
        with pytest.raises(InvalidArgumentError, match="already has instruction"):
            w.add_episode("t", {"x": np.zeros(2, np.int8)}, instruction="other")
    assert Store.open(tmp_path / "s").task_instructions == ["later"]


def test_exception_leaves_no_store(tmp_path):
    path = tmp_path / "s"
    with pytest.raises(RuntimeError):
        with StoreWriter(path, FEATURES, shard_bytes=100, fsync=False) as w:
            for e in range(4):
                w.add_episode("t", episode(e, 0, 5))
            raise RuntimeError("boom")
    assert not path.exists()
    with pytest.raises(StoreNotFoundError):
        Store.open(path)


def test_existing_store_and_overwrite(store_path, tmp_path):
    with pytest.raises(StoreExistsError, match="overwrite"):
        StoreWriter(store_path, FEATURES)
    Store.open(store_path)  # untouched
    path = write(tmp_path / "s")
    with StoreWriter(path, {"x": {"dtype": "int8", "shape": []}}, overwrite=True, fsync=False) as w:
        w.add_episode("t", {"x": np.arange(3, dtype=np.int8)})
    s = Store.open(path)
    assert s.num_frames == 3 and list(s.features) == ["x"]
    assert len(list((path / "shards").iterdir())) == 1, "old shards are gone"
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(StoreExistsError, match="notes.txt"):
        StoreWriter(tmp_path / "mine", FEATURES, overwrite=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_second_writer_fails_first_intact(tmp_path):
    path = tmp_path / "s"
    spec = {"x": {"dtype": "int32", "shape": []}}
    first = StoreWriter(path, spec, fsync=False)
    first.add_episode("t", {"x": np.arange(5, dtype=np.int32)})
    # A writer in another process: flock excludes it while the first is alive.
    code = f"""
from tempsample_rs.store import StoreWriter
from tempsample_rs.errors import StoreExistsError
try:
    StoreWriter({str(path)!r}, {spec!r}, overwrite=True)
except StoreExistsError as e:
    print("refused:", e)
    raise SystemExit(3)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env())
    assert r.returncode == 3, r.stdout + r.stderr
    assert "another writer" in r.stdout and str(os.getpid()) in r.stdout
    with pytest.raises(StoreExistsError):
        StoreWriter(path, spec)
    first.add_episode("t", {"x": np.arange(5, 8, dtype=np.int32)})
    first.commit()
    s = Store.open(path)
    assert s.gather(np.arange(8))["x"].tolist() == list(range(8))


def test_empty_store_policy(tmp_path):
    w = StoreWriter(tmp_path / "e", FEATURES, fsync=False)
    with pytest.raises(StoreError, match="no episodes"):
        w.commit()
    w.abort()
    assert not (tmp_path / "e").exists()
    with pytest.raises(StoreError, match="allow_empty"):
        with StoreWriter(tmp_path / "e", FEATURES, fsync=False):
            pass
    assert not (tmp_path / "e").exists()
    with StoreWriter(tmp_path / "e", FEATURES, allow_empty=True, fsync=False):
        pass
    s = Store.open(tmp_path / "e")
    assert (s.num_frames, s.num_episodes, s.num_tasks) == (0, 0, 0)
    assert s.episode_lengths.shape == (0,)
    assert s.gather([])["action"].shape == (0, 2)
    with pytest.raises(GatherIndexError, match="0 frames"):
        s.gather([0])
    assert s.verify() == []


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return env


def test_killed_writer_leaves_no_valid_store(tmp_path):
    path = tmp_path / "s"
    code = f"""
import os, signal, numpy as np
from tempsample_rs.store import StoreWriter
w = StoreWriter({str(path)!r}, {{"x": {{"dtype": "float32", "shape": [64]}}}}, shard_bytes=4096)
for e in range(10):
    w.add_episode("t", {{"x": np.ones((20, 64), np.float32)}})
os.kill(os.getpid(), signal.SIGKILL)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env())
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert len(list((path / "shards").iterdir())) >= 5
    with pytest.raises(StoreCorruptError, match="not a committed store.*shard file"):
        Store.open(path)
    problems = verify(path)
    assert len(problems) == 1 and "no manifest.json" in problems[0]
    with pytest.raises(StoreExistsError, match="incomplete store"):
        StoreWriter(path, FEATURES)
    with StoreWriter(path, {"x": {"dtype": "int8", "shape": []}}, overwrite=True, fsync=False) as w:
        w.add_episode("t", {"x": np.zeros(1, np.int8)})
    assert Store.open(path).num_frames == 1


def test_gc_without_commit_warns_and_cleans(tmp_path):
    w = StoreWriter(tmp_path / "s", FEATURES, fsync=False)
    w.add_episode("t", episode(0, 0, 3))
    with pytest.warns(ResourceWarning, match="without commit"):
        w.__del__()
    w._done = True
    del w
    assert not (tmp_path / "s").exists()


def test_pickle_reopens(store_path):
    s = Store.open(store_path, advice="normal")
    t = pickle.loads(pickle.dumps(s))
    assert t.path == s.path and t.num_frames == s.num_frames
    np.testing.assert_array_equal(t.gather([4, 9])["action"], s.gather([4, 9])["action"])
    with pytest.raises(InvalidArgumentError, match="advice"):
        Store.open(store_path, advice="fast")


def _big_store(path: Path) -> Path:
    spec = {"x": {"dtype": "uint8", "shape": [4096]}}
    rng = np.random.default_rng(0)
    with StoreWriter(path, spec, shard_bytes=1 << 20, fsync=False) as w:
        for e in range(20):
            w.add_episode(f"t{e % 3}", {"x": rng.integers(0, 255, (50, 4096), dtype=np.uint8)})
    return path


def test_threads_agree(tmp_path):
    s = Store.open(_big_store(tmp_path / "big"))
    idx = np.random.default_rng(1).integers(0, s.num_frames, 300)
    one = s.gather(idx, deltas={"x": range(-2, 8)}, threads=1)
    for threads in (2, 4):
        many = s.gather(idx, deltas={"x": range(-2, 8)}, threads=threads)
        for k in one:
            np.testing.assert_array_equal(one[k], many[k])
    with pytest.raises(InvalidArgumentError, match="threads"):
        s.gather(idx, threads=0)


def test_fork_safety(tmp_path):
    """The DataLoader forks after the parent used the (multi-threaded) gather."""
    path = _big_store(tmp_path / "big")
    code = textwrap.dedent(
        f"""
        import os, sys, numpy as np
        from tempsample_rs.store import Store
        s = Store.open({str(path)!r})
        idx = np.random.default_rng(0).integers(0, s.num_frames, 400)
        want = s.gather(idx, deltas={{"x": range(8)}}, threads=2)["x"]  # starts the pool
        pids = []
        for _ in range(2):
            pid = os.fork()
            if pid == 0:
                got = s.gather(idx, deltas={{"x": range(8)}}, threads=2)["x"]
                os._exit(0 if np.array_equal(got, want) else 1)
            pids.append(pid)
        codes = [os.waitpid(p, 0)[1] for p in pids]
        print(codes)
        sys.exit(0 if codes == [0, 0] else 1)
        """
    )
    # A hang (child waiting on threads that do not exist) shows up as a timeout.
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=60
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_multiprocessing_fork_context(tmp_path):
    import multiprocessing as mp

    s = Store.open(_big_store(tmp_path / "big"))
    idx = np.arange(0, s.num_frames, 7)
    s.gather(idx, threads=2)
    ctx = mp.get_context("fork")
    with ctx.Pool(2) as pool:
        sums = pool.map(_child_sum, [(s, idx)] * 2)
    assert sums == [int(s.gather(idx)["x"].sum())] * 2


def _child_sum(args) -> int:
    store, idx = args
    return int(store.gather(idx, threads=2)["x"].sum())


def test_open_many_shards(tmp_path):
    # Correctness only: how long opening takes is measured by benchmarks, never by tests.
    path = tmp_path / "many"
    n = 10_000
    with StoreWriter(path, {"x": {"dtype": "int64", "shape": []}}, shard_bytes=1, fsync=False) as w:
        for e in range(n):
            w.add_episode("t", {"x": np.array([e])})
    s = Store.open(path)
    assert len(s.manifest["shards"]) == n
    assert s.gather([0, 5000, n - 1])["x"].tolist() == [0, 5000, n - 1]
    del s
    shutil.rmtree(path)  # 10k files: don't leave them for pytest's basetemp rotation


def test_error_classes_importable():
    import tempsample_rs.errors as errors

    for name in ("StoreError", "StoreCorruptError", "SchemaError", "GatherIndexError"):
        assert issubclass(getattr(errors, name), errors.TempsampleError)


def test_gather_releases_the_gil(tmp_path):
    """While one thread is inside a gather, another runs Python code.

    No timing: with an endless switch interval a thread gives the GIL up only by blocking or by
    releasing it. The main thread waits for the worker to start, so it can only run again before
    the worker's gather ends if the gather released the GIL.
    """
    import sys
    import threading

    spec = {"x": {"dtype": "uint8", "shape": [2048]}}
    with StoreWriter(tmp_path / "s", spec, fsync=False) as w:
        for _ in range(8):
            w.add_episode("t", {"x": np.ones((512, 2048), np.uint8)})
    s = Store.open(tmp_path / "s")
    idx = np.random.default_rng(0).integers(0, s.num_frames, 8000)
    deltas = {"x": range(8)}
    out = s.gather(idx, deltas=deltas, threads=1)
    started, finished = threading.Event(), threading.Event()

    def one_gather() -> None:
        started.set()
        s.gather(idx, deltas=deltas, out=out, threads=1)
        finished.set()

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e6)
    try:
        worker = threading.Thread(target=one_gather)
        worker.start()
        started.wait()
        ran_during_gather = not finished.is_set()
    finally:
        sys.setswitchinterval(interval)
    worker.join()
    assert ran_during_gather, "the main thread ran only after the gather ended: it held the GIL"


def test_overwrite_refuses_foreign_files_without_breaking_the_store(tmp_path):
    """A store with a file the writer does not know stays intact when overwrite is refused."""
    path = tmp_path / "s"
    feats = {"x": {"dtype": "float32", "shape": [1]}}
    with StoreWriter(path, features=feats) as w:
        w.add_episode("a", {"x": np.zeros((3, 1), np.float32)})
    (path / "notes.txt").write_text("mine")
    with pytest.raises(StoreExistsError, match="notes.txt"):
        StoreWriter(path, features=feats, overwrite=True)
    assert Store.open(path).num_frames == 3
