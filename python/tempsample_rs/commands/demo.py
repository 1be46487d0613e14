"""``tempsample demo``: the whole pipeline on the simulated Franka Panda, in a few minutes, offline.

Scripted experts record an imbalanced set of MCAP demos on the placing suite (many for two
high-resource placing tasks, few for two low-resource ones, plus a few held-out demos per task)
-> ``ingest mcap`` builds the stores -> two BC policies are trained through
``TemperatureSampledDataset`` with the same budget, one sampling frames at random (tau = 1), one
with the paper's cosine warming schedule (tau 1 -> 5), with the held-out BC loss per task on the
way -> both are rolled out in the sim -> the per-task success table. A reduced version of
``tempsample experiment panda`` (fewer demos, steps and episodes, one seed: it shows the pipeline,
it cannot compare samplers); everything goes under ``--out`` (default ``runs/demo``), nothing is
downloaded. Re-running reuses what is there (``--fresh`` starts over).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time

__all__ = ["add_parser", "run"]


def _defaults():
    from tempsample_rs.experiments.panda import PandaConfig

    # Sized for a few minutes on a 2-core machine: 50 / 5 demos keeps the 10:1 imbalance at a
    # quarter of the full experiment's recording; one curve point, 3 held-out demos per task.
    return PandaConfig(
        demos_high=50,
        demos_low=5,
        samplers=("random", "cosine_warm"),
        seeds=(0,),
        episodes=10,
        curve_points=(0.5,),
        curve_episodes=5,
        val_demos=3,
        steps=3000,
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    from tempsample_rs.experiments.panda import add_config_args

    p = sub.add_parser(
        "demo",
        help="the whole pipeline on the simulated Panda in minutes (no downloads)",
        description=__doc__.split("\n\n")[0],
    )
    add_config_args(p, _defaults())
    p.add_argument("--out", default="runs/demo", help="work dir (default runs/demo)")
    p.add_argument("--fresh", action="store_true", help="delete --out first")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tempsample_rs.experiments.panda import (
        command_line,
        config_from_args,
        format_table,
        run_panda_experiment,
        summarize,
        write_results,
    )

    t0 = time.perf_counter()
    config = config_from_args(args, _defaults())
    if args.fresh:
        shutil.rmtree(args.out, ignore_errors=True)
    counts = config.demo_counts()
    print(
        "tempsample demo: imbalanced multi-task BC on the MuJoCo Franka Panda\n"
        f"  demos: {', '.join(f'{t}={n}' for t, n in counts.items())}\n"
        f"  samplers: {', '.join(config.samplers)}; {config.steps} steps x batch "
        f"{config.batch_size}; seeds {', '.join(map(str, config.seeds))}; {config.episodes} "
        f"evaluation episodes per task\n  work dir: {args.out}",
        flush=True,
    )
    import torch

    torch.set_num_threads(1)
    results = run_panda_experiment(config, args.out, workers=args.workers, progress=not args.quiet)
    wall = time.perf_counter() - t0
    extra = [] if args.out == "runs/demo" else ["--out", args.out]
    command = command_line("tempsample demo", config, _defaults(), extra)
    page = write_results(
        results,
        args.out,
        command,
        wall,
        name="results",
        title="tempsample demo: random vs cosine-warming sampling on the Panda (reduced scale)",
        note="A reduced-scale run of the pipeline (few demos, steps and episodes) that rests on "
        "one seed: it cannot show whether one sampler is better. The comparison with paired "
        "seeds is `tempsample experiment panda` (docs/results/panda.md).",
    )
    print("\nsuccess rate (%) per task, [Wilson 95% interval]:\n")
    print(format_table(results, markdown=False))
    summary = summarize(results)
    for s, e in summary.items():
        parts = [f"{g}-resource {_rate(e[g])}" for g in ("high", "low") if e[g] is not None]
        print(f"  {s}: " + ", ".join(parts))
    print(
        "\nThis rests on one training seed: the intervals cover evaluation episodes, not the\n"
        "spread between seeds, so a gap between the two samplers here is not evidence that one\n"
        "is better. tempsample experiment panda compares them over paired seeds."
    )
    print(f"\nwrote {page} (and results.png) in {wall:.0f} s", file=sys.stderr)
    return 0


def _rate(cell) -> str:
    s, n, lo, hi = cell
    return f"{100 * s / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
