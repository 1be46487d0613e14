"""The HTTP transport (urllib3): ranged resume after a dropped connection, Retry-After, pooled
keep-alive connections; and a real object-store API (moto's S3 server on loopback) via s3fs."""

from __future__ import annotations

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import pytest
import tempsample_rs as ts

FEATURES = {"observation.state": {"dtype": "float32", "shape": [3]}}


def write_store(path: Path) -> ts.Store:
    frame = 0
    with ts.StoreWriter(path, features=FEATURES, shard_bytes=2048) as w:
        for e in range(24):
            t = 20 + e % 7
            ids = np.arange(frame, frame + t, dtype=np.float32)
            w.add_episode(f"task{e % 3}", {"observation.state": np.stack([ids] * 3, axis=1)})
            frame += t
    return ts.Store.open(path)


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> ts.Store:
    return write_store(tmp_path_factory.mktemp("transport") / "store")


class RangeServer:
    """An HTTP/1.1 server (keep-alive) that honours ``Range: bytes=N-`` and records each
    request's path, Range header and client port.

    ``drop_first``: the first k GETs of each shard send the headers and half the body, then
    close. ``busy_first``: the first k GETs of each shard answer 503 with ``Retry-After``.
    """

    def __init__(
        self, root: Path, drop_first: int = 0, busy_first: int = 0, retry_after: str = "1"
    ) -> None:
        self.root = root
        self.requests: List[Dict[str, Optional[str]]] = []
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def do_GET(self):
                name = self.path.lstrip("/")
                rng = self.headers.get("Range")
                with server.lock:
                    server.requests.append(
                        {"name": name, "range": rng, "port": str(self.client_address[1])}
                    )
                    seen = sum(r["name"] == name for r in server.requests)
                path = server.root / name
                if not path.is_file():
                    self.send_response(404)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                shard = name.startswith("shards/")
                if shard and seen <= busy_first:
                    self.send_response(503)
                    self.send_header("Retry-After", retry_after)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                data = path.read_bytes()
                start = 0
                if rng and rng.startswith("bytes=") and rng.endswith("-"):
                    start = int(rng[len("bytes=") : -1])
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                else:
                    self.send_response(200)
                body = data[start:]
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if shard and seen <= busy_first + drop_first and not rng:
                    self.wfile.write(body[: len(body) // 2])
                    self.wfile.flush()
                    self.connection.shutdown(socket.SHUT_RDWR)
                    self.close_connection = True
                    return
                self.wfile.write(body)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def shard_requests(self) -> List[Dict[str, Optional[str]]]:
        with self.lock:
            return [r for r in self.requests if str(r["name"]).startswith("shards/")]

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def all_ids(store: ts.Store) -> np.ndarray:
    return np.arange(store.num_frames)


def test_dropped_connection_resumes_with_a_range_request(local, tmp_path):
    server = RangeServer(local.path, drop_first=1)
    try:
        store = ts.Store.open(
            server.url, cache_dir=tmp_path, retries=2, retry_backoff=0.01, prefetch_threads=0
        )
        got = store.gather(all_ids(local))
        np.testing.assert_array_equal(
            got["observation.state"], local.gather(all_ids(local))["observation.state"]
        )
        shards = local.manifest["shards"]
        requests = server.shard_requests()
        assert len(requests) == 2 * len(shards)
        for entry in shards:
            mine = [r for r in requests if r["name"] == entry["file"]]
            # The first GET was cut at half the body; the second asked for the rest only.
            assert [r["range"] for r in mine] == [None, f"bytes={entry['num_bytes'] // 2}-"]
        stats = store.cache_stats()
        total = sum(s["num_bytes"] for s in shards)
        assert stats["bytes_downloaded"] == total
        # Resumed downloads fetch each byte once (plus the small files fetched at open; the
        # manifest is fetched before the cache exists and not counted).
        small = sum((local.path / n).stat().st_size for n in ("episodes.bin", "stats.json"))
        assert stats["bytes_received"] == total + small
        assert stats["failed_attempts"] == len(shards)
        assert not list((store.path / "shards").glob(".*part"))
    finally:
        server.close()


def test_a_corrupt_resumed_download_is_refetched_whole_then_a_clear_error(local, tmp_path):
    """A checksum mismatch discards the partial file: the next attempt starts from byte 0."""
    name = local.manifest["shards"][1]["file"]
    corrupt_root = tmp_path / "served"
    import shutil

    shutil.copytree(local.path, corrupt_root)
    data = bytearray((corrupt_root / name).read_bytes())
    data[-1] ^= 0xFF
    (corrupt_root / name).write_bytes(bytes(data))
    server = RangeServer(corrupt_root)
    try:
        store = ts.Store.open(
            server.url, cache_dir=tmp_path / "c", retries=1, retry_backoff=0.01, prefetch_threads=0
        )
        ep = int(np.flatnonzero(local.episode_shards == 1)[0])
        with pytest.raises(ts.RemoteStoreError, match="checksum mismatch") as info:
            store.gather([int(local.episode_starts[ep])])
        assert name in str(info.value) and "2 attempt(s)" in str(info.value)
        mine = [r for r in server.shard_requests() if r["name"] == name]
        assert [r["range"] for r in mine] == [None, None]
        assert list((store.path / "shards").iterdir()) == []
    finally:
        server.close()


def test_busy_server_retry_after_is_honoured_inside_the_transport(local, tmp_path):
    server = RangeServer(local.path, busy_first=1, retry_after="1")
    try:
        store = ts.Store.open(
            server.url, cache_dir=tmp_path, retries=2, retry_backoff=0.01, prefetch_threads=0
        )
        t0 = time.monotonic()
        ids = [0]
        np.testing.assert_array_equal(
            store.gather(ids)["observation.state"], local.gather(ids)["observation.state"]
        )
        # urllib3 waited the server's Retry-After (1 s), far above the 0.01 s backoff.
        assert time.monotonic() - t0 >= 0.9
        first = local.manifest["shards"][0]["file"]
        assert [r["name"] for r in server.shard_requests()] == [first, first]
        assert store.cache_stats()["failed_attempts"] == 0  # retried below the cache's loop
    finally:
        server.close()


def test_connections_are_pooled(local, tmp_path):
    server = RangeServer(local.path)
    try:
        store = ts.Store.open(server.url, cache_dir=tmp_path, prefetch_threads=0)
        store.gather(all_ids(local))
        requests = server.requests
        assert len(requests) >= 3 + len(local.manifest["shards"])
        # One thread, keep-alive: every request rides the same connection.
        assert len({r["port"] for r in requests}) == 1, requests
    finally:
        server.close()


def test_gave_up_names_the_attempts(local, tmp_path):
    server = RangeServer(local.path, busy_first=100, retry_after="0")
    try:
        store = ts.Store.open(
            server.url, cache_dir=tmp_path, retries=2, retry_backoff=0.01, prefetch_threads=0
        )
        with pytest.raises(ts.RemoteStoreError, match=r"gave up after 3 request\(s\)") as info:
            store.gather([0])
        assert "503" in str(info.value)
    finally:
        server.close()


# -- a real object-store API: moto's S3 server on loopback, through s3fs -----------------------


@pytest.fixture
def s3_server():
    pytest.importorskip("s3fs")
    server_mod = pytest.importorskip("moto.server")
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


def test_s3_store_through_s3fs_matches_local_and_respects_the_cache(
    local, tmp_path, s3_server, monkeypatch
):
    import s3fs

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server)
    fs = s3fs.S3FileSystem(client_kwargs={"endpoint_url": s3_server})
    fs.mkdir("bucket")
    for p in local.path.rglob("*"):
        if p.is_file():
            fs.pipe(f"bucket/store/{p.relative_to(local.path).as_posix()}", p.read_bytes())
    s3fs.S3FileSystem.clear_instance_cache()
    sizes = [s["num_bytes"] for s in local.manifest["shards"]]
    cap = 2 * max(sizes)
    store = ts.Store.open("s3://bucket/store", cache_dir=tmp_path, cache_bytes=cap)
    rng = np.random.default_rng(0)
    for _ in range(20):
        ids = rng.integers(0, local.num_frames, 1)
        np.testing.assert_array_equal(
            store.gather(ids)["observation.state"], local.gather(ids)["observation.state"]
        )
        assert store.cache_stats()["resident_bytes"] <= cap
    stats = store.cache_stats()
    assert stats["downloads"] > len(sizes) // 3 and stats["evictions"] > 0
