"""A/B of two engine builds on one table: processes alternate, best of N per cell.

    python benchmarks/bench_engine_ab.py --a /path/to/old/python --b python \
        --frames 1e7 --episodes 1e5 --rounds 5

Each side is a directory put first on PYTHONPATH (a checkout's `python/` with its built
`_core` extension), plus optional environment settings: `--a python --a-env TEMPSAMPLE_SIMD=0
--b python` times one build's scalar path against its vector kernels. Every round runs A
then B in fresh processes; each process times
`IndexSampler.sample(start, 10**6)` with and without replacement, into fresh arrays and into
reused `out=` arrays, on one thread, best of 5 calls after a warm-up call. The table is the
sampler benchmark's Zipf table (tempsample_rs.benchmark.zipf_table), tau = 2. Prints the best
of all rounds per cell and the A/B ratio of those bests (this VM's timings swing up to 2x
between runs, so the best of several alternating rounds is the fair comparison).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, os, sys, time
os.environ["TEMPSAMPLE_NUM_THREADS"] = "1"
import numpy as np
import tempsample_rs as ts
from tempsample_rs.benchmark import OUTPUTS, zipf_table

frames, episodes = int(float(sys.argv[1])), int(float(sys.argv[2]))
lengths, tasks = zipf_table(frames, episodes)
mix = ts.TaskMixture.temperature(ts.task_sizes(lengths, tasks), 2.0)
n = 1_000_000
res = {}
for replacement in (True, False):
    s = ts.IndexSampler(lengths, tasks, mix, 10**9, seed=1, replacement=replacement)
    start = 0 if replacement else 10**6
    s.sample(start, n)
    out = {k: np.empty(n, np.int64) for k in OUTPUTS}
    for reuse in (False, True):
        best = float("inf")
        for _ in range(5):
            t = time.perf_counter()
            s.sample(start, n, out=out) if reuse else s.sample(start, n)
            best = min(best, time.perf_counter() - t)
        key = ("repl" if replacement else "norepl") + ("_out" if reuse else "")
        res[key] = best / n * 1e9
print(json.dumps(res))
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--a", required=True, help="PYTHONPATH entry of build A")
    parser.add_argument("--b", required=True, help="PYTHONPATH entry of build B")
    parser.add_argument("--a-env", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--b-env", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--frames", default="1e7")
    parser.add_argument("--episodes", default="1e5")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)
    best: dict = {"a": {}, "b": {}}
    for _ in range(args.rounds):
        for side in ("a", "b"):
            extra = dict(kv.split("=", 1) for kv in getattr(args, f"{side}_env"))
            env = {**os.environ, "PYTHONPATH": getattr(args, side), **extra}
            out = subprocess.run(
                [sys.executable, "-c", CHILD, args.frames, args.episodes],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            ).stdout
            for key, ns in json.loads(out).items():
                best[side][key] = min(best[side].get(key, float("inf")), ns)
    print(f"frames={args.frames} episodes={args.episodes}, best of {args.rounds} rounds, ns/draw")
    print("| cell | A | B | A/B |\n|---|---|---|---|")
    for key in best["a"]:
        a, b = best["a"][key], best["b"][key]
        print(f"| {key} | {a:.1f} | {b:.1f} | {a / b:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
