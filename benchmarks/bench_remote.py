"""Remote store over loopback HTTP: cold-cache throughput with prefetch on vs off, and the cache
hit rate of a cosine-warming run on a store 4x the cache.

    python benchmarks/bench_remote.py [--frames 400000] [--shard-kb 512] [--latency-ms 0,10]

The store (state [38] + action [4] float32, 7 imbalanced tasks as in bench_torch.py, episodes
of 60-140 frames) is served by a separate process (``http.server``'s ThreadingHTTPServer, with an
optional per-request delay standing in for a remote round trip). The client is
``TemperatureSampledDataset`` (cosine 1 -> 5, windows: history 2, horizon 16) iterated with
``num_workers=0``.

1. Cold cache: a fresh cache directory, no bound; samples/s over the first ``--steps`` batches
   of ``--batch`` with prefetch off (``prefetch_threads=0``, ``prefetch_batches=0``: each gather
   downloads its missing shards one after the other) and on (4 threads, 8 batches ahead).
2. Hit rate: ``cache_bytes`` = a quarter of the shard bytes, ``--hit-steps`` batches of
   ``--hit-batch``; shard requests of gathers found resident, per quarter of the run, for a
   store written task after task (as ingest writes it) and one with the episodes of all tasks
   shuffled over the shards, prefetch off and on.
"""

from __future__ import annotations

import argparse
import http.server
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tempsample_rs as ts
from tempsample_rs.torch import TemperatureSampledDataset

OBS, ACT = 38, 4
DELTAS = {"observation.state": [-1, 0], "action": list(range(16))}


def build_store(path: Path, frames: int, shard_bytes: int, shuffled: bool) -> ts.Store:
    """Episodes written task after task (as ingest writes one source after the other), or
    with the tasks interleaved over all shards (``shuffled``)."""
    rng = np.random.default_rng(0)
    features = {
        "observation.state": {"dtype": "float32", "shape": [OBS]},
        "action": {"dtype": "float32", "shape": [ACT]},
    }
    plan = [("pick_place_goal", 0.3), ("pick_place_bin", 0.3), ("stack_on_puck", 0.3)]
    plan += [(f"rare_{i}", 0.025) for i in range(4)]
    episodes = []
    for name, share in plan:
        left = int(frames * share)
        while left > 0:
            t = min(left, int(rng.integers(60, 140)))
            episodes.append((name, t))
            left -= t
    order = rng.permutation(len(episodes)) if shuffled else range(len(episodes))
    with ts.StoreWriter(path, features=features, shard_bytes=shard_bytes, fsync=False) as w:
        for i in order:
            name, t = episodes[i]
            w.add_episode(
                name,
                {
                    "observation.state": rng.normal(size=(t, OBS)).astype(np.float32),
                    "action": rng.normal(size=(t, ACT)).astype(np.float32),
                },
            )
    return ts.Store.open(path)


def serve(directory: str, latency: float) -> None:
    """The server process: prints its port, then serves ``directory``."""

    class Handler(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **kw):
            super().__init__(*a, directory=directory, **kw)

        def log_message(self, *args):
            pass

        def do_GET(self):
            if latency:
                time.sleep(latency)
            super().do_GET()

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    httpd.daemon_threads = True
    print(httpd.server_address[1], flush=True)
    httpd.serve_forever()


def start_server(directory: Path, latency: float) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, __file__, "--serve", str(directory), "--latency", str(latency)],
        stdout=subprocess.PIPE,
        text=True,
    )
    port = int(proc.stdout.readline())
    return proc, f"http://127.0.0.1:{port}"


