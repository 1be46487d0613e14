"""ingest --workers N: parts per unit + assemble equal a single-process ingest, for every N."""

from __future__ import annotations

import os
import shutil
import signal

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs.cli import main as cli_main
from tempsample_rs.ingest import combine
from tempsample_rs.ingest.lerobot import LeRobotReader
from tempsample_rs.ingest.parts import ingest_parallel, plan_units
from tempsample_rs.ingest.rlds import RLDSReader
from test_assemble import assert_same_store

pa = pytest.importorskip("pyarrow")

from test_ingest_lerobot import EPISODES as LR_EPISODES  # noqa: E402
from test_ingest_lerobot import make_lerobot  # noqa: E402
from test_ingest_rlds import make_rlds  # noqa: E402

RLDS_SHARDS = ((0, 1), (2,), (), (3, 4))  # an empty TFRecord file is a unit without a part


def _table(store: ts.Store) -> bytes:
    """The episode table file: byte for byte the same for every N."""
    return (store.path / "episodes.bin").read_bytes()


def assert_same_sidecars(a: ts.Store, b: ts.Store):
    ma, mb = combine.read_sources(a), combine.read_sources(b)
    np.testing.assert_array_equal(ma.pop("source_episodes"), mb.pop("source_episodes"))
    for row in ma["sources"] + mb["sources"]:
        assert "unit" not in row
    assert ma == mb


def _ingest_cli(fmt, sources, out, *extra):
    rc = cli_main(["ingest", fmt, *sources, "--out", str(out), "--no-progress", *extra])
    assert rc == 0


def test_rlds_parts_equal_single_process(tmp_path):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    _ingest_cli("rlds", [str(src)], tmp_path / "single")
    single = ts.Store.open(tmp_path / "single")
    tables = set()
    for n in (1, 2, 3):
        out = tmp_path / f"w{n}"
        _ingest_cli("rlds", [str(src)], out, "--workers", str(n), "--unit-mib", "0.0000001")
        st = ts.Store.open(out)
        assert_same_store(single, st)
        assert_same_sidecars(single, st)
        assert len(st.manifest["shards"]) == 3  # one part per non-empty TFRecord file
        assert not (tmp_path / f"w{n}.parts").exists()
        tables.add(_table(st))
    assert len(tables) == 1


def test_rlds_unknown_shard_lengths_number_episodes_in_assemble(tmp_path):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    info = src / "dataset_info.json"
    info.write_text(info.read_text().replace('"shardLengths"', '"otherLengths"'))
    reader = RLDSReader(src)
    units = plan_units([reader], 1)
    assert [reader.unit_reader(u.items, u.index, u.count).unit["numbering"] for u in units] == [
        "source",  # the first file: nothing before it
        "local",
        "local",  # the empty file and the one after it: one unit
    ]
    combine.ingest_sources([RLDSReader(src)], tmp_path / "single", progress=False)
    ingest_parallel([RLDSReader(src)], tmp_path / "par", workers=2, unit_bytes=1, progress=False)
    a, b = ts.Store.open(tmp_path / "single"), ts.Store.open(tmp_path / "par")
    assert_same_store(a, b)
    assert_same_sidecars(a, b)
    with pytest.raises(ts.IngestError, match="shardLengths"):
        plan_units([RLDSReader(src, max_episodes=3)], 1)


def test_rlds_max_episodes(tmp_path):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    for n in (1, 2):
        kw = dict(progress=False)
        combine.ingest_sources([RLDSReader(src, max_episodes=4)], tmp_path / f"s{n}", **kw)
        ingest_parallel(
            [RLDSReader(src, max_episodes=4)], tmp_path / f"p{n}", workers=n, unit_bytes=1, **kw
        )
        a, b = ts.Store.open(tmp_path / f"s{n}"), ts.Store.open(tmp_path / f"p{n}")
        assert b.num_episodes == 4
        assert_same_store(a, b)
        assert_same_sidecars(a, b)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_lerobot_parts_equal_single_process(tmp_path, version):
    src = tmp_path / "koch"
    make_lerobot(src, version, LR_EPISODES)
    sources = [f"koch={src}", f"aloha={src}"]  # two sources: units of each, in order
    _ingest_cli("lerobot", sources, tmp_path / "single")
    single = ts.Store.open(tmp_path / "single")
    tables = set()
    for n in (1, 2, 3):
        out = tmp_path / f"w{n}"
        _ingest_cli("lerobot", sources, out, "--workers", str(n), "--unit-mib", "0.0000001")
        st = ts.Store.open(out)
        assert_same_store(single, st)
        assert_same_sidecars(single, st)
        tables.add(_table(st))
    assert len(tables) == 1
    units = plan_units([LeRobotReader(src)], 1)
    assert len(units) == (5 if version == "v2.1" else 3)  # v2: a file per episode; v3: 2 per file


