"""Hostile and damaged inputs: manifest paths, length fields, read-only use, concurrent writers."""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from tempsample_rs.errors import (
    IngestError,
    StoreCorruptError,
    StoreFormatError,
)
from tempsample_rs.ingest.mcap_limits import MCAP_MAGIC, McapSizeError, check_mcap_record_sizes
from tempsample_rs.ingest.tfrecord import TFRecordError, masked_crc32c, read_records
from tempsample_rs.store import Store, StoreWriter, verify

SPEC = {
    "state": {"dtype": "float32", "shape": [3]},
    "image": {"dtype": "uint8", "shape": [2, 2, 3]},
}
HUGE = 1 << 40


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return env


def _write(path: Path) -> Path:
    rng = np.random.default_rng(0)
    with StoreWriter(path, SPEC, shard_bytes=256, fsync=False) as w:
        for e in range(6):
            n = 4 + e
            w.add_episode(
                ["a", "b"][e % 2],
                {
                    "state": rng.normal(size=(n, 3)).astype(np.float32),
                    "image": rng.integers(0, 255, (n, 2, 2, 3)).astype(np.uint8),
                },
            )
    return path


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("hard") / "store")


@pytest.fixture
def store(pristine, tmp_path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(pristine, dst, symlinks=True)
    return dst


def _edit(path: Path, fn) -> None:
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


# -- manifest paths are confined to the store -------------------------------------------------


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("shards", "../outside.safetensors", ["shards[1].file", "../outside", "'..'"]),
        ("shards", "/etc/passwd", ["shards[1].file", "/etc/passwd", "absolute"]),
        ("shards", "shards/../../x", ["shards[1].file", "'..'"]),
        ("episodes", "../episodes.bin", ["episodes.file", "../episodes.bin"]),
        ("stats", "/tmp/stats.json", ["stats.file", "absolute"]),
    ],
)
def test_escaping_paths_are_rejected(store, field, value, words):
    def lie(m):
        if field == "shards":
            m["shards"][1]["file"] = value
        else:
            m[field]["file"] = value

    _edit(store, lie)
    with pytest.raises(StoreFormatError) as e:
        Store.open(store)
    for w in words:
        assert w in str(e.value), str(e.value)
    problems = verify(store)
    assert len(problems) == 1 and words[0] in problems[0]


def test_symlinks_leaving_the_store_are_rejected(store, tmp_path):
    shard = store / "shards" / "shard-000002.safetensors"
    outside = tmp_path / "elsewhere.safetensors"
    shutil.move(shard, outside)
    shard.symlink_to(outside)
    with pytest.raises(StoreFormatError, match=r"shards\[2\]\.file .*resolves to .*outside"):
        Store.open(store)
    assert any("shards[2].file" in p and "outside" in p for p in verify(store))
    # A symlink inside the store that points inside it is fine.
    shard.unlink()
    shutil.move(outside, store / "shards" / "real.safetensors")
    shard.symlink_to("real.safetensors")
    s = Store.open(store)
    assert s.gather(np.arange(s.num_frames))["state"].shape == (s.num_frames, 3)
    assert verify(store) == []
    # A whole shards/ directory that is a symlink out of the store is not.
    shutil.move(store / "shards", tmp_path / "shards-out")
    (store / "shards").symlink_to(tmp_path / "shards-out")
    with pytest.raises(StoreFormatError, match="outside the store directory"):
        Store.open(store)


def test_table_and_stats_symlinks_out_are_rejected(store, tmp_path):
    for name, field in (("episodes.bin", "episodes.file"), ("stats.json", "stats.file")):
        shutil.move(store / name, tmp_path / name)
        (store / name).symlink_to(tmp_path / name)
        with pytest.raises(StoreFormatError, match=f"{field}.*outside"):
            Store.open(store)
        (store / name).unlink()
        shutil.move(tmp_path / name, store / name)
    Store.open(store)


# -- length fields that claim too much ---------------------------------------------------------


def _huge_header_shard(store: Path) -> Path:
    shard = store / "shards" / "shard-000001.safetensors"
    data = bytearray(shard.read_bytes())
    data[:8] = struct.pack("<Q", HUGE)
    shard.write_bytes(bytes(data))
    return shard


def test_shard_header_claiming_a_terabyte(store):
    _huge_header_shard(store)
    t = time.perf_counter()
    with pytest.raises(StoreCorruptError, match=f"shard-000001.*header length {HUGE}"):
        Store.open(store)
    assert time.perf_counter() - t < 1.0
    assert any(str(HUGE) in p for p in verify(store))


