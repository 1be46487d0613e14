"""Measure the harness: expert success and episode lengths per task, and control steps per second.

Run ``python -m tempsample_rs.sim.report [--episodes 50] [--seed 0] [--tasks a,b]``; prints a
Markdown table (the numbers in docs/sim.md come from it).
"""

from __future__ import annotations

import argparse
import platform
import time
from typing import Dict, List, Optional, Sequence

import mujoco
import numpy as np

from tempsample_rs.sim.env import PandaEnv
from tempsample_rs.sim.experts import expert_for
from tempsample_rs.sim.tasks import TASK_NAMES, get_task

__all__ = ["measure_task", "measure_idle_rate", "main"]


def measure_task(task: str, episodes: int, seed: int) -> Dict[str, float]:
    """Run the expert on ``episodes`` seeded episodes (seeds ``seed .. seed + episodes - 1``).

    Returns success rate, episode lengths (mean / min / max over all episodes) and control steps
    per second (wall clock and process CPU time, expert included).
    """
    spec = get_task(task)
    env = PandaEnv(spec)
    expert = expert_for(spec)
    lengths: List[int] = []
    wins = 0
    steps = 0
    wall, cpu = time.perf_counter(), time.process_time()
    for k in range(episodes):
        obs = env.reset(seed=seed + k)
        expert.reset()
        done = success = False
        while not done:
            obs, success, done, _ = env.step(expert.act(obs))
            steps += 1
        wins += bool(success)
        lengths.append(env.t)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {
        "success": wins / episodes,
        "len_mean": float(np.mean(lengths)),
        "len_min": float(np.min(lengths)),
        "len_max": float(np.max(lengths)),
        "horizon": float(spec.horizon),
        "steps": float(steps),
        "steps_per_s_wall": steps / wall,
        "steps_per_s_cpu": steps / cpu,
    }


def measure_idle_rate(task: str = "pick_place_goal", steps: int = 2000) -> Dict[str, float]:
    """Control steps per second of the env alone (zero actions, arm in free space)."""
    env = PandaEnv(task, horizon=steps + 1)
    env.reset(seed=0)
    zero = np.zeros(4, dtype=np.float32)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        env.step(zero)
    return {
        "steps_per_s_wall": steps / (time.perf_counter() - wall),
        "steps_per_s_cpu": steps / (time.process_time() - cpu),
    }


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Command-line entry point; prints the Markdown report."""
    parser = argparse.ArgumentParser(prog="python -m tempsample_rs.sim.report", description=__doc__)
    parser.add_argument("--episodes", type=int, default=50, help="episodes per task (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default 0)")
    parser.add_argument("--tasks", default=",".join(TASK_NAMES), help="comma-separated task names")
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    print(
        f"mujoco {mujoco.__version__}, python {platform.python_version()}, {platform.machine()}, "
        f"{args.episodes} episodes per task, seeds {args.seed}..{args.seed + args.episodes - 1}, "
        f"one process, one core"
    )
    print()
    print(
        "| task | group | expert success | length mean (min-max) | horizon | steps/s wall | "
        "steps/s CPU |"
    )
    print("|---|---|---|---|---|---|---|")
    total_steps = total_wall = total_cpu = 0.0
    for task in tasks:
        r = measure_task(task, args.episodes, args.seed)
        spec = get_task(task)
        total_steps += r["steps"]
        total_wall += r["steps"] / r["steps_per_s_wall"]
        total_cpu += r["steps"] / r["steps_per_s_cpu"]
        print(
            f"| {task} | {'high' if spec.high_resource else 'low'} | "
            f"{r['success'] * 100:.0f}% ({round(r['success'] * args.episodes)}/{args.episodes}) | "
            f"{r['len_mean']:.1f} ({r['len_min']:.0f}-{r['len_max']:.0f}) | {spec.horizon} | "
            f"{r['steps_per_s_wall']:.0f} | {r['steps_per_s_cpu']:.0f} |",
            flush=True,
        )
    print(
        f"| all (expert rollouts) | | | | | {total_steps / total_wall:.0f} | "
        f"{total_steps / total_cpu:.0f} |"
    )
    idle = measure_idle_rate()
    print(
        f"| env only, zero action, free space | | | | | {idle['steps_per_s_wall']:.0f} | "
        f"{idle['steps_per_s_cpu']:.0f} |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