def run(store: ts.Store, steps: int, batch: int, prefetch: int) -> tuple[float, float]:
    ds = TemperatureSampledDataset(
        store,
        "cosine:1:5",
        batch_size=batch,
        total_steps=steps,
        seed=0,
        deltas=DELTAS,
        prefetch_batches=prefetch,
    )
    t0 = time.perf_counter()
    first = None
    for _ in ds:
        if first is None:
            first = time.perf_counter() - t0
    return time.perf_counter() - t0, first or 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=400_000)
    ap.add_argument("--shard-kb", type=int, default=512)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--hit-steps", type=int, default=2000)
    ap.add_argument("--hit-batch", type=int, default=8)
    ap.add_argument("--latency-ms", default="0,10")
    ap.add_argument("--serve", help=argparse.SUPPRESS)
    ap.add_argument("--latency", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args.serve, args.latency)
        return

    tmp = Path(tempfile.mkdtemp(prefix="bench-remote-"))
    try:
        local = build_store(tmp / "store", args.frames, args.shard_kb << 10, False)
        shuffled = build_store(tmp / "shuffled", args.frames, args.shard_kb << 10, True)
        shards = local.manifest["shards"]
        total = local.manifest["totals"]["num_bytes"]
        print(
            f"store: {local.num_frames} frames, {len(shards)} shards, {total / 2**20:.1f} MiB; "
            f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
        )
        secs, _ = run(local, args.steps, args.batch, 0)
        print(f"local store (hot page cache): {args.steps * args.batch / secs:,.0f} samples/s")

        print(
            f"\n1. cold cache, {args.steps} batches of {args.batch}\n"
            "| latency/request | prefetch | samples/s | first batch | downloaded | ratio on/off |\n"
            "|---|---|---|---|---|---|"
        )
        for ms in [float(x) for x in args.latency_ms.split(",")]:
            proc, url = start_server(local.path, ms / 1000)
            try:
                rates = {}
                for mode in ("off", "on"):
                    cache = tmp / f"cache-{ms}-{mode}"
                    threads, ahead = (0, 0) if mode == "off" else (4, 8)
                    store = ts.Store.open(url, cache_dir=cache, prefetch_threads=threads)
                    secs, first = run(store, args.steps, args.batch, ahead)
                    rates[mode] = args.steps * args.batch / secs
                    got = store.cache_stats()["bytes_downloaded"] / 2**20
                    ratio = f"{rates['on'] / rates['off']:.2f}x" if mode == "on" else ""
                    print(
                        f"| {ms:g} ms | {mode} | {rates[mode]:,.0f} | {first * 1000:.0f} ms | "
                        f"{got:.1f} MiB | {ratio} |"
                    )
                    store._remote.close()
            finally:
                proc.terminate()
                proc.wait()

        budget = total // 4
        schedule = ts.Schedule.parse("cosine:1:5")
        temps = [
            f"{schedule.temperature(q / 4):.1f}-{schedule.temperature((q + 1) / 4):.1f}"
            for q in range(4)
        ]
        print(
            f"\n2. shard hit rate: cache_bytes = {budget / 2**20:.1f} MiB (store / 4), "
            f"{args.hit_steps} batches of {args.hit_batch}, cosine 1 -> 5\n"
            "| layout | prefetch | "
            + " | ".join(f"{q * 25}-{(q + 1) * 25}% (tau {t})" for q, t in enumerate(temps))
            + " | whole run | downloaded | evictions |\n|---|---|---|---|---|---|---|---|---|"
        )
        layouts = {"task after task": local, "shuffled": shuffled}
        for layout, src in layouts.items():
            proc, url = start_server(src.path, 0.0)
            try:
                for mode in ("off", "on"):
                    threads, ahead = (0, 0) if mode == "off" else (4, 4)
                    store = ts.Store.open(
                        url,
                        cache_dir=tmp / f"cache-hit-{layout}-{mode}",
                        cache_bytes=budget,
                        prefetch_threads=threads,
                    )
                    ds = TemperatureSampledDataset(
                        store,
                        "cosine:1:5",
                        batch_size=args.hit_batch,
                        total_steps=args.hit_steps,
                        seed=0,
                        deltas=DELTAS,
                        prefetch_batches=ahead,
                    )
                    it = iter(ds)
                    quarter = args.hit_steps // 4
                    prev, cells = store.cache_stats(), []
                    for _ in range(4):
                        for _ in range(quarter):
                            next(it)
                        now = store.cache_stats()
                        hits, misses = now["hits"] - prev["hits"], now["misses"] - prev["misses"]
                        cells.append(f"{hits / max(hits + misses, 1):.1%}")
                        prev = now
                    s = store.cache_stats()
                    assert s["resident_bytes"] <= budget
                    print(
                        f"| {layout} | {mode} | {' | '.join(cells)} | {s['hit_rate']:.1%} | "
                        f"{s['bytes_downloaded'] / total:.1f}x the store | {s['evictions']} |"
                    )
                    store._remote.close()
            finally:
                proc.terminate()
                proc.wait()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