def test_episode_table_claiming_more_entries_than_it_holds(store):
    table = store / "episodes.bin"
    good = table.read_bytes()
    table.write_bytes(good[:16] + struct.pack("<Q", HUGE) + good[24:])
    with pytest.raises(StoreCorruptError, match=f"episodes.bin.*{HUGE} episodes"):
        Store.open(store)
    # A manifest that agrees with the huge count: the file size check stops it before reading.
    table.write_bytes(good)
    n = 1 << 31

    def lie(m):
        m["episodes"]["num_episodes"] = m["totals"]["num_episodes"] = n
        m["episodes"]["num_bytes"] = 24 + 24 * n

    _edit(store, lie)
    with pytest.raises(StoreCorruptError, match=f"episodes.bin: size is {len(good)} bytes"):
        Store.open(store)
    _edit(store, lambda m: m["episodes"].update(num_bytes=24 + 24 * (n + 1)))
    with pytest.raises(StoreFormatError, match="episodes.num_bytes"):
        Store.open(store)


def _tfrecord(length: int, payload: bytes = b"") -> bytes:
    head = struct.pack("<Q", length)
    return head + struct.pack("<I", masked_crc32c(head)) + payload


def test_tfrecord_length_claiming_a_terabyte(tmp_path):
    p = tmp_path / "huge.tfrecord"
    good = b"hello"
    ok = _tfrecord(len(good), good + struct.pack("<I", masked_crc32c(good)))
    p.write_bytes(ok + _tfrecord(HUGE, b"x" * 64))
    t = time.perf_counter()
    with pytest.raises(
        TFRecordError, match=rf"huge.tfrecord: record 1 at byte {len(ok)}: .*{HUGE}"
    ):
        list(read_records(p))
    assert time.perf_counter() - t < 1.0
    # Gzip: the remaining size is unknown, the cap still applies ...
    g = tmp_path / "huge.tfrecord.gz"
    g.write_bytes(gzip.compress(_tfrecord(HUGE, b"x" * 64)))
    with pytest.raises(TFRecordError, match="max_record_bytes"):
        list(read_records(g))
    # ... and under the cap, a claim beyond the data is read in pieces, reported as truncated.
    g.write_bytes(gzip.compress(_tfrecord(200 << 20, b"x" * 64)))
    with pytest.raises(TFRecordError, match="truncated record"):
        list(read_records(g))
    p.write_bytes(_tfrecord(1 << 20, b"x" * 64))
    with pytest.raises(TFRecordError, match=r"truncated record \(the length field claims 1048576"):
        list(read_records(p))
    assert issubclass(TFRecordError, IngestError)


