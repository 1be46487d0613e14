"""``tempsample demo``: the main job on built-in data, no downloads."""

from __future__ import annotations

import argparse
import time

import numpy as np

from tempsample_rs._core import IndexSampler, TaskMixture
from tempsample_rs.mixtures import task_sizes
from tempsample_rs.planning import format_plan, plan

# An imbalanced collection shaped like the seed paper's: pick-and-place dominates.
DEMO_TASKS = [
    ("pick_place_goal", 200),
    ("pick_place_bin", 200),
    ("stack_on_puck", 200),
    ("push_puck", 10),
    ("press_button", 10),
    ("open_drawer", 10),
    ("close_drawer", 10),
]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the built-in demonstration (no downloads)",
        description="Temperature sampling on a built-in imbalanced collection.",
    )
    p.add_argument("--steps", type=int, default=2000, help="training steps (default 2000)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def synthetic_table(seed: int):
    rng = np.random.default_rng(seed)
    lengths, tasks = [], []
    for t, (_, demos) in enumerate(DEMO_TASKS):
        lengths += list(rng.integers(60, 140, size=demos))
        tasks += [t] * demos
    return np.array(lengths), np.array(tasks)


def run(args: argparse.Namespace) -> int:
    names = [n for n, _ in DEMO_TASKS]
    lengths, tasks = synthetic_table(args.seed)
    sizes = task_sizes(lengths, tasks)
    total = args.steps * args.batch_size
    print(f"{len(lengths)} episodes, {lengths.sum()} frames over {len(names)} tasks")
    print(f"training: {args.steps} steps x batch {args.batch_size}\n")
    for label, mixture in [
        ("random (tau = 1)", TaskMixture.proportional(sizes)),
        ("cosine warming 1 -> 5", TaskMixture.temperature(sizes, "cosine:1:5")),
    ]:
        sampler = IndexSampler(lengths, tasks, mixture, total, seed=args.seed)
        t0 = time.perf_counter()
        drawn = sampler.sample(0, total)
        dt = time.perf_counter() - t0
        seen = np.bincount(drawn["task_index"], minlength=len(names))
        distinct = [
            len(np.unique(drawn["index"][drawn["task_index"] == t])) for t in range(len(names))
        ]
        print(f"== {label}: {total} samples drawn in {dt * 1e3:.1f} ms")
        print(format_plan(plan(sizes, mixture, total), names, sizes))
        print("realised share: " + ", ".join(f"{n}={s / total:.3f}" for n, s in zip(names, seen)))
        print(
            "distinct frames seen / task frames: "
            + ", ".join(f"{n}={d}/{s}" for n, d, s in zip(names, distinct, sizes))
            + "\n"
        )
    return 0
