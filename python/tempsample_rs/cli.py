"""The ``tempsample`` command line.

Each subcommand lives in ``tempsample_rs.commands.<name>`` and exposes ``add_parser(subparsers)``
which registers itself and sets ``func``. Heavy imports (torch, mujoco) happen inside the
subcommand so ``tempsample --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from tempsample_rs.commands import optional_modules

# Order shown in --help.
COMMANDS = [
    "demo",
    "plan",
    "inspect",
    "verify",
    "bench",
    "ingest",
    "assemble",
    "sim",
    "experiment",
    "remix",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tempsample",
        description="Temperature-scheduled multi-task sampling for robot-learning datasets.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in optional_modules("tempsample_rs.commands", COMMANDS):
        module.add_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    from tempsample_rs.errors import TempsampleError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except TempsampleError as exc:
        print(f"tempsample {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