def _rec(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _s(text: bytes) -> bytes:
    return struct.pack("<I", len(text)) + text


def _mcap(tmp_path: Path, name: str, *records: bytes, footer: bool = True) -> Path:
    p = tmp_path / name
    tail = _rec(0x02, b"\0" * 20) + MCAP_MAGIC if footer else b""
    p.write_bytes(MCAP_MAGIC + _rec(0x01, _s(b"ros2") + _s(b"t")) + b"".join(records) + tail)
    return p


def test_mcap_record_sizes(tmp_path):
    from mcap.writer import CompressionType, Writer

    for comp in (CompressionType.NONE, CompressionType.ZSTD):
        p = tmp_path / f"ok-{comp.name}.mcap"
        with open(p, "wb") as f:
            w = Writer(f, compression=comp, chunk_size=512)
            w.start("ros2", "test")
            cid = w.register_channel("/t", "json", w.register_schema("S", "jsonschema", b"{}"))
            for i in range(50):
                w.add_message(cid, i, b'{"x": %d}' % i, i)
            w.add_attachment(1, 2, "a", "text/plain", b"hi")
            w.finish()
        info = check_mcap_record_sizes(p)
        assert info["footer"] and not info["truncated"] and info["chunks"] >= 2

    header_end = 8 + 9 + 4 + 4 + 4 + 1  # magic + Header record
    # A top-level record claiming a terabyte.
    p = _mcap(tmp_path, "huge.mcap", struct.pack("<BQ", 0x06, HUGE) + b"\0" * 64, footer=False)
    t = time.perf_counter()
    with pytest.raises(
        McapSizeError, match=rf"huge.mcap: byte {header_end}: Chunk record claims {HUGE}"
    ):
        check_mcap_record_sizes(p)
    assert time.perf_counter() - t < 1.0
    # Under the limit, but longer than the file.
    p = _mcap(tmp_path, "short.mcap", struct.pack("<BQ", 0x05, 5000) + b"\0" * 30, footer=False)
    with pytest.raises(McapSizeError, match="Message record claims 5000 bytes, but only 30 remain"):
        check_mcap_record_sizes(p)
    assert check_mcap_record_sizes(p, allow_truncated=True)["truncated"]
    # A string inside a small Channel record claiming 4 GiB.
    chan = struct.pack("<HH", 1, 0) + struct.pack("<I", 0xFFFFFFFF) + b"/t"
    p = _mcap(tmp_path, "chan.mcap", _rec(0x04, chan))
    with pytest.raises(McapSizeError, match=f"Channel record.*claims {0xFFFFFFFF} bytes"):
        check_mcap_record_sizes(p)
    # A Chunk whose decompressed size claims a terabyte, and one whose records overrun it.
    chunk = struct.pack("<QQQI", 0, 0, HUGE, 0) + _s(b"zstd") + struct.pack("<Q", 0)
    p = _mcap(tmp_path, "unz.mcap", _rec(0x06, chunk))
    with pytest.raises(McapSizeError, match=f"uncompressed_size claims {HUGE}"):
        check_mcap_record_sizes(p)
    chunk = struct.pack("<QQQI", 0, 0, 10, 0) + _s(b"") + struct.pack("<Q", 1 << 33)
    p = _mcap(tmp_path, "recs.mcap", _rec(0x06, chunk))
    with pytest.raises(McapSizeError, match=f"Chunk records .*claims {1 << 33} bytes"):
        check_mcap_record_sizes(p)
    # Records inside an uncompressed chunk are walked as well.
    inner = struct.pack("<BQ", 0x05, 1 << 20) + b"\0" * 22
    chunk = (
        struct.pack("<QQQI", 0, 0, len(inner), 0) + _s(b"") + struct.pack("<Q", len(inner)) + inner
    )
    p = _mcap(tmp_path, "inner.mcap", _rec(0x06, chunk))
    with pytest.raises(McapSizeError, match="Message record claims 1048576 bytes.*chunk"):
        check_mcap_record_sizes(p)
    p.write_bytes(b"PK\3\4 not mcap")
    with pytest.raises(McapSizeError, match="not an MCAP file"):
        check_mcap_record_sizes(p)
    assert issubclass(McapSizeError, IngestError)


def test_no_huge_allocation_under_rlimit_as(store, tmp_path):
    """Under an address-space limit, every crafted claim fails with our error, not an abort."""
    resource = pytest.importorskip("resource")
    _huge_header_shard(store)
    tf = tmp_path / "huge.tfrecord"
    tf.write_bytes(_tfrecord(HUGE - 1, b"x" * 64))
    mc = _mcap(tmp_path, "huge.mcap", struct.pack("<BQ", 0x09, HUGE) + b"\0" * 64)
    code = textwrap.dedent(
        f"""
        import resource
        from tempsample_rs.store import Store
        from tempsample_rs.errors import StoreCorruptError, IngestError
        from tempsample_rs.ingest.tfrecord import read_records
        from tempsample_rs.ingest.mcap_limits import check_mcap_record_sizes
        vm = int([l for l in open("/proc/self/status") if l.startswith("VmSize")][0].split()[1])
        limit = vm * 1024 + (1 << 30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        caught = []
        big = 1 << 62  # no cap but the file size
        tries = [("store", lambda: Store.open({str(store)!r})),
                 ("tfrecord", lambda: list(read_records({str(tf)!r}, max_record_bytes=big))),
                 ("mcap", lambda: check_mcap_record_sizes({str(mc)!r}, big))]
        for name, fn in tries:
            try:
                fn()
            except (StoreCorruptError, IngestError) as e:
                caught.append(name)
        print(" ".join(caught))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env())
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["store", "tfrecord", "mcap"], r.stdout + r.stderr
    del resource


# -- reading never writes ----------------------------------------------------------------------


def _snapshot(root: Path) -> dict:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in sorted(dirnames + filenames):
            p = Path(dirpath) / name
            st = p.lstat()
            digest = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns, st.st_mode, digest)
    st = root.stat()
    out["."] = (st.st_mtime_ns, st.st_mode)
    return out


def _read_everything(path: Path) -> None:
    import pickle

    from tempsample_rs.commands.inspect import summarize

    s = Store.open(path)
    s.gather(np.arange(s.num_frames), deltas={"state": [-2, 0, 3]})
    assert s.stats is not None and s.verify() == [] and verify(path) == []
    pickle.loads(pickle.dumps(s)).gather([0])
    summarize(str(path))
    maps = Path("/proc/self/maps")
    if maps.exists():
        for line in maps.read_text().splitlines():
            if str(path) in line:
                perms = line.split()[1]
                assert "w" not in perms, f"a store file is mapped writable: {line}"


def test_reading_never_writes(store):
    before = _snapshot(store)
    time.sleep(0.01)  # so that a write would show up in the nanosecond mtimes
    _read_everything(store)
    os.chmod(store, 0o555)
    try:
        _read_everything(store)
    finally:
        os.chmod(store, 0o755)
    after = _snapshot(store)
    after["."] = (after["."][0], before["."][1])  # the chmod itself
    assert after == before


def test_reading_works_on_a_read_only_mount(store):
    """A real read-only file system (a private bind mount): any write would fail with EROFS."""
    if shutil.which("unshare") is None or os.geteuid() != 0:
        pytest.skip("needs root and unshare for a private read-only bind mount")
    code = (
        "import sys, numpy as np; from tempsample_rs.store import Store, verify; "
        f"s = Store.open({str(store)!r}); s.gather(np.arange(s.num_frames)); "
        f"assert s.stats and verify({str(store)!r}) == []; "
        f"open({str(store / 'probe')!r}, 'w')"
    )
    script = (
        f"mount --bind {store} {store} && mount -o remount,bind,ro {store} && "
        f'{sys.executable} -c "{code}"'
    )
    r = subprocess.run(
        ["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, env=_env()
    )
    if "mount" in r.stderr and "ermission" in r.stderr:
        pytest.skip(f"mounts not permitted here: {r.stderr.strip()}")
    # Everything worked until the deliberate write probe, which the mount refused.
    assert r.returncode == 1 and "Read-only file system" in r.stderr, r.stdout + r.stderr
    assert not (store / "probe").exists()


# -- two writers -------------------------------------------------------------------------------


def test_two_processes_writing_the_same_path(tmp_path):
    path = tmp_path / "s"
    first = textwrap.dedent(
        f"""
        import sys, numpy as np
        from tempsample_rs.store import StoreWriter
        spec = {{"x": {{"dtype": "int64", "shape": []}}}}
        w = StoreWriter({str(path)!r}, spec, fsync=False)
        w.add_episode("t", {{"x": np.arange(10)}})
        print("ready", flush=True)
        sys.stdin.readline()
        w.add_episode("t", {{"x": np.arange(10, 25)}})
        w.commit()
        print("committed", flush=True)
        """
    )
    second = textwrap.dedent(
        f"""
        import numpy as np
        from tempsample_rs.store import StoreWriter
        from tempsample_rs.errors import StoreExistsError
        spec = {{"x": {{"dtype": "int64", "shape": []}}}}
        for overwrite in (False, True):
            try:
                StoreWriter({str(path)!r}, spec, overwrite=overwrite, fsync=False)
            except StoreExistsError as e:
                print("refused", overwrite, e, flush=True)
            else:
                raise SystemExit("second writer was let in")
        """
    )
    a = subprocess.Popen(
        [sys.executable, "-c", first],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        assert a.stdout.readline().strip() == "ready", a.stderr.read()
        b = subprocess.run(
            [sys.executable, "-c", second], capture_output=True, text=True, env=_env()
        )
        assert b.returncode == 0, b.stdout + b.stderr
        lines = b.stdout.splitlines()
        assert len(lines) == 2 and all("another writer" in ln for ln in lines), b.stdout
        assert f"pid {a.pid}" in lines[0]
        out, err = a.communicate("go\n", timeout=60)
    finally:
        if a.poll() is None:
            a.kill()
    assert a.returncode == 0 and "committed" in out, err
    s = Store.open(path)
    assert s.gather(np.arange(25))["x"].tolist() == list(range(25))
    assert s.verify() == [] and s.stats["features"]["x"]["count"] == 25


def test_episode_table_over_2_pow_40_frames_is_refused():
    """Entries keep frame positions in 40 bits: a bigger table is a typed error naming it."""
    import tempsample_rs as ts

    lengths = np.full(257, 2**32 - 1, dtype=np.int64)
    tasks = np.zeros(257, dtype=np.int64)
    mix = ts.TaskMixture.proportional([1.0])
    with pytest.raises(ts.InvalidEpisodeTableError, match=r"more than the supported 2\^40"):
        ts.IndexSampler(lengths, tasks, mix, 10)
