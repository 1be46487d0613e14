"""``tempsample verify STORE``: full integrity check; exit 0 only when everything matches."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def run(args: argparse.Namespace) -> int:
    """Verifies ``args.store``; prints a report; returns 0 if intact, 1 otherwise."""
    from tempsample_rs.errors import TempsampleError
    from tempsample_rs.store import Store, verify

    problems = verify(args.store)
    summary = None
    decoded = None
    if args.decode:
        try:
            store = Store.open(args.store)
        except TempsampleError:
            pass  # verify has reported why it does not open
        else:
            decoded, bad = store._core.decode_check()
            problems.extend(bad)
    if not problems:
        store = Store.open(args.store)
        summary = (
            f"{store.num_episodes:,} episodes, {store.num_frames:,} frames, "
            f"{len(store.manifest['shards'])} shards"
        )
        if decoded is not None:
            summary += f", {decoded:,} image frames decoded"
    if args.json:
        report = {"store": args.store, "ok": not problems, "problems": problems}
        if decoded is not None:
            report["image_frames_decoded"] = decoded
        print(json.dumps(report, indent=2))
    elif problems:
        print(f"FAILED: {args.store}: {len(problems)} problem(s)", file=sys.stderr)
        for p in problems:
            print(f"  - {p}", file=sys.stderr)
    else:
        what = "every size, header, table entry and checksum matches"
        if decoded is not None:
            what += " and every image decodes"
        print(f"OK: {args.store}: {summary}; {what}")
    return 0 if not problems else 1


def add_parser(subparsers: Any) -> None:
    """Registers ``verify``."""
    p = subparsers.add_parser(
        "verify",
        help="check every checksum, shape and table entry of a store",
        description="Check a store completely: manifest, episode table, every shard's size and "
        "safetensors header, and the xxh3-64 checksum of every file. Exit status 0 only if all "
        "of it matches. With --decode also decode every image of every image feature and "
        "report the frames that fail (corrupt, truncated, or not the declared size).",
    )
    p.add_argument("store", help="store directory")
    p.add_argument(
        "--decode",
        action="store_true",
        help="also decode every stored image (all threads) and report bad frames",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)
