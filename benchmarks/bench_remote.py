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
3. Locality (``--locality``, run alone): 20 tasks with Zipf sizes (rows of 256 B), a store 4x
   ``cache_bytes``, served with a link cap (``--bandwidth-mbs``, shared by all connections)
   and a delay per request (``--link-latency-ms``); cosine 1 -> 5 over the run. For locality
   off and ``ShardLocal(window=K)``: bytes downloaded / store bytes and / the bytes of the
   frames the run draws (each task's bytes x its epochs drawn), shard hit rate, samples/s, and
   samples/s of the local store. Shards are fetched whole (no per-piece checksums yet), and
   Mosaic Streaming is not run (see docs/remote.md).

    python benchmarks/bench_remote.py --locality [--loc-frames 160000] [--loc-steps 300]
"""

from __future__ import annotations

import argparse
import http.server
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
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


def serve(directory: str, latency: float, bandwidth: float = 0.0) -> None:
    """The server process: prints its port, then serves ``directory``. ``bandwidth`` (bytes/s,
    0: none) caps the bytes sent over all connections together, as one link would."""
    link = threading.Lock()
    free_at = [time.monotonic()]

    class Handler(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **kw):
            super().__init__(*a, directory=directory, **kw)

        def log_message(self, *args):
            pass

        def do_GET(self):
            if latency:
                time.sleep(latency)
            super().do_GET()

        def copyfile(self, source, outputfile):
            if not bandwidth:
                return super().copyfile(source, outputfile)
            while chunk := source.read(64 << 10):
                with link:
                    start = max(time.monotonic(), free_at[0])
                    free_at[0] = start + len(chunk) / bandwidth
                time.sleep(max(0.0, start - time.monotonic()))
                outputfile.write(chunk)

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    httpd.daemon_threads = True
    print(httpd.server_address[1], flush=True)
    httpd.serve_forever()


def start_server(
    directory: Path, latency: float, bandwidth: float = 0.0
) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, __file__, "--serve", str(directory), "--latency", str(latency)]
    proc = subprocess.Popen(
        cmd + ["--bandwidth", str(bandwidth)],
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
    ap.add_argument("--locality", action="store_true", help="run section 3 only")
    ap.add_argument("--loc-frames", type=int, default=160_000)
    ap.add_argument("--loc-shard-kb", type=int, default=64)
    ap.add_argument("--loc-steps", type=int, default=300)
    ap.add_argument("--loc-batch", type=int, default=64)
    ap.add_argument("--loc-windows", default="1,2,4")
    ap.add_argument("--bandwidth-mbs", type=float, default=100.0)
    ap.add_argument("--link-latency-ms", type=float, default=20.0)
    ap.add_argument("--serve", help=argparse.SUPPRESS)
    ap.add_argument("--latency", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--bandwidth", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args.serve, args.latency, args.bandwidth)
        return
    if args.locality:
        locality_section(args)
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


def build_zipf_store(path: Path, frames: int, shard_bytes: int, tasks: int = 20) -> ts.Store:
    """``tasks`` tasks with Zipf(1) sizes, rows of 256 B (state [60] + action [4] float32),
    written task after task (as ingest writes them), episodes of 60-140 frames."""
    rng = np.random.default_rng(0)
    features = {
        "observation.state": {"dtype": "float32", "shape": [60]},
        "action": {"dtype": "float32", "shape": [4]},
    }
    weights = 1.0 / np.arange(1, tasks + 1)
    sizes = np.maximum((frames * weights / weights.sum()).astype(int), 200)
    with ts.StoreWriter(path, features=features, shard_bytes=shard_bytes, fsync=False) as w:
        for task, n in enumerate(sizes):
            left = int(n)
            while left > 0:
                t = min(left, int(rng.integers(60, 140)))
                w.add_episode(
                    f"task{task:02d}",
                    {
                        "observation.state": rng.normal(size=(t, 60)).astype(np.float32),
                        "action": rng.normal(size=(t, 4)).astype(np.float32),
                    },
                )
                left -= t
    return ts.Store.open(path)


def locality_section(args: argparse.Namespace) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench-locality-"))
    try:
        local = build_zipf_store(tmp / "store", args.loc_frames, args.loc_shard_kb << 10)
        store_bytes = sum(local.shard_bytes)
        budget = store_bytes // 4
        steps, batch = args.loc_steps, args.loc_batch
        cpu = next(
            (
                line.split(":", 1)[1].strip()
                for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")
            ),
            "unknown CPU",
        )
        print(
            f"{cpu}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}\n"
            f"store: {local.num_frames} frames of 256 B, 20 Zipf tasks, "
            f"{len(local.shard_bytes)} shards of {args.loc_shard_kb} KiB, "
            f"{store_bytes / 2**20:.1f} MiB; cache_bytes {budget / 2**20:.1f} MiB (store / 4); "
            f"link {args.bandwidth_mbs:g} MB/s, {args.link_latency_ms:g} ms a request; "
            f"{steps} batches of {batch}, cosine 1 -> 5, windows [-1, 0] / [0..15]"
        )

        def dataset(store, locality):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                ds = TemperatureSampledDataset(
                    store,
                    "cosine:1:5",
                    batch_size=batch,
                    total_steps=steps,
                    seed=0,
                    deltas=DELTAS,
                    prefetch_batches=4,
                    locality=locality,
                )
            return ds, [str(w.message) for w in caught]

        # The bytes of the frames the run draws: task bytes x epochs drawn (same task draws
        # with and without locality).
        ref, _ = dataset(local, None)
        draws = ref.sampler.task_counts(0, steps * batch)
        task_bytes = np.array(
            [
                sum(
                    local.shard_bytes[s]
                    for s in np.unique(local.episode_shards[local.episode_tasks == t])
                )
                for t in range(local.num_tasks)
            ]
        )
        drawn_bytes = float((task_bytes * draws / ref.sampler.task_frames).sum())

        def timed(ds):
            t0 = time.perf_counter()
            for _ in ds:
                pass
            return steps * batch / (time.perf_counter() - t0)

        local_rate = timed(dataset(local, None)[0])
        print(
            f"frames drawn cover {drawn_bytes / 2**20:.1f} MiB of task bytes "
            f"({drawn_bytes / store_bytes:.2f}x the store)\n"
            "| order | working set | downloaded / store | downloaded / drawn | hit rate | "
            "samples/s | vs local |\n|---|---|---|---|---|---|---|"
        )
        print(f"| local store | - | - | - | - | {local_rate:,.0f} | 1.00x |")
        proc, url = start_server(local.path, args.link_latency_ms / 1000, args.bandwidth_mbs * 1e6)
        try:
            modes = [("off (whole shards)", None)] + [
                (f"ShardLocal(window={k})", ts.ShardLocal(k))
                for k in (int(x) for x in args.loc_windows.split(","))
            ]
            for label, locality in modes:
                remote = ts.Store.open(
                    url, cache_dir=tmp / f"cache-{label}", cache_bytes=budget, prefetch_threads=4
                )
                ds, warned = dataset(remote, locality)
                need = ds.sampler.working_set_bytes(remote)
                rate = timed(ds)
                st = remote.cache_stats()
                assert st["resident_bytes"] <= budget
                note = " (warned: cache below it)" if warned else ""
                print(
                    f"| {label} | {need / 2**20:.1f} MiB{note} | "
                    f"{st['bytes_downloaded'] / store_bytes:.2f}x | "
                    f"{st['bytes_downloaded'] / drawn_bytes:.2f}x | {st['hit_rate']:.1%} | "
                    f"{rate:,.0f} | {rate / local_rate:.2f}x |"
                )
                remote._remote.close()
        finally:
            proc.terminate()
            proc.wait()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
