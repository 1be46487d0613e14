"""The ``tempsample`` command line.

Each subcommand lives in ``tempsample_rs.commands.<name>`` and exposes ``add_parser(subparsers)``
which registers itself and sets ``func``. Heavy imports (torch, mujoco) happen inside the
subcommand so ``tempsample --help`` stays fast.
"""

from __future__ import annotations

import argparse
import re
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
    "reshard",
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


# A Python keyword argument named in an error message: ``overwrite=True``,
# ``features='common'``.
_KEYWORD_HINT = re.compile(r"\b([a-z][a-z0-9_]*)=(True|'[^']*'|\"[^\"]*\")")


def cli_wording(message: str, args: argparse.Namespace) -> str:
    """An error message as a command-line user needs it: the library's messages name Python
    keywords (``pass overwrite=True``); the flag of this command is ``--overwrite``. A keyword
    this command has no flag for is marked as the Python API's."""
    options = vars(args)

    def flag(m: re.Match[str]) -> str:
        name, value = m.group(1), m.group(2)
        if name not in options:
            if value != "True":  # e.g. a value quoted in the message, not a hint
                return m.group(0)
            return f"{m.group(0)} (Python API; this command has no --{name.replace('_', '-')})"
        option = "--" + name.replace("_", "-")
        return option if value == "True" else f"{option} {value[1:-1]}"

    return _KEYWORD_HINT.sub(flag, message)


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
        print(f"tempsample {args.command}: error: {cli_wording(str(exc), args)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