def test_units_group_files_up_to_unit_bytes(tmp_path):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    reader = RLDSReader(src)
    sizes = [s for _, s in reader.units()]
    assert sizes[2] == 0  # an empty file does not fill its unit
    assert [u.items for u in plan_units([reader], 1)] == [[0], [1], [2, 3]]
    assert [u.items for u in plan_units([reader], sizes[0] + 1)] == [[0, 1], [2, 3]]
    assert [u.items for u in plan_units([reader], 1 << 30)] == [[0, 1, 2, 3]]


class _KillingReader(LeRobotReader):
    """Kills its own process while reading unit ``kill_unit`` (a worker that dies)."""

    kill_unit = 1

    def episodes(self):
        if self.unit is not None and self.unit["index"] == self.kill_unit:
            os.kill(os.getpid(), signal.SIGKILL)
        yield from super().episodes()


def test_killed_worker_leaves_nothing_valid_and_rerun_resumes(tmp_path):
    src = tmp_path / "koch"
    make_lerobot(src, "v2.1", LR_EPISODES)
    out = tmp_path / "out"
    with pytest.raises(ts.IngestError, match="worker process died"):
        ingest_parallel([_KillingReader(src)], out, workers=2, unit_bytes=1, progress=False)
    assert not (out / "manifest.json").exists()
    if out.exists():
        with pytest.raises(ts.StoreCorruptError):
            ts.Store.open(out)
    assert (tmp_path / "out.parts" / "plan.json").exists()
    notices = []
    ingest_parallel(
        [LeRobotReader(src)], out, workers=2, unit_bytes=1, progress=False, log=notices.append
    )
    combine.ingest_sources([LeRobotReader(src)], tmp_path / "single", progress=False)
    a, b = ts.Store.open(tmp_path / "single"), ts.Store.open(out)
    assert_same_store(a, b)
    assert_same_sidecars(a, b)


def test_killed_assemble_then_rerun_completes(tmp_path, monkeypatch):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    out = tmp_path / "out"
    from tempsample_rs import assemble

    real = assemble._write_atomic

    def die_at_manifest(path, data, fsync):
        if path.name == "manifest.json":
            raise KeyboardInterrupt  # stands in for a kill: the files before it stay
        return real(path, data, fsync)

    monkeypatch.setattr(assemble, "_write_atomic", die_at_manifest)
    with pytest.raises(KeyboardInterrupt):
        ingest_parallel([RLDSReader(src)], out, workers=1, unit_bytes=1, progress=False)
    assert not (out / "manifest.json").exists()
    monkeypatch.setattr(assemble, "_write_atomic", real)
    ingest_parallel([RLDSReader(src)], out, workers=1, unit_bytes=1, progress=False)
    combine.ingest_sources([RLDSReader(src)], tmp_path / "single", progress=False)
    assert_same_store(ts.Store.open(tmp_path / "single"), ts.Store.open(out))


def test_existing_store_needs_overwrite_and_foreign_parts_dir(tmp_path):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    out = tmp_path / "out"
    ingest_parallel([RLDSReader(src)], out, workers=1, unit_bytes=1, progress=False)
    with pytest.raises(ts.IngestError, match="already holds a store"):
        ingest_parallel([RLDSReader(src)], out, workers=1, unit_bytes=1, progress=False)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "x.txt").write_text("keep")
    with pytest.raises(ts.IngestError, match="not a parts directory"):
        ingest_parallel(
            [RLDSReader(src)],
            out,
            workers=1,
            overwrite=True,
            parts_dir=tmp_path / "mine",
            progress=False,
        )
    assert (tmp_path / "mine" / "x.txt").read_text() == "keep"
    ingest_parallel(
        [RLDSReader(src)],
        out,
        workers=1,
        unit_bytes=1,
        overwrite=True,
        keep_parts=True,
        progress=False,
    )
    assert (tmp_path / "out.parts" / "plan.json").exists()
    shutil.rmtree(tmp_path / "out.parts")


class _FailingReader(LeRobotReader):
    """Raises in unit ``fail_unit`` (bad input found halfway through an ingest)."""

    fail_unit = 3

    def episodes(self):
        if self.unit is not None and self.unit["index"] == self.fail_unit:
            raise ts.IngestError("bad unit")
        yield from super().episodes()


