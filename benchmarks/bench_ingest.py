"""Ingest throughput with 1 and 2 worker processes, and the time to assemble 1,000 parts.

Run (about a minute; a few hundred MB of disk under --dir)::

    PYTHONPATH=python python benchmarks/bench_ingest.py [--mib 192] [--parts 1000]
        [--dir /tmp/tempsample-bench-ingest] [--no-crc-check]

Sections:

* ingest: a synthetic RLDS dataset (16 TFRecord files of ``tf.train.Example`` episodes, float
  step features) ingested three ways, side by side in this process: the single-process
  ``ingest_sources`` (the baseline), ``ingest_parallel`` with 1 worker (parts + assemble, in
  this process) and with 2 workers. Frames/s and MB/s (of TFRecord input) and the ratio to
  the baseline. The goal is >= 1.7x with 2 workers on 2 cores. The CRC32C implementation in
  use is printed.
* assemble: ``assemble_stores`` of N one-episode parts (default 1,000), for tiny shards and
  for shards 64x larger; the goal is < 5 s, and the same time for both (no shard bytes are
  read or copied: they are hard-links).

Each timing is the best of ``--repeat`` runs, with the CPU time of that run (this process and
its worker processes). On a machine shared with other jobs the wall times are noisy and the
worker speed-up is meaningless when the cores are busy: the load average is printed with them.
The CPU times (MB per CPU-second) are what a core does, busy machine or not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import struct
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Tuple

import numpy as np
from tempsample_rs.assemble import assemble_stores
from tempsample_rs.ingest import combine, tfrecord
from tempsample_rs.ingest.parts import ingest_parallel
from tempsample_rs.ingest.rlds import RLDSReader
from tempsample_rs.store import StoreWriter


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# -- a minimal tf.train.Example / TFRecord writer ------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _ld(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def _float_feature(values: np.ndarray) -> bytes:
    packed = np.ascontiguousarray(values, dtype="<f4").tobytes()
    return _ld(2, _ld(1, packed))  # Feature.float_list { value: packed }


def _int_feature(values: np.ndarray) -> bytes:
    packed = b"".join(_varint(int(v)) for v in values)
    return _ld(3, _ld(1, packed))  # Feature.int64_list { value: packed }


def _example(features: Dict[str, bytes]) -> bytes:
    entries = b"".join(_ld(1, _ld(1, k.encode()) + _ld(2, v)) for k, v in features.items())
    return _ld(1, entries)  # Example.features { feature: map }


def _frame(record: bytes) -> bytes:
    head = struct.pack("<Q", len(record))
    return (
        head
        + struct.pack("<I", tfrecord.masked_crc32c(head))
        + record
        + struct.pack("<I", tfrecord.masked_crc32c(record))
    )


def make_rlds(root: Path, mib: float, files: int = 16, steps: int = 100) -> int:
    """Writes about ``mib`` MiB of TFRecord episodes; returns the number of frames."""
    root.mkdir(parents=True)
    rng = np.random.default_rng(0)
    dims = {"observation/state": 7, "observation/depth": 256, "action": 7}
    step_bytes = 4 * sum(dims.values())
    per_file = max(1, int(mib * 2**20 / (files * steps * step_bytes)))
    lengths = []
    frames = 0
    for s in range(files):
        data = bytearray()
        for _ in range(per_file):
            feats = {
                f"steps/{k}": _float_feature(rng.normal(size=steps * d)) for k, d in dims.items()
            }
            feats["steps/is_first"] = _int_feature((np.arange(steps) == 0).astype(np.int64))
            data += _frame(_example(feats))
            frames += steps
        (root / f"synth-train.tfrecord-{s:05d}-of-{files:05d}").write_bytes(bytes(data))
        lengths.append(str(per_file))
    info = {"name": "synth", "version": "1.0.0"}
    info["splits"] = [{"name": "train", "shardLengths": lengths}]
    (root / "dataset_info.json").write_text(json.dumps(info))
    return frames


_WORKER_CPU = [0.0]  # CPU seconds the worker processes reported (ingest_unit results)


def cpu_seconds() -> float:
    """CPU time of this process plus what the worker processes reported (they are children
    of multiprocessing's fork server, so the rusage of this process does not see them)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    return me.ru_utime + me.ru_stime + _WORKER_CPU[0]


def best(fn: Callable[[], None], repeat: int) -> Tuple[float, float]:
    """(best wall time, CPU time of that run) over ``repeat`` runs. The CPU time does not
    depend on how busy the machine is; the wall time does."""
    runs = []
    for _ in range(repeat):
        c0, t0 = cpu_seconds(), time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0, cpu_seconds() - c0))
    return min(runs)


