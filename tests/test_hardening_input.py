"""Hostile inputs II: declared sizes, non-regular files, deep JSON, signed checksums.

Readers that could abort, allocate without bound or block run in a subprocess with an address
space limit and a timeout, so a regression fails the test instead of the test run.
"""

from __future__ import annotations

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
from tempsample_rs.errors import StoreCorruptError, StoreFormatError
from tempsample_rs.ingest.mcap_limits import MCAP_MAGIC
from tempsample_rs.store import Store, StoreWriter, verify

SPEC = {"state": {"dtype": "float32", "shape": [3]}}
# The child's address-space limit: far below what an unchecked declared size would allocate.
CHILD_MEMORY = 3 << 30


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return env


def _write(path: Path) -> Path:
    rng = np.random.default_rng(0)
    with StoreWriter(path, SPEC, shard_bytes=64, fsync=False) as w:
        for e in range(4):
            w.add_episode(["a", "b"][e % 2], {"state": rng.normal(size=(3 + e, 3)).astype("f4")})
    return path


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("hard_input") / "store")


@pytest.fixture
def store(pristine, tmp_path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(pristine, dst, symlinks=True)
    return dst


def _edit(path: Path, fn) -> None:
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


def run_child(code: str, *args: str, timeout: float = 60) -> dict:
    """Runs `code` in a child with a memory limit; its last stdout line is a JSON result."""
    prelude = textwrap.dedent(
        f"""
        import json, resource, sys
        resource.setrlimit(resource.RLIMIT_AS, ({CHILD_MEMORY}, {CHILD_MEMORY}))
        """
    )
    try:
        r = subprocess.run(
            [sys.executable, "-c", prelude + textwrap.dedent(code), *args],
            capture_output=True,
            text=True,
            env=_env(),
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"the reader hung for {timeout} s")
    assert r.returncode == 0, (
        f"child exited with {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    )
    return json.loads(r.stdout.strip().splitlines()[-1])


OPEN_CHILD = """
from tempsample_rs.errors import TempsampleError
from tempsample_rs.store import Store
try:
    s = Store.open(sys.argv[1])
    s.stats
    print(json.dumps({"opened": True}))
except TempsampleError as e:
    print(json.dumps({"opened": False, "error": type(e).__name__, "message": str(e)}))
"""


# -- sizes a file declares never size an allocation by themselves -------------------------------


def test_sparse_episode_table_declaring_four_billion_episodes(store):
    n = (1 << 32) - 1  # the most a manifest may declare
    table = store / "episodes.bin"
    head = table.read_bytes()[:16] + n.to_bytes(8, "little")
    with open(table, "wb") as f:  # sparse: the header, then a hole of 103 GB of zeros
        f.write(head)
        f.truncate(24 + 24 * n)

    def lie(m):
        m["episodes"]["num_episodes"] = m["totals"]["num_episodes"] = n
        m["episodes"]["num_bytes"] = 24 + 24 * n

    _edit(store, lie)
    out = run_child(OPEN_CHILD, str(store))
    assert out["error"] == "StoreCorruptError", out
    assert "episodes.bin" in out["message"] and "episode 0 has" in out["message"], out


def test_sparse_stats_declaring_64_gib(store):
    stats = store / "stats.json"
    size = 64 << 30
    with open(stats, "r+b") as f:
        f.truncate(size)
    _edit(store, lambda m: m["stats"].update(num_bytes=size))
    out = run_child(OPEN_CHILD, str(store))
    assert out["error"] == "StoreCorruptError", out
    assert "stats.json" in out["message"] and str(size) in out["message"], out


# -- a FIFO (or any non-regular file) in place of a store file is refused, never opened ----------


@pytest.mark.parametrize("name", ["manifest.json", "episodes.bin", "stats.json", "shard"])
def test_fifo_in_place_of_a_store_file(store, name):
    path = sorted((store / "shards").iterdir())[1] if name == "shard" else store / name
    path.unlink()
    os.mkfifo(path)
    opened = run_child(OPEN_CHILD, str(store), timeout=30)
    checked = run_child(
        "from tempsample_rs.store import verify\n"
        "print(json.dumps({'problems': verify(sys.argv[1])}))",
        str(store),
        timeout=30,
    )
    assert opened["opened"] is False and opened["error"] in (
        "StoreCorruptError",
        "StoreFormatError",
    ), opened
    assert path.name in opened["message"] and "FIFO" in opened["message"], opened
    assert any("FIFO" in p for p in checked["problems"]), checked


def test_directory_in_place_of_a_shard(store):
    shard = sorted((store / "shards").iterdir())[0]
    shard.unlink()
    shard.mkdir()
    with pytest.raises(StoreCorruptError, match=f"{shard.name}.*directory, not a regular file"):
        Store.open(store)


# -- checksum strings --------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["+123456789abcdef", "-123456789abcdef", " 123456789abcdef"])
def test_signed_checksum_strings_are_refused(store, value):
    _edit(store, lambda m: m["shards"][0].update(xxh3_64=value))
    with pytest.raises(StoreFormatError, match="not 16 hex digits"):
        Store.open(store)
    assert len(verify(store)) == 1


# -- MCAP: CRCs, bounded decompression, time jumps, gaps, files without a summary ---------------

MCAP_MAPPING = {
    "hz": 20,
    "max_gap": 0.25,
    "task": "t",
    "features": {"s": {"topic": "/s", "fields": ["x"], "stamp": "log_time"}},
}


def _mcap(path: Path, times, topic_times=None, chunked=True, compression="none") -> Path:
    """JSON messages {"x": [k, 2k]} on /s at `times` (ns), and on /t at `topic_times`."""
    from mcap.writer import CompressionType, Writer

    kind = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4}[compression]
    with open(path, "wb") as f:
        w = Writer(f, compression=kind, use_chunking=chunked, chunk_size=256, enable_data_crcs=True)
        w.start()
        cid = w.register_channel(topic="/s", message_encoding="json", schema_id=0)
        tid = w.register_channel(topic="/t", message_encoding="json", schema_id=0)
        for k, t in enumerate(times):
            data = json.dumps({"x": [k, 2 * k]}).encode()
            w.add_message(channel_id=cid, log_time=t, publish_time=t, data=data)
        for t in topic_times or ():
            w.add_message(channel_id=tid, log_time=t, publish_time=t, data=b'{"y": 1}')
        w.finish()
    return path


MS = 1_000_000


@pytest.mark.parametrize("chunked", [True, False])
def test_mcap_flipped_value_is_a_crc_error(tmp_path, chunked):
    from tempsample_rs.ingest.mcap import read_mcap_episode
    from tempsample_rs.ingest.mcap_limits import McapCrcError

    path = _mcap(tmp_path / "a.mcap", [k * 50 * MS for k in range(20)], chunked=chunked)
    data = bytearray(path.read_bytes())
    at = data.index(b'{"x": [7, 14]}')
    data[at + 7] = ord("9")  # {"x": [9, 14]}: still valid JSON, a silently different value
    path.write_bytes(bytes(data))
    what = "Chunk at byte" if chunked else "data section"
    with pytest.raises(McapCrcError, match=rf"a.mcap: {what}.*CRC-32"):
        read_mcap_episode(path, MCAP_MAPPING)
    ep = read_mcap_episode(path, MCAP_MAPPING, verify_crc=False)  # the unsafe opt-out
    assert ep["features"]["s"][7].tolist() == [9.0, 14.0]


def _lz4_bomb(path: Path, declared: int, inflated: int) -> Path:
    """An MCAP file whose one lz4 chunk declares `declared` bytes and inflates to `inflated`."""
    import lz4.frame

    def record(op: int, body: bytes) -> bytes:
        return struct.pack("<BQ", op, len(body)) + body

    def s(text: bytes) -> bytes:
        return struct.pack("<I", len(text)) + text

    c = lz4.frame.LZ4FrameCompressor()
    piece = bytes(16 << 20)
    parts = [c.begin()] + [c.compress(piece) for _ in range(inflated // len(piece))] + [c.flush()]
    payload = b"".join(parts)
    chunk = struct.pack("<QQQI", 0, 0, declared, 0) + s(b"lz4") + struct.pack("<Q", len(payload))
    body = MCAP_MAGIC + record(0x01, s(b"") + s(b"")) + record(0x06, chunk + payload)
    path.write_bytes(body + record(0x02, struct.pack("<QQI", 0, 0, 0)) + MCAP_MAGIC)
    return path


def test_mcap_lz4_chunk_inflating_past_its_size_is_refused(tmp_path):
    from tempsample_rs.ingest.mcap_limits import McapSizeError, check_mcap_record_sizes

    bomb = _lz4_bomb(tmp_path / "bomb.mcap", declared=1000, inflated=1 << 30)
    assert bomb.stat().st_size < 8 << 20
    with pytest.raises(McapSizeError, match=r"bomb.mcap.*decompresses to more than 1001 bytes"):
        check_mcap_record_sizes(bomb)
    out = run_child(
        """
        from tempsample_rs.errors import IngestError
        from tempsample_rs.ingest.mcap import read_mcap_episode
        try:
            read_mcap_episode(sys.argv[1], {"task": "t", "features": {"s": {"topic": "/s"}}})
            print(json.dumps({"read": True}))
        except IngestError as e:
            print(json.dumps({"error": str(e)}))
        """,
        str(bomb),
    )
    assert "decompresses to more than" in out.get("error", ""), out


TIME_CHILD = """
from tempsample_rs.errors import IngestError
from tempsample_rs.ingest.mcap import read_mcap_episode
mapping = json.loads(sys.argv[2])
try:
    ep = read_mcap_episode(sys.argv[1], mapping)
    print(json.dumps({"frames": len(ep["timestamp"])}))
except IngestError as e:
    print(json.dumps({"error": str(e)}))
"""


@pytest.mark.parametrize(
    "last, max_gap, words",
    [
        ((1 << 64) - 1, 0.25, "outside [0, "),  # beyond int64 nanoseconds
        ((1 << 63) - 1, float("inf"), "more than the 10000000 frames"),
        (1 << 56, float("inf"), "more than the 10000000 frames"),
        (1 << 56, 0.25, "gap of 72057593.588 s"),
    ],
)
def test_mcap_time_jumps_are_typed_errors(tmp_path, last, max_gap, words):
    path = _mcap(tmp_path / "jump.mcap", [k * 50 * MS for k in range(10)] + [last])
    mapping = dict(MCAP_MAPPING, max_gap=max_gap)
    out = run_child(TIME_CHILD, str(path), json.dumps(mapping))
    assert words in out.get("error", ""), out
    assert "jump.mcap" in out["error"]


def test_mcap_max_gap_holds_past_the_last_message(tmp_path):
    from tempsample_rs.errors import IngestError
    from tempsample_rs.ingest.mcap import read_mcap_episode

    # /s: 0 .. 0.5 s, then one message at 10.5 s; /t: every 50 ms up to 10.45 s. The clock
    # ends at 10.45 s, so /s's last message inside it is the one at 0.5 s.
    s_times = [k * 50 * MS for k in range(11)] + [10_500 * MS]
    t_times = [k * 50 * MS for k in range(210)]
    path = _mcap(tmp_path / "held.mcap", s_times, t_times)
    mapping = dict(MCAP_MAPPING)
    mapping["features"] = dict(
        MCAP_MAPPING["features"], t={"topic": "/t", "fields": ["y"], "stamp": "log_time"}
    )
    with pytest.raises(IngestError, match=r"held.mcap: topic /s has a gap.*held for 9.950 s"):
        read_mcap_episode(path, mapping)
    assert len(read_mcap_episode(path, dict(mapping, max_gap=11))["timestamp"]) == 210


def test_mcap_without_footer_is_read_by_scanning(tmp_path):
    from tempsample_rs.ingest.mcap import read_mcap_episode

    times = [k * 50 * MS for k in range(20)]
    path = _mcap(tmp_path / "full.mcap", times, compression="lz4")
    data = path.read_bytes()
    at = 8  # cut where the recorder would have written DataEnd: every record before is whole
    while data[at] != 0x0F:
        at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(data[:at])
    got = read_mcap_episode(killed, MCAP_MAPPING)["features"]["s"]
    want = read_mcap_episode(path, MCAP_MAPPING)["features"]["s"]
    np.testing.assert_array_equal(got, want)


# -- deep JSON, bad metadata, corrupt compressed data: typed errors naming the file -------------

DEEP = "[" * 100_000 + "]" * 100_000


def test_deep_json_stats_is_a_store_error():
    from tempsample_rs.stats import stats_from_json

    with pytest.raises(StoreCorruptError, match="stats.json: JSON nested too deeply"):
        stats_from_json(DEEP, SPEC, "store/stats.json")


def test_deep_json_in_importer_metadata(tmp_path):
    from tempsample_rs.errors import IngestError
    from tempsample_rs.ingest.lerobot import LeRobotReader
    from tempsample_rs.ingest.mcap import load_mapping
    from tempsample_rs.ingest.rlds import RLDSReader
    from test_ingest_rlds import make_rlds

    (tmp_path / "lr" / "meta").mkdir(parents=True)
    (tmp_path / "lr" / "meta" / "info.json").write_text(DEEP)
    with pytest.raises(IngestError, match=r"info.json: JSON nested too deeply"):
        LeRobotReader(tmp_path / "lr")
    root = make_rlds(tmp_path / "rlds")
    (root / "features.json").write_text(DEEP)
    with pytest.raises(IngestError, match=r"features.json: JSON nested too deeply"):
        RLDSReader(root)
    (root / "dataset_info.json").write_bytes(b'{"name": "\xff"}')
    with pytest.raises(IngestError, match=r"dataset_info.json: not UTF-8"):
        RLDSReader(root)
    (tmp_path / "map.json").write_text(DEEP)
    with pytest.raises(IngestError, match=r"map.json: JSON nested too deeply"):
        load_mapping(tmp_path / "map.json")


def test_fifo_in_place_of_importer_files(tmp_path):
    from test_ingest_rlds import make_rlds

    root = make_rlds(tmp_path / "rlds")
    (root / "features.json").unlink()
    os.mkfifo(root / "features.json")
    fifo = tmp_path / "x-train.tfrecord-00000-of-00001"
    os.mkfifo(fifo)
    out = run_child(  # a child: without the check, opening a FIFO blocks forever
        """
        from tempsample_rs.errors import IngestError
        from tempsample_rs.ingest.rlds import RLDSReader
        from tempsample_rs.ingest.tfrecord import read_records
        errors = []
        for call in (lambda: RLDSReader(sys.argv[1]), lambda: list(read_records(sys.argv[2]))):
            try:
                call()
                errors.append(None)
            except IngestError as e:
                errors.append(str(e))
        print(json.dumps({"errors": errors}))
        """,
        str(root),
        str(fifo),
        timeout=30,
    )
    rlds_error, tfrecord_error = out["errors"]
    assert "features.json: is a FIFO" in rlds_error
    assert "tfrecord-00000-of-00001: is a FIFO" in tfrecord_error


def test_corrupt_gzip_tfrecord_is_a_tfrecord_error(tmp_path):
    import gzip

    from tempsample_rs.ingest.tfrecord import TFRecordError, read_records

    data = bytearray(gzip.compress(b"hello world, the quick brown fox " * 300))
    data[12] ^= 0xFF  # inside the first deflate block header: zlib.error, not BadGzipFile
    p = tmp_path / "bad.tfrecord.gz"
    p.write_bytes(bytes(data))
    with pytest.raises(TFRecordError, match=r"bad.tfrecord.gz: record 0"):
        list(read_records(p, verify_crc=False))


def test_rlds_zlib_tensor_inflating_past_its_shape(tmp_path):
    import zlib

    from tempsample_rs.errors import IngestError
    from tempsample_rs.ingest.rlds import RLDSReader
    from test_ingest_rlds import FEATURES_JSON, example, feature, frame, scalar, tensor

    spec = json.loads(json.dumps(FEATURES_JSON))
    steps = spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]
    depth = tensor([2], "uint16")
    depth["tensor"]["encoding"] = "zlib"
    steps["features"] = {"depth": depth, "is_first": scalar("bool")}
    root = tmp_path / "d"
    root.mkdir()
    (root / "features.json").write_text(json.dumps(spec))
    bomb = zlib.compress(bytes(64 << 20), 9)  # 64 MiB of zeros for a 4-byte tensor
    rec = example(
        {"steps/depth": feature("bytes", [bomb]), "steps/is_first": feature("int64", [1])}
    )
    (root / "d-train.tfrecord-00000-of-00001").write_bytes(frame(rec))
    with pytest.raises(IngestError, match=r"record 0.*depth.*inflates to more than the 4 bytes"):
        list(RLDSReader(root).episodes())


def test_lerobot_bad_metadata_and_flipped_parquet_bytes(tmp_path):
    from tempsample_rs.errors import IngestError
    from tempsample_rs.ingest.lerobot import LeRobotReader
    from test_ingest_lerobot import EPISODES, make_lerobot

    root = tmp_path / "lr"
    make_lerobot(root, "v3.0", EPISODES)
    info = json.loads((root / "meta" / "info.json").read_text())
    bad = json.loads(json.dumps(info))
    bad["features"]["observation.image"] = {"dtype": "video", "shape": 5}
    (root / "meta" / "info.json").write_text(json.dumps(bad))
    with pytest.raises(IngestError, match=r"lr: malformed input: TypeError"):
        LeRobotReader(root)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    data = sorted((root / "data").rglob("*.parquet"))[0]
    good = data.read_bytes()
    rng = np.random.default_rng(0)
    for at in rng.integers(0, len(good), 20):
        flipped = bytearray(good)
        flipped[at] ^= 0xFF
        data.write_bytes(bytes(flipped))
        try:
            for _ in LeRobotReader(root).episodes():
                pass
        except IngestError:
            pass  # any other exception fails the test
    data.write_bytes(good)


# -- remote stores: caps while streaming, a total deadline, file:// confinement, checksums -----


class _Hostile:
    """A loopback HTTP server: serves `root`, except `manifest.json` per `mode`:
    "endless" (no Content-Length, bytes until the client stops), "trickle" (a byte every
    0.1 s for at most 20 s), "deep" (deeply nested JSON)."""

    def __init__(self, root: Path, mode: str) -> None:
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                name = self.path.lstrip("/")
                if name != "manifest.json" or mode == "none":
                    path = root / name
                    if not path.is_file():
                        self.send_error(404)
                        return
                    data = path.read_bytes()
                    self.send_response(200)
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                    return
                self.send_response(200)
                if mode == "deep":
                    data = DEEP.encode()
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                    return
                self.end_headers()
                try:
                    if mode == "endless":
                        block = b" " * 65536
                        for _ in range(1600):  # 100 MiB: far more than the cap
                            self.wfile.write(block)
                    else:
                        for _ in range(200):
                            self.wfile.write(b" ")
                            self.wfile.flush()
                            time.sleep(0.1)
                except OSError:
                    pass  # the client gave up, as it should
                self.close_connection = True

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.mark.parametrize(
    "mode, words",
    [
        ("endless", "manifest.json: larger than 1048576 bytes .stopped reading"),
        ("trickle", "manifest.json: download failed.*too slow"),
        ("deep", "manifest.json is nested too deeply"),
    ],
)
def test_remote_manifest_capped_while_streaming(pristine, tmp_path, monkeypatch, mode, words):
    import tempsample_rs.remote as remote
    from tempsample_rs.errors import RemoteStoreError

    monkeypatch.setattr(remote, "_MAX_SMALL_FILE", 1 << 20)
    server = _Hostile(pristine, mode)
    try:
        t = time.monotonic()
        with pytest.raises(RemoteStoreError, match=words):
            Store.open(server.url, cache_dir=tmp_path / "cache", retries=0, timeout=0.5)
        assert time.monotonic() - t < 15  # the trickle lasts 20 s: the deadline stopped it
    finally:
        server.close()


def test_file_url_symlinks_out_of_the_store_are_refused(store, tmp_path):
    from tempsample_rs.errors import RemoteStoreError

    outside = tmp_path / "outside.bin"
    table = store / "episodes.bin"
    shutil.move(table, outside)
    table.symlink_to(outside)
    with pytest.raises(RemoteStoreError, match=r"episodes.bin.*outside the store"):
        Store.open(f"file://{store}", cache_dir=tmp_path / "cache", retries=0)
    table.unlink()
    shutil.move(outside, table)
    s = Store.open(f"file://{store}", cache_dir=tmp_path / "cache", retries=0)
    assert s.num_frames == Store.open(store).num_frames


def test_remote_signed_checksum_is_refused(store, tmp_path):
    from tempsample_rs.errors import RemoteStoreError

    _edit(store, lambda m: m["shards"][0].update(xxh3_64="+123456789abcdef"))
    with pytest.raises(RemoteStoreError, match="not 16 hex digits"):
        Store.open(f"file://{store}", cache_dir=tmp_path / "cache", retries=0)


# -- RLDS: the shard set, --strict, instruction keys, empty episodes ----------------------------


def _rlds(tmp_path, **kw):
    from test_ingest_rlds import make_rlds

    return make_rlds(tmp_path / "d", **kw)


def test_rlds_missing_extra_and_duplicated_shards(tmp_path):
    from tempsample_rs.errors import IngestError
    from tempsample_rs.ingest.rlds import RLDSReader

    root = _rlds(tmp_path)
    s0, s1 = (root / f"bridge-train.tfrecord-0000{i}-of-00002" for i in (0, 1))
    moved = tmp_path / "s1"
    shutil.move(s1, moved)
    with pytest.raises(IngestError, match=r"split 'train'.*missing shard\(s\) 1 of 2"):
        RLDSReader(root)
    reader = RLDSReader(root, allow_partial=True)
    assert len(list(reader.episodes())) == 3
    assert "missing shard(s) 1 of 2" in reader.metadata["partial"][0]
    shutil.move(moved, s1)
    shutil.copy(s1, root / "bridge-train.tfrecord-00002-of-00002")
    with pytest.raises(IngestError, match=r"extra shard\(s\) 2 beyond 2"):
        RLDSReader(root)
    (root / "bridge-train.tfrecord-00002-of-00002").unlink()
    shutil.copy(s0, root / "bridge-train.tfrecord-00000-of-00002.gz")
    with pytest.raises(IngestError, match=r"duplicated shard\(s\): shard 0"):
        RLDSReader(root)
    (root / "bridge-train.tfrecord-00000-of-00002.gz").unlink()
    info = json.loads((root / "dataset_info.json").read_text())
    info["splits"][0]["shardLengths"].append("2")
    (root / "dataset_info.json").write_text(json.dumps(info))
    with pytest.raises(IngestError, match=r"dataset_info.json lists 3 shard lengths"):
        RLDSReader(root)


def test_rlds_strict_refuses_unknown_feature_types(tmp_path):
    from tempsample_rs.errors import IngestError
    from tempsample_rs.ingest.rlds import RLDSReader
    from test_ingest_rlds import FEATURES_JSON

    root = _rlds(tmp_path)
    spec = json.loads(json.dumps(FEATURES_JSON))
    steps = spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]
    steps["features"]["depth"] = {
        "pythonClassName": "x.Tensor",
        "tensor": {"shape": {"dimensions": ["2"]}, "dtype": "uint16", "encoding": "png16"},
    }
    steps["features"]["pointcloud"] = {"pythonClassName": "x.PointCloud", "pointCloud": {}}
    (root / "features.json").write_text(json.dumps(spec))
    reader = RLDSReader(root)
    assert "png16" in reader.skipped["depth"] and "not supported" in reader.skipped["pointcloud"]
    with pytest.raises(IngestError, match=r"strict: .*depth: tensor encoding 'png16'.*pointcloud"):
        RLDSReader(root, strict=True)


def test_rlds_instruction_keys_tried_in_order(tmp_path):
    from tempsample_rs.ingest.rlds import RLDSReader
    from test_ingest_rlds import EPISODES, FEATURES_JSON, TEXT, feature

    spec = json.loads(json.dumps(FEATURES_JSON))
    steps = spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]
    steps["features"]["language_instruction_2"] = TEXT
    override = {"steps/language_instruction_2": feature("bytes", [b"  open the door \n"])}
    root = _rlds(tmp_path, override=override)
    (root / "features.json").write_text(json.dumps(spec))
    reader = RLDSReader(root)
    tasks = [ep.task for ep in reader.episodes()]
    # Episode 3 has an empty language_instruction: its text is in language_instruction_2.
    assert tasks[3] == "open the door"
    assert tasks[0] == "put carrot in pot"
    used = reader.metadata["instruction_keys_used"]
    assert used == {"language_instruction": len(EPISODES) - 1, "language_instruction_2": 1}


