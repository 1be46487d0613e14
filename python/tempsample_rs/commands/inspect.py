"""``tempsample inspect STORE``: what a store holds and how imbalanced its tasks are."""

from __future__ import annotations

import argparse
import json
import warnings
from typing import Any, Dict, List, Optional

import numpy as np

_STAT_KEYS = ("mean", "std", "min", "max")


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"  # pragma: no cover


def _stats_summary(stats: Optional[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
    """Per feature: count, the overall range, mean of means, mean of stds; per-element values
    for features of at most 8 elements."""
    if stats is None:
        return None
    out: Dict[str, Any] = {}
    for name, entry in stats["features"].items():
        arrays = {k: np.asarray(entry[k], dtype=np.float64).reshape(-1) for k in _STAT_KEYS}
        finite = all(np.isfinite(a).all() for a in arrays.values())
        row: Dict[str, Any] = {
            "count": int(entry["count"]),
            "elements": int(arrays["mean"].size),
            "finite": bool(finite),
            "min": float(np.nanmin(arrays["min"])) if arrays["min"].size else None,
            "max": float(np.nanmax(arrays["max"])) if arrays["max"].size else None,
            "mean_of_means": float(np.nanmean(arrays["mean"])) if arrays["mean"].size else None,
            "mean_of_stds": float(np.nanmean(arrays["std"])) if arrays["std"].size else None,
        }
        if arrays["mean"].size <= 8:
            row["per_element"] = {k: [float(v) for v in a] for k, a in arrays.items()}
        out[name] = row
    return {"features": out, "tasks_with_stats": len(stats["tasks"])}


def summarize(path: str) -> Dict[str, Any]:
    """The numbers ``inspect`` prints, as a JSON-able dict."""
    from tempsample_rs.store import Store

    store = Store.open(path)
    manifest = store.manifest
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices in nanmin & co.
        stats = _stats_summary(store.stats)
    lengths = store.episode_lengths
    tasks = store.episode_tasks
    frames = np.bincount(tasks, weights=lengths, minlength=store.num_tasks).astype(np.int64)
    episodes = np.bincount(tasks, minlength=store.num_tasks).astype(np.int64)
    total = max(int(frames.sum()), 1)
    rows: List[Dict[str, Any]] = []
    for i, (name, instruction) in enumerate(zip(store.task_names, store.task_instructions)):
        rows.append(
            {
                "task_index": i,
                "name": name,
                "instruction": instruction,
                "episodes": int(episodes[i]),
                "frames": int(frames[i]),
                "share": float(frames[i]) / total,
            }
        )
    imbalance = float(frames.max() / frames.min()) if len(frames) and frames.min() > 0 else None
    return {
        "path": str(store.path),
        "format": manifest["format"],
        "version": manifest["version"],
        "num_frames": store.num_frames,
        "num_episodes": store.num_episodes,
        "num_tasks": store.num_tasks,
        "num_shards": len(manifest["shards"]),
        "num_bytes": int(manifest["totals"]["num_bytes"]),
        "tasks": rows,
        "imbalance_ratio": imbalance,
        "features": {
            name: _feature_info(store, name, spec) for name, spec in store.features.items()
        },
        "shards": [
            {"file": s["file"], "num_frames": s["num_frames"], "num_bytes": s["num_bytes"]}
            for s in manifest["shards"]
        ],
        "stats": stats,
    }


def _feature_info(store: Any, name: str, spec: Dict[str, Any]) -> Dict[str, Any]:
    """A feature's declaration plus its decoded bytes per frame (``row_bytes``); image
    features also their stored (encoded) bytes per frame, on average over the store."""
    info = {**spec, "row_bytes": int(np.prod(spec["shape"], dtype=np.int64))}
    if spec["dtype"] != "image":
        info["row_bytes"] *= int(np.dtype(spec["dtype"]).itemsize)
        return info
    encoded = store._core.encoded_bytes(name)
    total, frames = encoded if encoded is not None else (0, 0)
    info["encoded_bytes"] = int(total)
    info["encoded_bytes_per_frame"] = float(total) / frames if frames else None
    return info


def _g(x: Optional[float]) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.4g}"


def _print_stats(stats: Optional[Dict[str, Any]]) -> None:
    if stats is None:
        print(
            "\nstatistics: none (a version-1 store or written with stats=False; "
            "tempsample_rs.stats.compute_stats computes them)"
        )
        return
    print(f"\nstatistics (overall; per task for {stats['tasks_with_stats']} tasks in stats.json)")
    feats = stats["features"]
    if not feats:
        return
    width = max(len(n) for n in feats)
    for name, f in feats.items():
        line = f"  {name:<{width}}  n={f['count']:,}"
        per = f.get("per_element")
        if per is not None:
            line += "  mean " + " ".join(_g(v) for v in per["mean"])
            line += "  std " + " ".join(_g(v) for v in per["std"])
            line += f"  range [{_g(f['min'])}, {_g(f['max'])}]"
        else:
            line += (
                f"  {f['elements']} elements: range [{_g(f['min'])}, {_g(f['max'])}], "
                f"mean of means {_g(f['mean_of_means'])}, mean std {_g(f['mean_of_stds'])}"
            )
        if not f["finite"]:
            line += "  (non-finite values)"
        print(line)


def _print(info: Dict[str, Any], all_shards: bool) -> None:
    print(f"store    {info['path']}  ({info['format']} v{info['version']})")
    print(
        f"frames   {info['num_frames']:,}   episodes {info['num_episodes']:,}   "
        f"tasks {info['num_tasks']}   shards {info['num_shards']}   "
        f"size {_bytes(info['num_bytes'])}"
    )
    print("\ntasks")
    width = max([4] + [len(t["name"]) for t in info["tasks"]])
    head = f"  {'idx':>4}  {'name':<{width}}  {'episodes':>9}  {'frames':>12}  {'share':>7}"
    print(f"{head}  instruction")
    for t in info["tasks"]:
        print(
            f"  {t['task_index']:>4}  {t['name']:<{width}}  {t['episodes']:>9,}  "
            f"{t['frames']:>12,}  "
            f"{100 * t['share']:>6.2f}%  {t['instruction'] or ''}"
        )
    ratio = info["imbalance_ratio"]
    print(f"imbalance (max/min frames per task): {'n/a' if ratio is None else f'{ratio:.2f}'}")
    print("\nfeatures")
    width = max(len(n) for n in info["features"])
    for name, f in info["features"].items():
        line = (
            f"  {name:<{width}}  {f['dtype']:<8} {str(f['shape']):<14} {f['row_bytes']:>8} B/frame"
        )
        if f["dtype"] == "image":
            per = f["encoded_bytes_per_frame"]
            line += f" decoded, {f['encoding']}: " + ("n/a" if per is None else f"{per:,.0f}")
            line += " B/frame stored"
            if per:
                line += f" ({f['row_bytes'] / per:.1f}x smaller)"
        print(line)
    print("\nshards")
    shards = info["shards"]
    shown = shards if all_shards or len(shards) <= 8 else shards[:4] + shards[-2:]
    for i, s in enumerate(shown):
        if not all_shards and len(shards) > 8 and i == 4:
            print(f"  ... {len(shards) - 6} more (--all-shards lists them)")
        print(f"  {s['file']}  {s['num_frames']:>10,} frames  {_bytes(s['num_bytes']):>10}")
    if shards:
        sizes = np.array([s["num_bytes"] for s in shards])
        print(
            f"  shard size min {_bytes(sizes.min())}, median {_bytes(float(np.median(sizes)))}, "
            f"max {_bytes(sizes.max())}"
        )
    _print_stats(info.get("stats"))


def run(args: argparse.Namespace) -> int:
    """Prints the summary of ``args.store``; returns the exit code."""
    info = summarize(args.store)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        _print(info, args.all_shards)
    return 0


def add_parser(subparsers: Any) -> None:
    """Registers ``inspect``."""
    p = subparsers.add_parser(
        "inspect",
        help="summarize a store: tasks, imbalance, features, shards, statistics",
        description="Summarize a trajectory store: tasks with episodes, frames and share, the "
        "imbalance ratio (max/min frames per task), features, shards and feature statistics.",
    )
    p.add_argument("store", help="store directory")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.add_argument("--all-shards", action="store_true", help="list every shard")
    p.set_defaults(func=run)