def bench_ingest(work: Path, mib: float, repeat: int, verify_crc: bool) -> None:
    src = work / "rlds"
    frames = make_rlds(src, mib)
    in_bytes = sum(p.stat().st_size for p in src.glob("*.tfrecord-*"))
    out = work / "out"

    def reader() -> RLDSReader:
        return RLDSReader(src, verify_crc=verify_crc)

    def single() -> None:
        combine.ingest_sources([reader()], out, overwrite=True, progress=False, log=lambda m: None)

    def parallel(n: int) -> Callable[[], None]:
        def run() -> None:
            parts = work / "parts"
            ingest_parallel(
                [reader()],
                out,
                workers=n,
                unit_bytes=1,
                parts_dir=parts,
                keep_parts=True,
                overwrite=True,
                progress=False,
                log=lambda m: None,
            )
            if n > 1:  # with 1 worker the units ran in this process
                for note in parts.glob("part-*.json"):
                    _WORKER_CPU[0] += json.loads(note.read_text()).get("cpu_seconds", 0.0)
            shutil.rmtree(parts)

        return run

    crc_name = "the core's crc32c (hardware CRC instructions where the CPU has them)"
    print(
        f"ingest: {frames:,} frames, {in_bytes / 1e6:.0f} MB of TFRecord in 16 files; "
        f"CRC32C: {'checked with ' + crc_name if verify_crc else 'not checked'}"
    )
    rows = [("single process (baseline)", single), ("1 worker (parts)", parallel(1))]
    rows.append(("2 workers (parts)", parallel(2)))
    base = None
    for name, fn in rows:
        t, cpu = best(fn, repeat)
        base = base or t
        print(
            f"  {name:28s} {t:7.2f} s  {frames / t / 1e3:8.1f} k frames/s  "
            f"{in_bytes / t / 1e6:7.1f} MB/s  {base / t:5.2f}x   (CPU {cpu:6.2f} s: "
            f"{in_bytes / cpu / 1e6:6.1f} MB per CPU-second)"
        )
    shutil.rmtree(out)


def bench_assemble(work: Path, n: int, repeat: int) -> None:
    feats = {"x": {"dtype": "float32", "shape": [16]}}
    for rows in (4, 256):
        parts: List[Path] = []
        for k in range(n):
            p = work / f"parts{rows}" / f"p{k:05d}"
            with StoreWriter(p, feats, fsync=False) as w:
                w.add_episode(f"task{k % 7}", {"x": np.full((rows, 16), k, np.float32)})
            parts.append(p)
        shard_kib = (parts[0] / "shards" / "shard-000000.safetensors").stat().st_size / 1024
        out = work / "assembled"

        def run() -> None:
            assemble_stores(parts, out, overwrite=True, progress=False)

        t, cpu = best(run, repeat)
        print(
            f"assemble {n:,} parts of one {shard_kib:6.1f} KiB shard each "
            f"({n * shard_kib / 1024:6.1f} MiB in all): {t:6.2f} s (goal < 5 s), CPU {cpu:.2f} s"
        )
        shutil.rmtree(out)
        shutil.rmtree(work / f"parts{rows}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mib", type=float, default=192, help="TFRecord MiB to ingest")
    ap.add_argument("--parts", type=int, default=1000, help="parts to assemble")
    ap.add_argument("--repeat", type=int, default=2, help="runs per timing (best is shown)")
    ap.add_argument("--dir", default="/tmp/tempsample-bench-ingest")
    ap.add_argument("--no-crc-check", action="store_true", help="ingest without CRC checks")
    ap.add_argument("--skip-ingest", action="store_true")
    ap.add_argument("--skip-assemble", action="store_true")
    args = ap.parse_args()
    work = Path(args.dir)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    print(f"CPU: {cpu_model()} ({os.cpu_count()} logical CPUs); Python {platform.python_version()}")
    print(f"load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())} (shared machine: noisy)")
    try:
        if not args.skip_ingest:
            bench_ingest(work, args.mib, args.repeat, not args.no_crc_check)
        if not args.skip_assemble:
            bench_assemble(work, args.parts, args.repeat)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
