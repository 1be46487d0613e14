"""``tempsample bench``: sampler speed vs numpy/torch baselines, in one process, as ratios."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from tempsample_rs import benchmark

    p = sub.add_parser(
        "bench",
        help="time the sampler against numpy/torch baselines on this machine",
        description=benchmark.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    benchmark.add_arguments(p)
    p.set_defaults(func=lambda args: benchmark.run(args))