def test_rlds_zero_step_episode_is_skipped_and_counted(tmp_path):
    from tempsample_rs.ingest import combine
    from tempsample_rs.ingest.rlds import RLDSReader
    from test_ingest_rlds import encode_episode, frame

    root = _rlds(tmp_path)
    shard = root / "bridge-train.tfrecord-00001-of-00002"
    shard.write_bytes(shard.read_bytes() + frame(encode_episode(9, 0, "nothing")))
    info = json.loads((root / "dataset_info.json").read_text())
    info["splits"][0]["shardLengths"][1] = "3"
    (root / "dataset_info.json").write_text(json.dumps(info))
    report = combine.ingest_sources([RLDSReader(root)], tmp_path / "out", progress=False)
    assert report.num_episodes == 5
    assert "1 skipped (source episodes 5)" in report.summary()
    assert report.sources[0]["metadata"]["empty_episodes_skipped"] == [5]


# -- ingest crash safety: sidecars inside the commit, a refused overwrite deletes nothing --------


def test_ingest_sidecars_are_written_before_the_manifest(tmp_path, monkeypatch):
    from tempsample_rs import store as store_mod
    from tempsample_rs.ingest import combine
    from tempsample_rs.ingest.rlds import RLDSReader

    root = _rlds(tmp_path)
    out = tmp_path / "out"
    seen = {}
    real_commit = store_mod.StoreWriter.commit

    def commit(self):
        seen["sidecars"] = [(out / n).exists() for n in ("sources.json", "source_episodes.npy")]
        seen["manifest"] = (out / "manifest.json").exists()
        return real_commit(self)

    monkeypatch.setattr(store_mod.StoreWriter, "commit", commit)
    combine.ingest_sources([RLDSReader(root)], out, progress=False)
    assert seen == {"sidecars": [True, True], "manifest": False}
    assert combine.read_sources(out)["datasets"] == ["bridge"]

    # A kill before the manifest leaves shards and sidecars but no store; --overwrite
    # replaces that leftover (the writer knows the sidecars as its own).
    (out / "manifest.json").unlink()
    with pytest.raises(StoreCorruptError):
        Store.open(out)
    monkeypatch.setattr(store_mod.StoreWriter, "commit", real_commit)
    report = combine.ingest_sources([RLDSReader(root)], out, progress=False, overwrite=True)
    assert report.num_episodes == 5 and Store.open(out).num_episodes == 5


def test_refused_overwrite_deletes_nothing(tmp_path):
    from tempsample_rs.errors import StoreExistsError
    from tempsample_rs.ingest import combine
    from tempsample_rs.ingest.rlds import RLDSReader

    root = _rlds(tmp_path)
    out = tmp_path / "out"
    combine.ingest_sources([RLDSReader(root)], out, progress=False)
    (out / "notes.txt").write_text("not the store's")
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(StoreExistsError, match="notes.txt"):
        combine.ingest_sources([RLDSReader(root)], out, progress=False, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == before
    assert combine.read_sources(out)["datasets"] == ["bridge"]
    assert Store.open(out).num_episodes == 5
