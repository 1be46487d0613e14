"""``tempsample experiment``: the paper's experiments, one sub-subcommand each.

``tempsample experiment parity`` runs the sparse-parity comparison (or, with ``--ablation``, the
schedule ablation) and writes its section of ``<out>/parity.md`` plus the PNGs. Other experiments
register themselves: if ``tempsample_rs.experiments.<name>`` exists and defines
``add_parser(subparsers)``, it is called with this command's sub-subparsers (the Panda experiment
plugs in this way).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from typing import Any, List

from tempsample_rs.commands import optional_modules

__all__ = ["add_parser", "run", "add_parity_config_args", "config_from_args"]

# Experiments that live in other modules and register their own sub-subcommand when present.
_PLUGGABLE = ["panda"]


def add_parity_config_args(p: argparse.ArgumentParser) -> None:
    """Flags of :class:`~tempsample_rs.experiments.parity.ParityConfig` (shared with ``remix``)."""
    g = p.add_argument_group("sparse parity setup (defaults: paper, steps/batch scaled to a CPU)")
    g.add_argument("--steps", type=int, default=10_000, help="steps per run (paper 250000)")
    g.add_argument("--batch-size", type=int, default=1000, help="samples per step (paper 10000)")
    g.add_argument("--eval-every", type=int, default=100, help="steps between test evaluations")
    g.add_argument("--num-tasks", type=int, default=10)
    g.add_argument("--n-bits", type=int, default=50)
    g.add_argument("--k", type=int, default=3, help="bits per task's parity")
    g.add_argument("--zipf-alpha", type=float, default=1.5)
    g.add_argument("--hidden", type=int, default=100)
    g.add_argument("--test-per-task", type=int, default=1000)
    g.add_argument(
        "--pool-size",
        type=int,
        default=None,
        help="training pool items over all tasks (default: steps * batch size)",
    )
    g.add_argument("--replacement", action="store_true", help="draw pool items with replacement")
    g.add_argument("--remix-eta", type=float, default=0.2, help="ReMix weight step size")
    g.add_argument(
        "--remix-smoothing", type=float, default=0.05, help="ReMix smoothing toward alpha0"
    )
    g.add_argument("--threads", type=int, default=1, help="torch CPU threads")


def config_from_args(args: argparse.Namespace) -> Any:
    from tempsample_rs.experiments.parity import ParityConfig

    return ParityConfig(
        num_tasks=args.num_tasks,
        n_bits=args.n_bits,
        k=args.k,
        zipf_alpha=args.zipf_alpha,
        pool_size=args.pool_size,
        hidden=args.hidden,
        steps=args.steps,
        batch_size=args.batch_size,
        eval_every=args.eval_every,
        test_per_task=args.test_per_task,
        replacement=args.replacement,
        remix_eta=args.remix_eta,
        remix_smoothing=args.remix_smoothing,
    )


def _config_flags(args: argparse.Namespace) -> List[str]:
    # Every setup flag spelled out, so the command on the results page reproduces it exactly.
    out = [
        f"--steps {args.steps}",
        f"--batch-size {args.batch_size}",
        f"--eval-every {args.eval_every}",
    ]
    defaults = {
        "num_tasks": 10, "n_bits": 50, "k": 3, "zipf_alpha": 1.5, "hidden": 100,
        "test_per_task": 1000, "pool_size": None, "remix_eta": 0.2, "remix_smoothing": 0.05,
    }  # fmt: skip
    for name, default in defaults.items():
        value = getattr(args, name)
        if value != default:
            out.append(f"--{name.replace('_', '-')} {value}")
    if args.replacement:
        out.append("--replacement")
    return out


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="run a paper experiment (sparse parity; more when installed)",
        description=__doc__.split("\n\n")[0],
    )
    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    _add_parity(sub)
    for module in optional_modules("tempsample_rs.experiments", _PLUGGABLE):
        if hasattr(module, "add_parser"):
            module.add_parser(sub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _add_parity(sub: Any) -> None:
    from tempsample_rs.experiments import parity as _p  # light: torch is imported when training

    q = sub.add_parser(
        "parity",
        help="multi-task sparse parity: samplers compared (or --ablation: schedules)",
        description="Sparse parity (paper Appendix A): train every sampler on every seed, then "
        "write per-task curves (PNG) and tables to <out>/parity.md.",
    )
    q.add_argument(
        "--samplers",
        nargs="+",
        default=None,
        help=f"samplers (default {' '.join(_p.MAIN_SAMPLERS)}; with --ablation "
        f"{' '.join(_p.ABLATION_SAMPLERS)}); also temp:<schedule>, e.g. temp:cosine:1:3",
    )
    q.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    q.add_argument(
        "--ablation",
        action="store_true",
        help="run the schedule ablation (cosine/exponential/linear x warming/decay, 1 <-> 5) and "
        "write its section of the page instead of the sampler comparison",
    )
    q.add_argument("--out", default="docs/results", help="folder of parity.md and the PNGs")
    q.add_argument(
        "--cache-dir",
        default="runs/parity",
        help="finished runs are kept here and reused by later invocations with the same setup "
        "('' to disable)",
    )
    q.add_argument("--quiet", action="store_true", help="no per-run progress lines")
    add_parity_config_args(q)
    q.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from tempsample_rs.experiments import parity

    t0 = time.perf_counter()
    torch.set_num_threads(max(1, args.threads))
    config = config_from_args(args)
    section = "ablation" if args.ablation else "main"
    samplers = args.samplers or (
        parity.ABLATION_SAMPLERS if args.ablation else parity.MAIN_SAMPLERS
    )
    ones = [1] * config.num_tasks
    for s in samplers:  # fail on a bad name before hours of training, not after
        parity.build_mixture(s, ones, ones)

    def log(msg: str) -> None:
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", flush=True)

    results = parity.run_experiment(
        config,
        samplers,
        args.seeds,
        cache_dir=args.cache_dir or None,
        weights_dir=args.cache_dir or None,
        log=log,
    )
    flags = _config_flags(args)
    flags.append("--seeds " + " ".join(str(s) for s in args.seeds))
    if args.samplers:
        flags.append("--samplers " + " ".join(shlex.quote(s) for s in args.samplers))
    if args.ablation:
        flags.append("--ablation")
    flags.append(f"--out {shlex.quote(args.out)}")
    command = "tempsample experiment parity " + " ".join(flags)
    raw = os.path.join(args.cache_dir, f"{section}_runs.json") if args.cache_dir else None
    page = parity.write_results(
        results, config, args.seeds, args.out, section, command, time.perf_counter() - t0, raw
    )
    print(f"wrote {page} ({section}) in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
