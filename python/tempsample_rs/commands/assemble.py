"""``tempsample assemble [NAME=]PART... --out STORE``: one store from several, shards linked."""

from __future__ import annotations

import argparse
import json
import os
from typing import Any, List, Optional


def run(args: argparse.Namespace) -> int:
    """Assembles ``args.parts`` into ``args.out``; prints the report; returns 0."""
    from tempsample_rs.assemble import assemble_stores
    from tempsample_rs.errors import InvalidArgumentError

    if (args.parts_dir is None) == (not args.parts):
        raise InvalidArgumentError("give either PART... or --parts-dir DIR, not both or neither")
    if args.parts_dir is not None:
        from tempsample_rs.ingest.parts import assemble_parts

        report = assemble_parts(
            args.parts_dir,
            args.out,
            overwrite=args.overwrite,
            fsync=not args.no_fsync,
            progress=not args.no_progress,
        )
        print(report.summary())
        return 0
    paths: List[str] = []
    names: List[Optional[str]] = []
    for spec in args.parts:
        name, sep, path = spec.partition("=")
        if sep and name and "/" not in name and not os.path.exists(spec):
            paths.append(path)
            names.append(name)
        else:
            paths.append(spec)
            names.append(None)
    report = assemble_stores(
        paths,
        args.out,
        features=args.features,
        names=names if any(n is not None for n in names) else None,
        link=args.link,
        overwrite=args.overwrite,
        fsync=not args.no_fsync,
        progress=not args.no_progress,
    )
    if args.json:
        doc = {k: v for k, v in vars(report).items() if k != "path"}
        print(json.dumps({"path": str(report.path), **doc}, indent=2))
    else:
        print(report.summary())
    return 0


def add_parser(subparsers: Any) -> None:
    """Registers ``assemble``."""
    p = subparsers.add_parser(
        "assemble",
        help="join several stores (parts of an ingest, or datasets) into one, without copying",
        description="Write one store holding the episodes of every PART in order. Shards are "
        "hard-linked (copied, with a progress bar, only across filesystems); tasks are merged "
        "by name; statistics and the sources.json / source_episodes.npy sidecars are merged. "
        "Nothing at --out opens until the manifest is written; the parts are never modified.",
    )
    p.add_argument(
        "parts",
        nargs="*",
        metavar="[NAME=]PART",
        help="store directories, in order; NAME= namespaces the tasks of a part without "
        "sources.json as '<NAME>/<task>'",
    )
    p.add_argument("--out", required=True, help="store directory to create")
    p.add_argument(
        "--parts-dir",
        default=None,
        help="instead of PART...: every part of a sliced ingest (tempsample ingest ... --slice "
        "I/N), in unit order, once all slices are done",
    )
    p.add_argument(
        "--features",
        default="all",
        help="'all' (default: the parts must have the same features), 'common' (the features "
        "every part has alike; parts that lose one are rewritten) or a comma list",
    )
    p.add_argument(
        "--link",
        choices=["auto", "hardlink", "copy"],
        default="auto",
        help="auto (default): hard links, copies across filesystems; hardlink: never copy; "
        "copy: always copy",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a store at --out")
    p.add_argument("--no-fsync", action="store_true", help="skip fsync (scratch data only)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)
