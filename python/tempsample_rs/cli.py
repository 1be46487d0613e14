"""The ``tempsample`` command line.

Each subcommand lives in ``tempsample_rs.commands.<name>`` and exposes ``add_parser(subparsers)``
which registers itself and sets ``func``. Heavy imports (torch, mujoco) happen inside the
subcommand so ``tempsample --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional

# Order shown in --help.
COMMANDS = ["demo", "plan", "inspect", "verify", "bench", "ingest", "sim", "experiment", "remix"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tempsample",
        description="Temperature-scheduled multi-task sampling for robot-learning datasets.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"tempsample_rs.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"tempsample_rs.commands.{name}":
                continue  # subcommand not built yet
            raise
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
