"""Resuming ``TemperatureSampler`` far into training: saved cursors vs replaying the draws.

    python benchmarks/bench_resume.py [--step 1000000] [--batch 32]

A state saved at ``--step`` (without replacement, 10 tasks, 2000 episodes): the time of
``load_state_dict`` plus the first batch, best of 3, (a) with the per-task cursors the state
carries (installed after the checks of ``load_state_dict``) and (b) the same state without them,
which is what states held before the samplers saved cursors: the sampler replays every task
draw before the resume point. Both in this process, on this machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import tempsample_rs as ts
from tempsample_rs.torch import TemperatureSampler


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--step", type=int, default=1_000_000)
    p.add_argument("--batch", type=int, default=32)
    args = p.parse_args()
    print(f"cpu: {cpu_model()}; vector kernels: {'on' if ts.VECTOR_KERNELS else 'off'}")
    episode = np.repeat(np.arange(2000), 50)
    task = (episode % 10).astype(np.int64)
    kw = dict(num_samples=args.batch * (args.step + 10), batch_size=args.batch, seed=4)
    saved = TemperatureSampler(episode, task, "cosine:1:5", **kw)
    state = json.loads(json.dumps(saved.state_dict(consumed=args.batch * args.step)))
    without = {k: v for k, v in state.items() if k not in ("cursors", "check")}
    times = {}
    for name, st in (("with cursors", state), ("replay (no cursors)", without)):
        best = float("inf")
        for _ in range(3):
            r = TemperatureSampler(episode, task, "cosine:1:5", **kw)
            t0 = time.perf_counter()
            r.load_state_dict(st)
            next(r.batches())
            best = min(best, time.perf_counter() - t0)
        times[name] = best
        print(f"{name}: load + first batch at step {args.step:,}: {best * 1e3:.1f} ms")
    ratio = times["replay (no cursors)"] / times["with cursors"]
    print(f"replay / cursors: {ratio:.0f}x")


if __name__ == "__main__":
    main()
