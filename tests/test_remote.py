"""Remote stores over a real loopback HTTP server: lazy open, exact gathers, the bounded LRU
cache, sharing between processes, retries, corruption, file:// and fsspec URLs, pickling, and
the torch dataset's prefetch."""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import socket
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Dict, Optional

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs import _core
from tempsample_rs.errors import (
    GatherIndexError,
    InvalidArgumentError,
    RemoteStoreError,
    ShardNotPresentError,
    StoreError,
)

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [4]},
    "action": {"dtype": "float32", "shape": [2]},
}
DEMOS = (("pick", 14), ("drawer", 6), ("button", 3), ("rare", 1))
DELTAS = {"observation.state": [-1, 0], "action": list(range(4))}


def write_store(path: Path, shard_bytes: int = 1024) -> ts.Store:
    """About 16 shards of ~2 KiB; row values encode the global frame id."""
    rng = np.random.default_rng(0)
    order = [name for name, n in DEMOS for _ in range(n)]
    rng.shuffle(order)
    frame = 0
    with ts.StoreWriter(path, FEATURES, shard_bytes=shard_bytes, fsync=False) as w:
        for name in order:
            t = int(rng.integers(8, 40))
            ids = np.arange(frame, frame + t, dtype=np.float32)
            w.add_episode(
                name,
                {
                    "observation.state": np.stack([ids, ids + 0.5, -ids, ids * 2], axis=1),
                    "action": np.stack([ids + 0.25, -ids], axis=1),
                },
            )
            frame += t
    return ts.Store.open(path)


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> ts.Store:
    store = write_store(tmp_path_factory.mktemp("remote-src") / "store")
    assert len(store.manifest["shards"]) >= 12
    return store


# -- a loopback server with fault injection ---------------------------------------------------