def test_rerun_reuses_finished_parts(tmp_path):
    src = tmp_path / "koch"
    make_lerobot(src, "v2.1", LR_EPISODES)
    out = tmp_path / "out"
    with pytest.raises(ts.IngestError, match="bad unit"):
        ingest_parallel([_FailingReader(src)], out, workers=1, unit_bytes=1, progress=False)
    assert not out.exists()
    notices = []
    ingest_parallel(
        [LeRobotReader(src)], out, workers=1, unit_bytes=1, progress=False, log=notices.append
    )
    assert "resuming: 3 of 5 parts are done" in " ".join(notices)
    combine.ingest_sources([LeRobotReader(src)], tmp_path / "single", progress=False)
    assert_same_store(ts.Store.open(tmp_path / "single"), ts.Store.open(out))
    # Another plan (other unit size) starts over instead of mixing parts of two plans.
    with pytest.raises(ts.IngestError, match="bad unit"):
        ingest_parallel(
            [_FailingReader(src)], tmp_path / "o2", workers=1, unit_bytes=1, progress=False
        )
    notices.clear()
    ingest_parallel(
        [LeRobotReader(src)],
        tmp_path / "o2",
        workers=1,
        unit_bytes=1 << 30,
        progress=False,
        log=notices.append,
    )
    assert not any("resuming" in n for n in notices)
    assert_same_store(ts.Store.open(tmp_path / "single"), ts.Store.open(tmp_path / "o2"))


@pytest.fixture(scope="module")
def mcap_demos(tmp_path_factory):
    pytest.importorskip("mujoco")
    pytest.importorskip("mcap")
    from tempsample_rs.sim.record import record_demos

    out = tmp_path_factory.mktemp("mcap")
    record_demos({"press_button": 2, "close_drawer": 1}, out, seed=5, progress=False)
    good = sorted(out.glob("*.mcap"))[0]
    (out / "m_truncated.mcap").write_bytes(good.read_bytes()[:2000])  # skipped, in its own unit
    return out


def test_mcap_parts_equal_single_process(mcap_demos, tmp_path, capsys):
    from tempsample_rs.ingest.mcap import ingest_mcap

    single_summary = ingest_mcap(mcap_demos, tmp_path / "single", progress=False)
    assert single_summary.episodes == 3 and len(single_summary.skipped) == 1
    single = ts.Store.open(tmp_path / "single")
    tables = set()
    for n in (1, 2, 3):
        out = tmp_path / f"w{n}"
        args = ["ingest", "mcap", str(mcap_demos), "--out", str(out), "--quiet"]
        assert cli_main([*args, "--workers", str(n), "--unit-mib", "0.0000001"]) == 0
        printed = capsys.readouterr().out
        assert "ingested 3 of 4 files" in printed and "m_truncated.mcap" in printed
        st = ts.Store.open(out)
        assert_same_store(single, st)
        assert len(st.manifest["shards"]) == 3  # a part per readable file
        tables.add(_table(st))
    assert len(tables) == 1


def test_features_subset_and_sidecar_reasons(tmp_path):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    for features in (["action", "reward"], "all"):
        kw = dict(features=features, progress=False)
        combine.ingest_sources([RLDSReader(src)], tmp_path / "single", overwrite=True, **kw)
        ingest_parallel(
            [RLDSReader(src)], tmp_path / "par", workers=1, unit_bytes=1, overwrite=True, **kw
        )
        a, b = ts.Store.open(tmp_path / "single"), ts.Store.open(tmp_path / "par")
        assert_same_store(a, b)
        assert_same_sidecars(a, b)
    assert list(ts.Store.open(tmp_path / "single").features) != ["action", "reward"]


def test_job_array_slices_then_assemble(tmp_path, capsys):
    """Three 'machines' each ingest their slice of the units into a shared parts directory;
    one assemble builds the store a single process writes."""
    src = tmp_path / "koch"
    make_lerobot(src, "v2.1", LR_EPISODES)
    out, parts = tmp_path / "out", tmp_path / "shared" / "parts"
    common = ["--parts-dir", str(parts), "--unit-mib", "0.0000001"]
    _ingest_cli("lerobot", [str(src)], out, *common, "--slice", "1/3")
    assert not out.exists()
    rc = cli_main(["assemble", "--parts-dir", str(parts), "--out", str(out), "--no-progress"])
    assert rc == 1 and "3 of 5 units are not done yet (units 0, 2, 3)" in capsys.readouterr().err
    for i in (0, 2):
        _ingest_cli("lerobot", [str(src)], out, *common, "--slice", f"{i}/3")
    rc = cli_main(["assemble", "--parts-dir", str(parts), "--out", str(out), "--no-progress"])
    assert rc == 0
    combine.ingest_sources([LeRobotReader(src)], tmp_path / "single", progress=False)
    a, b = ts.Store.open(tmp_path / "single"), ts.Store.open(out)
    assert_same_store(a, b)
    assert_same_sidecars(a, b)
    assert cli_main(["ingest", "lerobot", str(src), "--out", str(out), "--slice", "3/3"]) == 1
    assert "--slice '3/3'" in capsys.readouterr().err
