"""Store gather benchmark: numpy memmap baselines and ``Store.gather`` side by side.

Run (defaults take about a minute and 2 x --size-gb of disk under --dir)::

    PYTHONPATH=python python benchmarks/bench_store.py [--size-gb 2] [--threads 1,2]
        [--cold] [--scale] [--dir /tmp/tempsample-bench]

Sections:

* hot: 4096 random rows of 256 B and of 64 KiB from page cache: ``mm[idx]``,
  ``np.take(mm, idx, axis=0, out=buf)``, and ``store.gather`` with 1..N threads.
* windows: history 2 / horizon 16 windows (``deltas``) vs a per-item ``__getitem__`` in numpy.
* cold (``--cold``): evict the shard from the page cache (``posix_fadvise(DONTNEED)``), then
  gather random 256 B rows with ``advice="random"`` vs ``"normal"`` (and a numpy memmap).
* scale (``--scale``): a synthetic store of 10^8 frames of 8 bytes: write, open, resident
  memory, gather throughput.

The numpy baselines read the very same bytes: they memmap the tensor inside our safetensors
shard (the shard is an ordinary safetensors file).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import struct
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
from tempsample_rs.store import Store, StoreWriter

BATCH = 4096


def rss_mib(kind: str = "VmRSS") -> float:
    """Resident memory of this process (MiB): ``VmRSS`` (all), ``RssAnon`` (heap: what the
    library allocates) or ``RssFile`` (mapped page-cache pages, shared with the OS cache)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(kind + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def prefault(store: Store, mm: np.memmap = None) -> None:
    """Maps every page of the store (and of ``mm``) into this process, so the timed runs see
    page-cache hits only, not the one-time minor fault of each page's first touch."""
    n = store.num_frames
    frame_bytes = sum(
        np.dtype(f["dtype"]).itemsize * int(np.prod(f["shape"])) for f in store.features.values()
    )
    step = max(1, (64 << 20) // max(1, frame_bytes))
    for start in range(0, n, step):
        store.gather(np.arange(start, min(n, start + step)))
    if mm is not None:
        flat = mm.reshape(-1).view(np.uint8)
        int(flat[::4096].sum())


def tensor_memmap(shard: Path, name: str) -> np.memmap:
    """A numpy memmap of tensor ``name`` inside a safetensors file."""
    with open(shard, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    t = header[name]
    dtype = {"F32": np.float32, "U8": np.uint8, "I64": np.int64}[t["dtype"]]
    return np.memmap(
        shard, dtype=dtype, mode="r", offset=8 + n + t["data_offsets"][0], shape=tuple(t["shape"])
    )


def median_time(fn: Callable[[np.ndarray], object], batches: List[np.ndarray]) -> float:
    """Median seconds per call over ``batches`` (one untimed warm-up call first)."""
    fn(batches[0])
    times = []
    for idx in batches:
        t0 = time.perf_counter()
        fn(idx)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def build(path: Path, features: Dict[str, dict], frames: int, ep_len: int, fill) -> Store:
    """Writes a single-shard store (so the numpy baseline sees one array) unless it exists."""
    if (path / "manifest.json").exists():
        s = Store.open(path)
        if s.num_frames == frames and s.features == features:
            return s
    t0 = time.perf_counter()
    row = sum(np.dtype(f["dtype"]).itemsize * int(np.prod(f["shape"])) for f in features.values())
    with StoreWriter(
        path, features, shard_bytes=frames * row + 1, overwrite=True, fsync=False
    ) as w:
        start = 0
        while start < frames:
            n = min(ep_len, frames - start)
            w.add_episode(f"task{(start // ep_len) % 7}", fill(start, n))
            start += n
    print(
        f"  built {path.name}: {frames:,} frames, {frames * row / 2**30:.2f} GiB "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return Store.open(path)


def warm(path: Path) -> None:
    """Reads every file once so the hot runs measure page-cache gathers, not disk."""
    for f in path.rglob("*.safetensors"):
        with open(f, "rb") as fh:
            while fh.readinto(bytearray(1 << 24)):
                pass


def hot(path: Path, feature: str, threads: List[int], reps: int, rng) -> None:
    store = Store.open(path)
    mm = tensor_memmap(store.path / store.manifest["shards"][0]["file"], feature)
    n, row_bytes = mm.shape[0], mm[0].nbytes
    prefault(store, mm)
    batches = [rng.integers(0, n, BATCH) for _ in range(reps)]
    buf = np.empty((BATCH, *mm.shape[1:]), mm.dtype)
    # The machine's ceiling: one contiguous copy of the same byte count (anonymous memory).
    src = np.ones_like(buf)
    results = {
        "memcpy (contiguous)": median_time(lambda i: np.copyto(buf, src), batches),
        "mm[idx]": median_time(lambda i: mm[i], batches),
        "np.take(out=)": median_time(lambda i: np.take(mm, i, axis=0, out=buf), batches),
        # numpy buffers `out` when mode="raise" (its docs say so); "clip" writes directly.
        "np.take(out=, clip)": median_time(
            lambda i: np.take(mm, i, axis=0, out=buf, mode="clip"), batches
        ),
    }
    for t in threads:
        out = store.gather(batches[0], features=[feature], threads=t)
        results[f"gather t={t}"] = median_time(
            lambda i, t=t: store.gather(i, features=[feature], threads=t), batches
        )
        results[f"gather(out=) t={t}"] = median_time(
            lambda i, t=t, out=out: store.gather(i, features=[feature], out=out, threads=t),
            batches,
        )
    # check: same bytes as the baseline
    got = store.gather(batches[1], features=[feature])[feature]
    assert np.array_equal(got, mm[batches[1]]), "gather disagrees with the memmap baseline"
    base = results["np.take(out=, clip)"]
    print(
        f"\n  {BATCH} random rows of {row_bytes:,} B "
        f"({n:,} rows, {n * row_bytes / 2**30:.2f} GiB store)"
    )
    print(f"  {'method':<22}{'ms/batch':>10}{'ns/row':>10}{'GB/s':>8}{'vs take/clip':>14}")
    for name, sec in results.items():
        print(
            f"  {name:<22}{sec * 1e3:>10.3f}{sec / BATCH * 1e9:>10.0f}"
            f"{BATCH * row_bytes / sec / 1e9:>8.2f}{base / sec:>13.2f}x"
        )
    t1 = [k for k in results if k.startswith("gather(out=) t=")]
    if len(t1) >= 2:
        print(
            f"  thread scaling (out=): {results[t1[0]] / results[t1[-1]]:.2f}x "
            f"from {t1[0]} to {t1[-1]}"
        )


def windows(path: Path, threads: List[int], reps: int, rng) -> None:
    store = Store.open(path)
    deltas = {"observation.state": [-1, 0], "action": list(range(16))}
    starts, lengths = store.episode_starts, store.episode_lengths
    shard = store.path / store.manifest["shards"][0]["file"]
    mms = {k: tensor_memmap(shard, k) for k in deltas}
    prefault(store)
    for m in mms.values():
        int(m.reshape(-1).view(np.uint8)[::4096].sum())
    b = 256
    batches = [rng.integers(0, store.num_frames, b) for _ in range(reps)]

    def getitem(i: int) -> dict:
        # What a map-style dataset's __getitem__ does per sample, in numpy.
        ep = int(np.searchsorted(starts, i, side="right") - 1)
        lo, hi = starts[ep], starts[ep] + lengths[ep] - 1
        item = {}
        for k, d in deltas.items():
            want = i + np.asarray(d)
            item[k] = mms[k][np.clip(want, lo, hi)]
            item[f"{k}_is_pad"] = (want < lo) | (want > hi)
        return item

    def per_item(idx):
        items = [getitem(int(i)) for i in idx]
        return {k: np.stack([it[k] for it in items]) for k in items[0]}

    ref = per_item(batches[0])
    got = store.gather(batches[0], deltas=deltas)
    for k in ref:
        assert np.array_equal(ref[k], got[k]), k
    results = {"per-item __getitem__": median_time(per_item, batches[:5])}
    for t in threads:
        results[f"gather(deltas) t={t}"] = median_time(
            lambda i, t=t: store.gather(i, deltas=deltas, features=list(deltas), threads=t),
            batches,
        )
    base = results["per-item __getitem__"]
    print(f"\n  windows: batch {b}, observation.state [-1, 0] (256 B), action 0..15 (64 B)")
    print(f"  {'method':<24}{'ms/batch':>10}{'us/sample':>11}{'speedup':>9}")
    for name, sec in results.items():
        print(f"  {name:<24}{sec * 1e3:>10.3f}{sec / b * 1e6:>11.2f}{base / sec:>8.1f}x")


def evict(path: Path) -> None:
    os.sync()
    for f in [*path.rglob("*.safetensors"), path / "episodes.bin"]:
        fd = os.open(f, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def cold(path: Path, threads: List[int], rng, rows: int) -> None:
    print(f"\n  cold cache: {rows} random 256 B rows after posix_fadvise(DONTNEED)")
    print(f"  {'method':<34}{'ms':>9}{'rows/s':>10}")
    n = Store.open(path).num_frames
    runs = [("numpy memmap (default advice)", None, 1)]
    for t in threads:
        runs += [
            (f"gather advice=normal t={t}", "normal", t),
            (f"gather advice=random t={t}", "random", t),
        ]
    for name, advice, t in runs:
        idx = rng.integers(0, n, rows)
        evict(path)
        if advice is None:
            mm = tensor_memmap(path / "shards" / "shard-000000.safetensors", "observation.state")
            t0 = time.perf_counter()
            _ = mm[idx]
            sec = time.perf_counter() - t0
            del mm
        else:
            s = Store.open(path, advice=advice)
            t0 = time.perf_counter()
            s.gather(idx, features=["observation.state"], threads=t)
            sec = time.perf_counter() - t0
            del s
        print(f"  {name:<34}{sec * 1e3:>9.1f}{rows / sec:>10,.0f}")


def scale(root: Path, threads: List[int], rng) -> None:
    frames, ep_len = 10**8, 100
    path = root / "scale"
    print(f"\n  scale: {frames:,} frames x 8 B (int64), episodes of {ep_len} frames")
    features = {"x": {"dtype": "int64", "shape": []}}
    if not (path / "manifest.json").exists():
        t0 = time.perf_counter()
        block = np.arange(ep_len, dtype=np.int64)
        with StoreWriter(path, features, overwrite=True, fsync=False) as w:
            for e in range(frames // ep_len):
                w.add_episode(f"task{e % 13}", {"x": block + e * ep_len})
        print(f"  write: {time.perf_counter() - t0:.1f} s")
    disk = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    rss0 = rss_mib("RssAnon")
    t0 = time.perf_counter()
    s = Store.open(path)
    t_open = time.perf_counter() - t0
    rss1 = rss_mib("RssAnon")
    print(
        f"  open: {t_open * 1e3:.0f} ms, {s.num_episodes:,} episodes, "
        f"{len(s.manifest['shards'])} shards, "
        f"{disk / 2**30:.2f} GiB on disk; anonymous RSS +{rss1 - rss0:.0f} MiB after open"
    )
    for phase in ("first touch", "prefaulted"):
        if phase == "prefaulted":
            prefault(s)
        for t in threads:
            batches = [rng.integers(0, frames, BATCH) for _ in range(20)]
            sec = median_time(lambda i, t=t: s.gather(i, threads=t), batches)
            got = s.gather(batches[0])["x"]
            assert np.array_equal(got, batches[0])
            print(
                f"  gather {BATCH} rows t={t} ({phase}): {sec * 1e3:.2f} ms, "
                f"{BATCH / sec / 1e6:.2f} M rows/s"
            )
    print(
        f"  RSS after gathers: anonymous {rss_mib('RssAnon'):.0f} MiB, "
        f"mapped file pages {rss_mib('RssFile'):.0f} MiB "
        f"(peak {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB)"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--size-gb", type=float, default=2.0, help="size of each of the two stores (GiB)"
    )
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--reps", type=int, default=30, help="batches per measurement")
    p.add_argument(
        "--dir", default="/tmp/tempsample-bench", help="where the stores are built (kept)"
    )
    p.add_argument(
        "--cold", action="store_true", help="also run the cold-cache comparison (needs root)"
    )
    p.add_argument("--cold-rows", type=int, default=4096)
    p.add_argument("--scale", action="store_true", help="also run the 10^8-frame scale run")
    p.add_argument("--skip-hot", action="store_true")
    args = p.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    root = Path(args.dir)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    size = int(args.size_gb * 2**30)
    print(
        f"bench_store: python {sys.version.split()[0]}, numpy {np.__version__}, "
        f"{os.cpu_count()} CPUs, threads {threads}"
    )

    small_features = {
        "observation.state": {"dtype": "float32", "shape": [64]},
        "action": {"dtype": "float32", "shape": [16]},
    }
    n_small = size // 320

    def fill_small(start, n):
        g = np.arange(start, start + n, dtype=np.float32)[:, None]
        return {"observation.state": np.repeat(g, 64, axis=1), "action": np.repeat(-g, 16, axis=1)}

    big_features = {"x": {"dtype": "uint8", "shape": [65536]}}
    n_big = size // 65536
    pattern = rng.integers(0, 255, (64, 65536), dtype=np.uint8)

    def fill_big(start, n):
        return {"x": pattern[:n]}

    small = build(root / "rows256", small_features, n_small, 500, fill_small).path
    if not args.skip_hot:
        big = build(root / "rows64k", big_features, n_big, 64, fill_big).path
        warm(small)
        warm(big)
        hot(small, "observation.state", threads, args.reps, rng)
        hot(big, "x", threads, max(5, args.reps // 3), rng)
        windows(small, threads, args.reps, rng)
    if args.cold:
        # No map of the store may be alive here: DONTNEED keeps pages that are mapped.
        gc.collect()
        cold(small, threads, rng, args.cold_rows)
    if args.scale:
        scale(root, threads, rng)
    return 0


if __name__ == "__main__":
    sys.exit(main())
