"""``tempsample sim record|eval|render``: the MuJoCo Franka Panda harness from the command line.

- ``record --demos pick_place_goal=200,press_button=10 --out DIR``: scripted-expert demos as MCAP.
- ``eval --policy CKPT --episodes N --seed S``: per-task success of a trained BC policy.
- ``render --task T --out FILE.gif [--policy CKPT]``: an animation (or ``.png`` strip) of a rollout.

mujoco and torch are imported inside the subcommands, so ``tempsample --help`` stays fast.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any, Dict, List, Optional

__all__ = ["add_parser", "parse_demos"]


def parse_demos(text: str) -> Dict[str, int]:
    """``"pick_place_goal=200,press_button=10"`` -> ``{"pick_place_goal": 200, ...}``."""
    from tempsample_rs.errors import InvalidArgumentError

    out: Dict[str, int] = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, count = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = int(count)
        except ValueError:
            raise InvalidArgumentError(
                f"--demos takes TASK=COUNT pairs separated by commas, got {item!r}"
            ) from None
    if not out:
        raise InvalidArgumentError(
            "--demos is empty; e.g. --demos pick_place_goal=200,push_puck=10"
        )
    return out


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="MuJoCo Panda harness: record expert demos, evaluate or render policies",
        description=__doc__.split("\n\n")[0],
    )
    cmds = p.add_subparsers(dest="sim_command", metavar="COMMAND")

    r = cmds.add_parser("record", help="record scripted-expert demos as MCAP files")
    r.add_argument(
        "--demos",
        required=True,
        help="TASK=COUNT pairs, e.g. pick_place_goal=200,pick_place_bin=200,press_button=10",
    )
    r.add_argument("--out", required=True, help="directory of the .mcap files")
    r.add_argument("--seed", type=int, default=0, help="first episode seed of every task")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_record)

    e = cmds.add_parser("eval", help="per-task success of a trained policy checkpoint")
    e.add_argument("--policy", required=True, help="checkpoint (.pt) written by training")
    e.add_argument("--episodes", type=int, default=20, help="episodes per task (default 20)")
    e.add_argument(
        "--seed", type=int, default=None, help="seed of episode 0 (default EVAL_SEED = 1000000)"
    )
    e.add_argument("--tasks", default=None, help="comma-separated (default: the policy's tasks)")
    e.add_argument("--execute", type=int, default=None, help="override actions per chunk")
    e.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    e.set_defaults(func=_eval)

    v = cmds.add_parser("render", help="render a rollout (expert or policy) to .gif or .png")
    v.add_argument("--task", required=True)
    v.add_argument("--seed", type=int, default=1_000_000)
    v.add_argument("--out", required=True, help=".gif animation or .png strip")
    v.add_argument("--policy", default=None, help="checkpoint (default: the scripted expert)")
    v.add_argument("--camera", default="front", choices=["front", "top"])
    v.add_argument("--width", type=int, default=320)
    v.add_argument("--height", type=int, default=240)
    v.set_defaults(func=_render)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _record(args: argparse.Namespace) -> int:
    from tempsample_rs.sim.record import record_demos

    demos = parse_demos(args.demos)
    t0 = time.perf_counter()
    results = record_demos(demos, args.out, seed=args.seed, progress=not args.quiet)
    failed = [r for r in results if not r["success"]]
    written = len(results) - len(failed)
    print(f"wrote {written} demos to {args.out} in {time.perf_counter() - t0:.1f} s")
    for task, n in demos.items():
        print(f"  {task}: {n}")
    if failed:
        seeds = ", ".join(f"{r['task']}@{r['seed']}" for r in failed)
        print(f"skipped {len(failed)} failed expert episode(s): {seeds}")
    return 0


def _eval_job(path: str, task: str, episodes: int, seed: Optional[int], execute: Optional[int]):
    import torch

    from tempsample_rs.policy import evaluate_policy, load_policy

    torch.set_num_threads(1)
    policy = load_policy(path)
    if execute is not None:
        policy.execute = execute
    return evaluate_policy(policy, [task], episodes, seed)


def _eval(args: argparse.Namespace) -> int:
    from tempsample_rs.errors import InvalidArgumentError
    from tempsample_rs.experiments.panda import wilson_interval
    from tempsample_rs.policy import load_checkpoint
    from tempsample_rs.sim.tasks import TASK_NAMES, get_task

    ckpt = load_checkpoint(args.policy)
    if args.tasks:
        tasks = [get_task(t.strip()).name for t in args.tasks.split(",") if t.strip()]
    else:
        tasks = [t for t in TASK_NAMES if t in ckpt["task_names"]]
    unknown = [t for t in tasks if t not in ckpt["task_names"]]
    if unknown:
        raise InvalidArgumentError(
            f"the policy was not trained on {unknown}; it knows {ckpt['task_names']}"
        )
    if args.episodes < 1:
        raise InvalidArgumentError(f"--episodes must be >= 1, got {args.episodes}")
    t0 = time.perf_counter()
    jobs = [(args.policy, t, args.episodes, args.seed, args.execute) for t in tasks]
    results: Dict[str, Any] = {}
    if args.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context(method)) as ex:
            for part in ex.map(_eval_job, *zip(*jobs)):
                results.update(part)
    else:
        for job in jobs:
            results.update(_eval_job(*job))
    rows: List[List[str]] = [["task", "group", "success", "95% interval", "episodes"]]
    total_s = total_n = 0
    for t in tasks:
        s, n = results[t]["successes"], results[t]["episodes"]
        lo, hi = wilson_interval(s, n)
        rows.append(
            [
                t,
                "high" if get_task(t).high_resource else "low",
                f"{100 * s / n:.0f}%",
                f"[{100 * lo:.0f}, {100 * hi:.0f}]",
                str(n),
            ]
        )
        total_s, total_n = total_s + s, total_n + n
    lo, hi = wilson_interval(total_s, total_n)
    rows.append(["all", "", f"{100 * total_s / total_n:.0f}%", f"[{100 * lo:.0f}, {100 * hi:.0f}]",
                 str(total_n)])  # fmt: skip
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    for i, r in enumerate(rows):
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
        if i == 0:
            print("  ".join("-" * w for w in widths))
    seed = 1_000_000 if args.seed is None else args.seed
    print(
        f"{args.policy}: {args.episodes} episodes per task from seed {seed} in "
        f"{time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )
    return 0


def _render(args: argparse.Namespace) -> int:
    # A headless machine needs an offscreen GL backend chosen before mujoco is imported.
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tempsample_rs.sim.rollout import render_rollout

    policy = None
    if args.policy:
        from tempsample_rs.policy import load_policy

        policy = load_policy(args.policy)
    info = render_rollout(
        args.task,
        args.seed,
        args.out,
        policy,
        camera=args.camera,
        width=args.width,
        height=args.height,
    )
    outcome = "success" if info["success"] else "failure"
    print(f"wrote {info['path']}: {info['frames']} frames, {outcome} after {info['length']} steps")
    return 0