class Server:
    """Serves ``root`` over HTTP on 127.0.0.1 and counts requests per path.

    ``drop_first``: the first k GETs of each shard file send the headers and half the body,
    then close the connection; ``always_drop``: every shard GET does; ``corrupt``: a file name
    served with one byte flipped (same size); ``latency``: seconds before each response.
    """

    def __init__(
        self,
        root: Path,
        drop_first: int = 0,
        always_drop: bool = False,
        corrupt: Optional[str] = None,
        latency: float = 0.0,
    ) -> None:
        self.root = root
        self.counts: Counter = Counter()
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def do_GET(self):
                name = self.path.lstrip("/")
                with server.lock:
                    server.counts[name] += 1
                    seen = server.counts[name]
                if latency:
                    time.sleep(latency)
                path = server.root / name
                if not path.is_file():
                    self.send_error(404)
                    return
                data = path.read_bytes()
                if corrupt is not None and name == corrupt:
                    data = data[:-1] + bytes([data[-1] ^ 0xFF])
                self.send_response(200)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                shard = name.startswith("shards/")
                if shard and (always_drop or seen <= drop_first):
                    self.wfile.write(data[: len(data) // 2])
                    self.wfile.flush()
                    self.connection.shutdown(socket.SHUT_RDWR)
                    self.close_connection = True
                    return
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def shard_requests(self) -> Dict[str, int]:
        with self.lock:
            return {k: v for k, v in self.counts.items() if k.startswith("shards/")}

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server(local):
    s = Server(local.path)
    yield s
    s.close()


def gather_all(store: ts.Store, ids: np.ndarray, batch: int = 16) -> Dict[str, np.ndarray]:
    parts = [store.gather(ids[i : i + batch], deltas=DELTAS) for i in range(0, len(ids), batch)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def assert_same(a: Dict[str, np.ndarray], b: Dict[str, np.ndarray]) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def cached_shards(store: ts.Store) -> list:
    return sorted(p.name for p in (store.path / "shards").glob("shard-*.safetensors"))


# -- tests ------------------------------------------------------------------------------------


def test_open_downloads_no_shard_and_gathers_match_local(local, server, tmp_path):
    store = ts.Store.open(server.url, cache_dir=tmp_path / "cache")
    assert store.is_remote and store.url == server.url
    assert server.shard_requests() == {}
    assert cached_shards(store) == []
    # The episode table, tasks, stats and sampling need no shard.
    np.testing.assert_array_equal(store.episode_lengths, local.episode_lengths)
    np.testing.assert_array_equal(store.episode_shards, local.episode_shards)
    assert store.task_names == local.task_names and store.stats == local.stats
    sampler = ts.IndexSampler(
        store.episode_lengths,
        store.episode_tasks,
        ts.TaskMixture.temperature(ts.task_sizes(store.episode_lengths, store.episode_tasks), 2.0),
        1000,
    )
    drawn = sampler.sample(0, 64)
    assert server.shard_requests() == {}

    got = store.gather(drawn["index"], deltas=DELTAS, episode_index=drawn["episode_index"])
    want = local.gather(drawn["index"], deltas=DELTAS, episode_index=drawn["episode_index"])
    assert_same(got, want)
    touched = {
        local.manifest["shards"][s]["file"]
        for s in np.unique(local.episode_shards[drawn["episode_index"]])
    }
    assert set(server.shard_requests()) == touched
    assert all(n == 1 for n in server.shard_requests().values())

    ids = np.random.default_rng(1).permutation(local.num_frames)
    assert_same(gather_all(store, ids), gather_all(local, ids))
    stats = store.cache_stats()
    assert stats["downloads"] == len(local.manifest["shards"]) == stats["resident_shards"]
    assert stats["bytes_downloaded"] == local.manifest["totals"]["num_bytes"]
    assert stats["hits"] > 0 and stats["evictions"] == 0
    assert max(server.shard_requests().values()) == 1
    # Cached files are the originals.
    for entry in local.manifest["shards"]:
        assert (store.path / entry["file"]).read_bytes() == (
            local.path / entry["file"]
        ).read_bytes()
    assert store.verify() == []
    assert local.cache_stats() is None

    # A bad id is the gather's usual error, and downloads nothing.
    before = dict(server.counts)
    with pytest.raises(GatherIndexError):
        store.gather([local.num_frames])
    assert dict(server.counts) == before


def test_reopen_uses_the_cache(local, server, tmp_path):
    a = ts.Store.open(server.url, cache_dir=tmp_path)
    a.gather(np.arange(local.num_frames))
    first = server.shard_requests()
    b = ts.Store.open(server.url, cache_dir=tmp_path)
    assert b.path == a.path
    assert_same(b.gather(np.arange(local.num_frames)), local.gather(np.arange(local.num_frames)))
    assert server.shard_requests() == first  # nothing downloaded again
    assert b.cache_stats()["downloads"] == 0


def test_offline_open_uses_the_cached_copy(local, tmp_path, monkeypatch):
    server = Server(local.path)
    url = server.url
    ids = np.arange(0, local.num_frames, 7)
    online = ts.Store.open(url, cache_dir=tmp_path)
    online.gather(ids[: len(ids) // 2])  # only some shards cached
    cached = set(cached_shards(online))
    assert cached and len(cached) < len(local.manifest["shards"])
    server.close()  # the remote is gone from here on

    with pytest.raises(RemoteStoreError, match="no usable cached copy"):
        ts.Store.open(url, cache_dir=tmp_path / "elsewhere", offline=True)
    off = ts.Store.open(url, cache_dir=tmp_path, offline=True)
    assert off.path == online.path and off.num_frames == local.num_frames
    assert_same(off.gather(ids[: len(ids) // 2]), local.gather(ids[: len(ids) // 2]))
    with pytest.raises(RemoteStoreError, match="offline .* not in the cache"):
        off.gather(ids)
    assert set(cached_shards(off)) == cached  # nothing fetched, nothing broken
    clone = pickle.loads(pickle.dumps(off))  # workers reopen offline too
    assert_same(clone.gather(ids[:3]), local.gather(ids[:3]))

    monkeypatch.setenv("TEMPSAMPLE_OFFLINE", "1")
    assert ts.Store.open(url, cache_dir=tmp_path).path == online.path
    monkeypatch.delenv("TEMPSAMPLE_OFFLINE")
    # Online but unreachable: falls back to the cached copy, with a warning.
    with pytest.warns(UserWarning, match="using the copy of the store in the cache"):
        fallback = ts.Store.open(url, cache_dir=tmp_path, retries=0)
    assert_same(fallback.gather(ids[:5]), local.gather(ids[:5]))


def test_lru_bound_with_store_four_times_the_cache(local, server, tmp_path):
    sizes = [s["num_bytes"] for s in local.manifest["shards"]]
    budget = sum(sizes) // 4
    store = ts.Store.open(server.url, cache_dir=tmp_path, cache_bytes=budget, prefetch_threads=0)
    shard_of = local.episode_shards
    starts = local.episode_starts
    # Touch shards 0, 1, 2, ... one at a time; then 0 again, which must have been evicted.
    order = list(range(len(sizes))) + [0]
    resident_max = 0
    for s in order:
        ep = int(np.flatnonzero(shard_of == s)[0])
        got = store.gather([int(starts[ep])], deltas=DELTAS)
        want = local.gather([int(starts[ep])], deltas=DELTAS)
        assert_same(got, want)
        on_disk = sum(p.stat().st_size for p in (store.path / "shards").glob("shard-*"))
        resident_max = max(resident_max, on_disk)
        assert on_disk <= budget
    stats = store.cache_stats()
    assert resident_max <= budget and stats["resident_bytes"] <= budget
    assert stats["evictions"] >= len(sizes) - budget // max(sizes)
    assert server.shard_requests()[local.manifest["shards"][0]["file"]] == 2  # evicted, refetched

    # LRU, not FIFO: keep shard 1 hot while streaming the others; it is never refetched.
    hot = int(starts[int(np.flatnonzero(shard_of == 1)[0])])
    store.gather([hot])
    before = server.shard_requests()[local.manifest["shards"][1]["file"]]
    for s in range(2, len(sizes)):
        ep = int(np.flatnonzero(shard_of == s)[0])
        store.gather([hot])
        store._remote._last_flush = 0.0  # flush the use times at once
        store.gather([int(starts[ep])])
    assert server.shard_requests()[local.manifest["shards"][1]["file"]] == before

    # One gather needing more than the cache is a clear error.
    with pytest.raises(RemoteStoreError, match="more than cache_bytes"):
        store.gather(np.arange(local.num_frames))


def _child_gathers(url: str, cache_dir: str, barrier, queue) -> None:
    try:
        store = ts.Store.open(url, cache_dir=cache_dir)
        barrier.wait(timeout=20)
        ids = np.random.default_rng(os.getpid()).permutation(store.num_frames)
        out = store.gather(ids, deltas=DELTAS)
        order = np.argsort(ids)
        queue.put(("ok", out["observation.state"][order][:, 1, 0].tolist()))
    except BaseException as exc:
        queue.put(("error", repr(exc)))


def test_two_processes_share_a_cache_and_download_once(local, server, tmp_path):
    ctx = mp.get_context("fork")
    barrier, queue = ctx.Barrier(3), ctx.Queue()
    procs = [
        ctx.Process(target=_child_gathers, args=(server.url, str(tmp_path), barrier, queue))
        for _ in range(3)
    ]
    for p in procs:
        p.start()
    results = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    assert all(r[0] == "ok" for r in results), results
    for _, values in results:
        assert values == list(range(local.num_frames))
    requests = server.shard_requests()
    assert len(requests) == len(local.manifest["shards"])
    assert set(requests.values()) == {1}, requests


def test_dropped_connections_are_retried(local, tmp_path):
    server = Server(local.path, drop_first=2)
    try:
        store = ts.Store.open(server.url, cache_dir=tmp_path, retries=3, retry_backoff=0.01)
        ids = np.arange(local.num_frames)
        assert_same(store.gather(ids, deltas=DELTAS), local.gather(ids, deltas=DELTAS))
        assert set(server.shard_requests().values()) == {3}
        assert store.cache_stats()["failed_attempts"] == 2 * len(local.manifest["shards"])
        assert not list((store.path / "shards").glob(".*part"))
    finally:
        server.close()


def test_always_dropping_server_raises_after_retries(local, tmp_path):
    server = Server(local.path, always_drop=True)
    try:
        store = ts.Store.open(
            server.url, cache_dir=tmp_path, retries=2, retry_backoff=0.01, prefetch_threads=0
        )
        assert store.num_frames == local.num_frames  # the small files come through
        with pytest.raises(RemoteStoreError) as info:
            store.gather([0])
        msg = str(info.value)
        name = local.manifest["shards"][0]["file"]
        assert server.url in msg and name in msg and "3 attempt(s)" in msg, msg
        assert "connection closed" in msg or "IncompleteRead" in msg, msg
        assert server.shard_requests() == {name: 3}
        assert list((store.path / "shards").iterdir()) == []
        assert isinstance(info.value, StoreError) and isinstance(info.value, OSError)
    finally:
        server.close()


def test_corrupt_shard_is_refused_and_never_cached(local, tmp_path):
    name = local.manifest["shards"][2]["file"]
    server = Server(local.path, corrupt=name)
    try:
        store = ts.Store.open(server.url, cache_dir=tmp_path, retries=1, retry_backoff=0.01)
        ep = int(np.flatnonzero(local.episode_shards == 2)[0])
        with pytest.raises(RemoteStoreError) as info:
            store.gather([int(local.episode_starts[ep])])
        msg = str(info.value)
        want = local.manifest["shards"][2]["xxh3_64"]
        assert name in msg and "checksum" in msg and f"expected {want}" in msg, msg
        assert "got " in msg and server.shard_requests() == {name: 2}
        assert list((store.path / "shards").iterdir()) == []
        # Other shards still work.
        other = int(np.flatnonzero(local.episode_shards == 0)[0])
        ids = [int(local.episode_starts[other])]
        assert_same(store.gather(ids), local.gather(ids))
    finally:
        server.close()


def test_missing_store_and_missing_shard(local, server, tmp_path):
    with pytest.raises(RemoteStoreError, match="manifest.json: not found"):
        ts.Store.open(server.url + "/nowhere", cache_dir=tmp_path)
    with pytest.raises(RemoteStoreError, match="cannot connect|Connection refused"):
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        sock.close()
        ts.Store.open(f"http://127.0.0.1:{port}", cache_dir=tmp_path, retries=0)
    with pytest.raises(InvalidArgumentError, match="remote stores"):
        ts.Store.open(local.path, cache_bytes=10)


def test_file_url(local, tmp_path):
    store = ts.Store.open(local.path.as_uri(), cache_dir=tmp_path, cache_bytes=1 << 20)
    assert store.path != local.path and store.path.is_relative_to(tmp_path)
    ids = np.random.default_rng(3).integers(0, local.num_frames, 200)
    assert_same(gather_all(store, ids), gather_all(local, ids))


def test_fsspec_url(local, tmp_path):
    fsspec = pytest.importorskip("fsspec")
    mem = fsspec.filesystem("memory")
    for p in local.path.rglob("*"):
        if p.is_file():
            mem.pipe(f"/remote-test/{p.relative_to(local.path).as_posix()}", p.read_bytes())
    store = ts.Store.open("memory://remote-test", cache_dir=tmp_path)
    ids = np.arange(local.num_frames)
    assert_same(store.gather(ids, deltas=DELTAS), local.gather(ids, deltas=DELTAS))
    mem.rm("/remote-test", recursive=True)


def test_pickle_carries_url_and_cache_options(local, server, tmp_path):
    store = ts.Store.open(server.url, cache_dir=tmp_path, cache_bytes=1 << 20, retries=1)
    store.gather([0])
    back = pickle.loads(pickle.dumps(store))
    assert back.url == server.url and back.path == store.path
    assert back._remote.cache_bytes == 1 << 20 and back._remote.retries == 1
    ids = np.arange(local.num_frames)
    assert_same(back.gather(ids), local.gather(ids))


def test_lazy_local_store_and_xxh3(local, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(local.path, copy)
    for p in (copy / "shards").iterdir():
        p.unlink()
    lazy = ts.Store.open(copy, lazy_shards=True)
    assert lazy.num_frames == local.num_frames
    with pytest.raises(ShardNotPresentError, match="not present"):
        lazy.gather([0])
    name = local.manifest["shards"][0]["file"]
    shutil.copy(local.path / name, copy / name)
    assert_same(lazy.gather([0]), local.gather([0]))
    assert pickle.loads(pickle.dumps(lazy))._core.lazy
    h, n = _core.xxh3_file(local.path / name)
    assert f"{h:016x}" == local.manifest["shards"][0]["xxh3_64"]
    assert n == local.manifest["shards"][0]["num_bytes"]


def test_torch_dataset_with_prefetch_matches_local(local, server, tmp_path):
    pytest.importorskip("torch")
    from tempsample_rs.torch import TemperatureSampledDataset

    sizes = [s["num_bytes"] for s in local.manifest["shards"]]
    remote = ts.Store.open(server.url, cache_dir=tmp_path, cache_bytes=sum(sizes) // 2)
    kw = dict(mixture="cosine:1:5", batch_size=4, total_steps=40, seed=7, deltas=DELTAS)
    ours = TemperatureSampledDataset(remote, prefetch_batches=4, **kw)
    theirs = TemperatureSampledDataset(local, **kw)
    assert ours.fingerprint == theirs.fingerprint
    got = list(ours)
    want = list(theirs)
    assert len(got) == len(want) == 40
    for a, b in zip(got, want):
        assert sorted(a) == sorted(b)
        for k in a:
            assert a[k].equal(b[k]), k
    assert ours.state_dict() == theirs.state_dict()
    stats = remote.cache_stats()
    assert stats["prefetched"] > 0 and stats["hits"] > 0, stats
    assert stats["resident_bytes"] <= sum(sizes) // 2


def test_dataloader_workers_share_the_cache(local, server, tmp_path):
    pytest.importorskip("torch")
    from tempsample_rs.torch import TemperatureSampledDataset
    from torch.utils.data import DataLoader

    remote = ts.Store.open(server.url, cache_dir=tmp_path)
    kw = dict(mixture="cosine:1:5", batch_size=8, total_steps=24, seed=3, deltas=DELTAS)
    ours = TemperatureSampledDataset(remote, prefetch_batches=3, **kw)
    want = list(TemperatureSampledDataset(local, **kw))
    got = list(DataLoader(ours, batch_size=None, num_workers=2))
    assert [int(b["step"]) for b in got] == list(range(24))
    for a, b in zip(got, want):
        for k in b:
            assert a[k].equal(b[k]), k
    assert set(server.shard_requests().values()) == {1}
