"""``tempsample plan``: per-task probabilities and expected epochs through training."""

from __future__ import annotations

import argparse

import numpy as np

from tempsample_rs._core import TaskMixture
from tempsample_rs.errors import InvalidArgumentError
from tempsample_rs.extras import require
from tempsample_rs.planning import format_plan, plan


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan",
        help="show what a temperature schedule does to each task over training",
        description="Per-task probabilities p_i(t) and expected epochs through training.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--sizes", help="comma-separated task sizes, e.g. 3000,50,50")
    src.add_argument("--store", help="a tempsample store: sizes are its per-task frames")
    p.add_argument("--names", help="comma-separated task names (default task0, task1, ...)")
    p.add_argument(
        "--schedule",
        default="cosine:1:5",
        help="temperature schedule KIND:START:END or constant:TAU (default cosine:1:5)",
    )
    p.add_argument(
        "--policy",
        default="temperature",
        choices=["temperature", "proportional", "uniform", "unimax"],
        help="mixture policy (default temperature)",
    )
    p.add_argument("--unit", default="frames", choices=["frames", "episodes"])
    p.add_argument("--steps", type=int, default=10_000, help="training steps (default 10000)")
    p.add_argument("--batch-size", type=int, default=256, help="global batch (default 256)")
    p.add_argument("--max-epochs", type=float, default=4.0, help="UniMax epoch cap")
    p.add_argument("--plot", help="write a PNG of p_i(t) and epochs_i(t) here")
    p.add_argument(
        "--realised",
        action="store_true",
        help="also run the sampler and report target vs realised shares in three windows",
    )
    p.add_argument("--seed", type=int, default=0, help="sampler seed for --realised")
    p.add_argument(
        "--locality",
        type=int,
        metavar="K",
        help="with --store: the cache a ShardLocal(window=K) order needs (working set)",
    )
    p.add_argument("--block-frames", type=int, help="with --locality: ShardLocal's block_frames")
    p.set_defaults(func=run)


def parse_sizes(text: str) -> np.ndarray:
    try:
        return np.array([float(x) for x in text.split(",") if x.strip()], dtype=np.float64)
    except ValueError as exc:
        raise InvalidArgumentError(f"--sizes {text!r}: {exc}; expected e.g. 3000,50,50") from exc


def make_mixture(policy: str, sizes, schedule: str, budget: float, max_epochs: float):
    if policy == "temperature":
        return TaskMixture.temperature(sizes, schedule)
    if policy == "proportional":
        return TaskMixture.proportional(sizes)
    if policy == "uniform":
        return TaskMixture.uniform(sizes)
    return TaskMixture.unimax(sizes, budget, max_epochs)


def run(args: argparse.Namespace) -> int:
    if args.store:
        from tempsample_rs.mixtures import task_sizes
        from tempsample_rs.store import Store

        store = Store.open(args.store)
        sizes = task_sizes(
            store.episode_lengths, store.episode_tasks, args.unit, store.num_tasks
        ).astype(np.float64)
        names = list(store.task_names)
        table = (store.episode_lengths, store.episode_tasks)
    else:
        sizes = parse_sizes(args.sizes)
        names = args.names.split(",") if args.names else [f"task{i}" for i in range(len(sizes))]
        # One episode per task: enough for task-level numbers.
        table = (np.maximum(sizes, 1).astype(np.int64), np.arange(len(sizes)))
    if len(names) != len(sizes):
        raise InvalidArgumentError(f"--names has {len(names)} entries, --sizes {len(sizes)}")
    if args.steps <= 0 or args.batch_size <= 0:
        raise InvalidArgumentError("--steps and --batch-size must be > 0")
    total = args.steps * args.batch_size
    mixture = make_mixture(args.policy, sizes, args.schedule, total, args.max_epochs)
    result = plan(sizes, mixture, total)
    sched = f", schedule {args.schedule}" if args.policy == "temperature" else ""
    print(f"policy {args.policy}{sched}; {args.steps} steps x batch {args.batch_size} = {total}")
    print("p@t: task probability at progress t; ep@t: expected epochs of the task by t\n")
    print(format_plan(result, names, sizes))
    if args.realised:
        from tempsample_rs._core import IndexSampler
        from tempsample_rs.reporting import format_report, sampling_report

        sampler = IndexSampler(table[0], table[1], mixture, total, seed=args.seed)
        for lo, hi in [(0.0, 0.1), (0.45, 0.55), (0.9, 1.0)]:
            window = (
                int(lo * args.steps) * args.batch_size,
                int(hi * args.steps) * args.batch_size,
            )
            print("\n" + format_report(sampling_report(sampler, *window, names)))
    if args.locality is not None:
        if not args.store:
            raise InvalidArgumentError("--locality needs --store (its shard layout)")
        print("\n" + working_set_report(store, mixture, total, args.locality, args.block_frames))
    if args.plot:
        write_plot(args.plot, sizes, names, mixture, total)
        print(f"\nplot written to {args.plot}")
    return 0


def working_set_report(store, mixture, total: int, window: int, block_frames) -> str:
    """Per task: shards and blocks it spans, and the cache its windows need (the window being
    read plus the next, which prefetch fetches)."""
    from tempsample_rs._core import IndexSampler, ShardLocal

    locality = ShardLocal(window, block_frames, shard_starts=store.shard_frame_starts)
    sampler = IndexSampler(
        store.episode_lengths,
        store.episode_tasks,
        mixture,
        total,
        num_tasks=store.num_tasks,
        locality=locality,
    )
    per_task = sampler.task_working_set_bytes(store)
    store_bytes = sum(store.shard_bytes)
    need = sampler.working_set_bytes(store)
    lines = [
        f"locality: ShardLocal(window={window}, block_frames={block_frames}) over "
        f"{len(store.shard_bytes)} shards ({_human(store_bytes)})",
        f"{'task':>20}  {'shards':>6}  {'needed':>10}",
    ]
    for t, name in enumerate(store.task_names):
        shards = len(np.unique(store.episode_shards[store.episode_tasks == t]))
        lines.append(f"{name:>20}  {shards:>6}  {_human(int(per_task[t])):>10}")
    lines.append(
        f"working set (sampler.working_set_bytes): {need} bytes = {_human(need)}, "
        f"{need / max(store_bytes, 1):.1%} of the store; give the cache at least this "
        "(cache_bytes)"
    )
    return "\n".join(lines)


def _human(n: int) -> str:
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def write_plot(path: str, sizes, names, mixture, total: int) -> None:
    matplotlib = require("matplotlib", "plotting")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.linspace(0, 1, 101)
    result = plan(sizes, mixture, total, points=grid)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for i, name in enumerate(names):
        ax1.plot(grid, result["probabilities"][:, i], label=name)
        ax2.plot(grid, result["epochs"][:, i], label=name)
    ax1.set(xlabel="training progress", ylabel="task probability", title="p_i(t)")
    ax2.set(xlabel="training progress", ylabel="epochs", title="expected epochs", yscale="log")
    ax1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
