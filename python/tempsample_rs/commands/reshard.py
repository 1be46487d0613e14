"""``tempsample reshard``: rewrite a store with each task's episodes contiguous."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reshard",
        help="rewrite a store with each task's episodes in as few shards as possible",
        description=(
            "Writes the same episodes, features and values into a new store, grouped by task, "
            "so that shard-local sampling (ShardLocal) reads few shards per task. The new store "
            "keeps the old episode_index of each episode in old_episodes.npy."
        ),
    )
    p.add_argument("store", help="the store to read (a path or a URL)")
    p.add_argument("--out", required=True, help="directory of the new store")
    p.add_argument("--group-by", default="task", choices=["task"], help="grouping (task)")
    p.add_argument(
        "--shard-mib",
        type=float,
        help="target shard size in MiB (default: the old store's largest shard)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a store at --out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tempsample_rs.errors import InvalidArgumentError
    from tempsample_rs.reshard import _describe, reshard
    from tempsample_rs.store import Store

    if args.shard_mib is not None and not args.shard_mib > 0:
        raise InvalidArgumentError(f"--shard-mib {args.shard_mib}: expected a size > 0")
    old = Store.open(args.store)
    shard_bytes = None if args.shard_mib is None else max(1, int(args.shard_mib * (1 << 20)))
    new = reshard(
        old, args.out, group_by=args.group_by, shard_bytes=shard_bytes, overwrite=args.overwrite
    )
    print(f"old: {_describe(old)}")
    print(f"new: {_describe(new)}")
    print(f"wrote {new.path} (old episode ids in old_episodes.npy)")
    return 0
