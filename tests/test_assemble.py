"""assemble_stores / tempsample assemble: links, tasks, statistics, sidecars, crash safety."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs import assemble as assemble_mod
from tempsample_rs.assemble import assemble_stores
from tempsample_rs.cli import main as cli_main
from tempsample_rs.store import verify

FEATURES = {
    "obs": {"dtype": "float32", "shape": [3]},
    "act": {"dtype": "int16", "shape": []},
    "flag": {"dtype": "bool", "shape": [2]},
}


def _episodes(n=18, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        t = int(rng.integers(1, 40))
        out.append(
            (
                f"task{int(rng.integers(3))}",
                {
                    # A large offset: a naive sum-of-squares merge would lose the variance.
                    "obs": (rng.normal(size=(t, 3)) + 1e4).astype(np.float32),
                    "act": rng.integers(-300, 300, size=t).astype(np.int16),
                    "flag": rng.random((t, 2)) < 0.3,
                },
            )
        )
    return out


def _write(path, episodes, features=FEATURES, shard_bytes=700, instruction=True, **kw):
    with ts.StoreWriter(path, features, shard_bytes=shard_bytes, **kw) as w:
        for task, data in episodes:
            w.add_episode(
                task,
                {k: v for k, v in data.items() if k in features},
                instruction=f"do {task}" if instruction else None,
            )
    return path


@pytest.fixture
def split(tmp_path):
    """A store written at once, and the same episodes written as three parts."""
    eps = _episodes()
    whole = _write(tmp_path / "whole", eps)
    cuts = [(0, 6), (6, 7), (7, 18)]
    parts = [_write(tmp_path / f"part{k}", eps[lo:hi]) for k, (lo, hi) in enumerate(cuts)]
    return whole, parts, tmp_path


def assert_same_store(a: ts.Store, b: ts.Store, stats_rtol=1e-12):
    """Episode for episode, value for value; statistics to float64 rounding."""
    assert a.task_names == b.task_names
    assert a.task_instructions == b.task_instructions
    np.testing.assert_array_equal(a.episode_lengths, b.episode_lengths)
    np.testing.assert_array_equal(a.episode_tasks, b.episode_tasks)
    assert a.features == b.features
    ga, gb = a.gather(np.arange(a.num_frames)), b.gather(np.arange(b.num_frames))
    assert ga.keys() == gb.keys()
    for k in ga:
        np.testing.assert_array_equal(ga[k], gb[k], err_msg=k)
        assert ga[k].dtype == gb[k].dtype
    sa, sb = a.stats, b.stats
    assert (sa is None) == (sb is None)
    if sa is None:
        return
    groups = [(sa["features"], sb["features"])]
    assert sa["tasks"].keys() == sb["tasks"].keys()
    groups += [(sa["tasks"][t], sb["tasks"][t]) for t in sa["tasks"]]
    for ga_, gb_ in groups:
        assert ga_.keys() == gb_.keys()
        for f in ga_:
            assert ga_[f]["count"] == gb_[f]["count"]
            for key in ("min", "max"):
                np.testing.assert_array_equal(ga_[f][key], gb_[f][key])
            for key in ("mean", "std"):
                np.testing.assert_allclose(
                    np.asarray(gb_[f][key], float), np.asarray(ga_[f][key], float), rtol=stats_rtol
                )


def test_parts_equal_one_writer_and_shards_are_linked(split):
    whole, parts, tmp = split
    report = assemble_stores(parts, tmp / "out", progress=False)
    out = ts.Store.open(tmp / "out")
    assert_same_store(ts.Store.open(whole), out)
    assert out.verify() == []
    n_shards = sum(len(ts.Store.open(p).manifest["shards"]) for p in parts)
    assert report.num_shards == n_shards == report.linked_shards and report.copied_shards == 0
    first = ts.Store.open(parts[0]).manifest["shards"][0]["file"]
    assert os.path.samefile(parts[0] / first, tmp / "out" / "shards/shard-000000.safetensors")
    # Parts are untouched and still open.
    for p in parts:
        assert ts.Store.open(p).verify() == []


def test_copy_path_forced_and_across_filesystems(split, monkeypatch, capsys):
    whole, parts, tmp = split
    report = assemble_stores(parts, tmp / "copied", link="copy", progress=True)
    assert report.copied_shards == report.num_shards and report.linked_shards == 0
    assert report.copied_bytes > 0
    assert "assemble (copy)" in capsys.readouterr().err  # the progress bar
    for shard in (tmp / "copied" / "shards").iterdir():
        assert os.stat(shard).st_nlink == 1
    assert_same_store(ts.Store.open(whole), ts.Store.open(tmp / "copied"))

    # A link that fails with EXDEV (another filesystem) falls back to copying, with a notice.
    def exdev(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(assemble_mod.os, "link", exdev)
    notices = []
    report = assemble_stores(parts, tmp / "xdev", progress=False, log=notices.append)
    assert report.copied_shards == report.num_shards
    assert "another filesystem" in notices[0]
    assert_same_store(ts.Store.open(whole), ts.Store.open(tmp / "xdev"))
    with pytest.raises(ts.StoreError, match="cannot hard-link"):
        assemble_stores(parts, tmp / "strict", link="hardlink", progress=False)
    assert not (tmp / "strict").exists()  # the failed assemble removed what it made


def test_tampered_part_shard_is_caught_on_copy(split):
    _, parts, tmp = split
    shard = parts[1] / "shards" / "shard-000000.safetensors"
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ts.StoreCorruptError, match="was the part modified"):
        assemble_stores(parts, tmp / "out", link="copy", progress=False)
    assert not (tmp / "out").exists()


def test_tasks_merge_by_name_and_names_namespace(tmp_path):
    a = _write(tmp_path / "a", [("pick", _episodes(1)[0][1]), ("push", _episodes(1, 1)[0][1])])
    b = _write(tmp_path / "b", [("place", _episodes(1, 2)[0][1]), ("pick", _episodes(1, 3)[0][1])])
    assemble_stores([a, b], tmp_path / "merged", progress=False)
    st = ts.Store.open(tmp_path / "merged")
    assert st.task_names == ["pick", "push", "place"]
    assert st.episode_tasks.tolist() == [0, 1, 2, 0]
    picks = int(st.episode_lengths[st.episode_tasks == 0].sum())
    assert st.stats["tasks"]["pick"]["obs"]["count"] == picks
    rc = cli_main(
        ["assemble", f"koch={a}", f"aloha={b}", "--out", str(tmp_path / "ns"), "--no-progress"]
    )
    assert rc == 0
    st = ts.Store.open(tmp_path / "ns")
    assert st.task_names == ["koch/pick", "koch/push", "aloha/place", "aloha/pick"]
    from tempsample_rs.ingest import combine

    names, of_task = combine.task_datasets(st)
    assert names == ["koch", "aloha"] and of_task.tolist() == [0, 0, 1, 1]
    meta = combine.read_sources(st)
    assert meta["source_episodes"].tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]
    assert [s["episodes"] for s in meta["sources"]] == [[0, 2], [2, 4]]


def test_different_schemas_name_the_feature_or_keep_common(tmp_path, capsys):
    eps = _episodes(6)
    a = _write(tmp_path / "a", eps[:3])
    narrow = {k: v for k, v in FEATURES.items() if k != "flag"}
    b = _write(tmp_path / "b", eps[3:], features=narrow)
    with pytest.raises(ts.SchemaError, match="feature 'flag' is bool\\[2\\] in part .* absent"):
        assemble_stores([a, b], tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    wider = dict(FEATURES, act={"dtype": "int32", "shape": []})
    eps32 = [(t, dict(d, act=d["act"].astype(np.int32))) for t, d in eps[3:]]
    c = _write(tmp_path / "c", eps32, features=wider)
    rc = cli_main(["assemble", str(a), str(c), "--out", str(tmp_path / "o2"), "--no-progress"])
    assert rc == 1 and "feature 'act' is int16[] in part" in capsys.readouterr().err
    # --features common: 'flag' dropped; part a's shards are rewritten without it, b linked.
    report = assemble_stores([a, b], tmp_path / "common", features="common", progress=False)
    assert report.dropped_features == {0: ["flag"]}
    assert report.linked_shards == len(ts.Store.open(b).manifest["shards"])
    st = ts.Store.open(tmp_path / "common")
    assert list(st.features) == ["obs", "act"] and st.verify() == []
    ref = _write(tmp_path / "ref", eps, features=narrow)
    assert_same_store(ts.Store.open(ref), st)


def test_sidecars_of_ingested_datasets_merge(tmp_path):
    from tempsample_rs.ingest import combine

    class Reader:
        format = "lerobot"
        skipped: dict = {}
        num_episodes = None

        def __init__(self, name, eps):
            self.name, self.path, self._eps = name, tmp_path, eps
            self.features = {k: dict(v) for k, v in FEATURES.items()}
            self.metadata = {"fps": 10}

        def episodes(self):
            for i, (task, data) in enumerate(self._eps):
                yield combine.SourceEpisode(task, task, data, source_index=10 + i)

    eps = _episodes(9)
    r1, r2, r3 = Reader("koch", eps[:4]), Reader("aloha", eps[4:7]), Reader("bridge", eps[7:])
    combine.ingest_sources([r1, r2, r3], tmp_path / "all", progress=False)
    combine.ingest_sources([r1, r2], tmp_path / "ab", progress=False)
    combine.ingest_sources([r3], tmp_path / "c", progress=False)
    assemble_stores([tmp_path / "ab", tmp_path / "c"], tmp_path / "out", progress=False)
    a, b = ts.Store.open(tmp_path / "all"), ts.Store.open(tmp_path / "out")
    assert_same_store(a, b)
    ma, mb = combine.read_sources(a), combine.read_sources(b)
    np.testing.assert_array_equal(ma.pop("source_episodes"), mb.pop("source_episodes"))
    assert ma == mb
    with pytest.raises(ts.IngestError, match="different sources named \\['bridge'\\]"):
        assemble_stores([tmp_path / "all", tmp_path / "c"], tmp_path / "dup", progress=False)
    with pytest.raises(ts.InvalidArgumentError, match="already named by dataset"):
        assemble_stores([tmp_path / "c"], tmp_path / "x", names=["n"], progress=False)


def test_refusals(split):
    whole, parts, tmp = split
    with pytest.raises(ts.InvalidArgumentError, match="URL"):
        assemble_stores(["https://example.com/store", *parts], tmp / "out", progress=False)
    with pytest.raises(ts.InvalidArgumentError, match="at least one"):
        assemble_stores([], tmp / "out")
    with pytest.raises(ts.InvalidArgumentError, match="link"):
        assemble_stores(parts, tmp / "out", link="symlink")
    with pytest.raises(ts.StoreExistsError, match="already holds a store"):
        assemble_stores(parts, whole, progress=False)
    assert ts.Store.open(whole).verify() == []
    (tmp / "foreign").mkdir()
    (tmp / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ts.StoreExistsError, match="notes.txt"):
        assemble_stores(parts, tmp / "foreign", overwrite=True, progress=False)
    assert (tmp / "foreign" / "notes.txt").read_text() == "mine"
    # overwrite replaces a committed store
    assemble_stores(parts[:1], tmp / "again", progress=False)
    assemble_stores(parts, tmp / "again", overwrite=True, progress=False)
    assert_same_store(ts.Store.open(whole), ts.Store.open(tmp / "again"))


def test_parts_without_stats(tmp_path):
    eps = _episodes(4)
    a = _write(tmp_path / "a", eps[:2], stats=False)
    b = _write(tmp_path / "b", eps[2:])
    report = assemble_stores([a, b], tmp_path / "out", progress=False)
    assert ts.Store.open(tmp_path / "out").stats is None
    assert any("no statistics" in n for n in report.notes)


def test_nan_statistics_stay_null(tmp_path):
    feats = {"x": {"dtype": "float64", "shape": [2]}}
    a = _write(
        tmp_path / "a", [("t", {"x": np.array([[1.0, np.nan], [2.0, 3.0]])})], feats, allow_nan=True
    )
    b = _write(tmp_path / "b", [("t", {"x": np.array([[5.0, 1.0]])})], feats, allow_nan=True)
    assemble_stores([a, b], tmp_path / "out", progress=False)
    s = ts.Store.open(tmp_path / "out").stats["features"]["x"]
    assert s["count"] == 3 and s["mean"][1] is None and s["max"][1] is None
    assert s["mean"][0] == pytest.approx(8 / 3) and s["min"][0] == 1.0


_KILL = textwrap.dedent(
    """
    import os, signal, sys
    from tempsample_rs import assemble as a
    at = sys.argv[3]
    real_link, real_write = a.os.link, a._write_atomic
    n = [0]
    def link(src, dst):
        n[0] += 1
        if at == "link" and n[0] == 3:
            os.kill(os.getpid(), signal.SIGKILL)
        real_link(src, dst)
    def write(path, data, fsync):
        if at == "manifest" and path.name == "manifest.json":
            os.kill(os.getpid(), signal.SIGKILL)
        return real_write(path, data, fsync)
    a.os.link, a._write_atomic = link, write
    a.assemble_stores(sys.argv[1].split(","), sys.argv[2], progress=False)
    """
)


@pytest.mark.parametrize("at", ["link", "manifest"])
def test_killed_assemble_leaves_nothing_valid_and_parts_intact(split, at):
    whole, parts, tmp = split
    before = {p: {f: f.read_bytes() for f in p.rglob("*") if f.is_file()} for p in parts}
    out = tmp / "out"
    proc = subprocess.run(
        [sys.executable, "-c", _KILL, ",".join(map(str, parts)), str(out), at],
        capture_output=True,
    )
    assert proc.returncode == -9, proc.stderr.decode()
    assert out.exists() and not (out / "manifest.json").exists()
    with pytest.raises(ts.StoreCorruptError, match="not a committed store"):
        ts.Store.open(out)
    assert verify(out) != []
    for p in parts:
        assert {f: f.read_bytes() for f in p.rglob("*") if f.is_file()} == before[p]
        assert ts.Store.open(p).verify() == []
    with pytest.raises(ts.StoreExistsError, match="incomplete store"):
        assemble_stores(parts, out, progress=False)
    assemble_stores(parts, out, overwrite=True, progress=False)
    assert_same_store(ts.Store.open(whole), ts.Store.open(out))


def test_cli_json_report(split, capsys):
    _, parts, tmp = split
    rc = cli_main(
        ["assemble", *map(str, parts), "--out", str(tmp / "o"), "--json", "--no-progress"]
    )
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["num_parts"] == 3 and doc["num_episodes"] == 18 and Path(doc["path"]) == tmp / "o"
