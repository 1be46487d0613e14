"""``tempsample ingest FORMAT ...``: convert robot logs and datasets into a store.

Each format lives in ``tempsample_rs.ingest.<format>`` and exposes ``add_parser(subparsers)``;
formats whose module (or its optional dependency) is missing are left out of ``--help``.
"""

from __future__ import annotations

import argparse

from tempsample_rs.commands import optional_modules

FORMATS = ["mcap", "lerobot", "rlds"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ingest",
        help="convert MCAP logs, LeRobot or RLDS datasets into a store",
        description="Convert robot logs and datasets into a tempsample store.",
    )
    formats = p.add_subparsers(dest="format", metavar="FORMAT")
    for module in optional_modules("tempsample_rs.ingest", FORMATS):
        module.add_parser(formats)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
