"""Rewrite a store with each task's episodes contiguous (``tempsample reshard``).

Shard-local sampling (:class:`~tempsample_rs.ShardLocal`) reads each task ``window`` blocks at a
time, a block being the task's frames in one shard. When a task's episodes are spread over many
shards (a store written in collection order, with tasks interleaved), its blocks are small and
every window still touches many shards. :func:`reshard` writes the same episodes, features and
values into a new store, ordered by task (then by their old episode index), so each task fills
as few shards as its bytes need.

The new store is an ordinary store. Next to its manifest it gets ``reshard.json`` (what it was
made from) and ``old_episodes.npy`` (int64 ``[num_episodes]``: the old ``episode_index`` of each
new episode); :func:`old_episode_index` reads it. Statistics are recomputed by the writer over
the same frames (equal up to float rounding of the summation order). The ``sources.json`` /
``source_episodes.npy`` sidecars of an ingested store are carried over, the latter reordered.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from tempsample_rs.errors import InvalidArgumentError, StoreCorruptError
from tempsample_rs.store import Store, StoreWriter

__all__ = ["OLD_EPISODES_FILE", "RESHARD_FILE", "old_episode_index", "reshard"]

#: Sidecar: int64 ``[num_episodes]``, the old ``episode_index`` of each new episode.
OLD_EPISODES_FILE = "old_episodes.npy"
#: Sidecar: what the store was resharded from.
RESHARD_FILE = "reshard.json"
_FORMAT = "tempsample-reshard"
_VERSION = 1

PathLike = Union[str, "os.PathLike[str]"]


def reshard(
    store: Union[Store, PathLike],
    out: PathLike,
    *,
    group_by: str = "task",
    shard_bytes: Optional[int] = None,
    overwrite: bool = False,
    fsync: bool = True,
) -> Store:
    """Writes ``store``'s episodes to a new store at ``out``, grouped by ``group_by`` (only
    ``"task"``), in shards of about ``shard_bytes`` (default: the old store's largest shard).
    Returns the new store, opened."""
    if group_by != "task":
        raise InvalidArgumentError(f"group_by = {group_by!r}; only 'task' is supported")
    old = store if isinstance(store, Store) else Store.open(store)
    if shard_bytes is None:
        shard_bytes = max(old.shard_bytes, default=1)
    lengths, tasks, starts = old.episode_lengths, old.episode_tasks, old.episode_starts
    # Stable: within a task the old order is kept. Tasks then get their old indices back,
    # since the writer numbers tasks in order of first appearance.
    order = np.argsort(tasks, kind="stable")
    names, instructions = old.task_names, old.task_instructions
    # The manifest's schema, with any ``names`` entries.
    features = old.manifest["features"]
    if overwrite and (Path(out) / "manifest.json").exists():
        # The writer replaces only store files; these sidecars are ours to remove.
        from tempsample_rs.ingest.combine import SOURCE_EPISODES_FILE, SOURCES_FILE

        for name in (RESHARD_FILE, OLD_EPISODES_FILE, SOURCES_FILE, SOURCE_EPISODES_FILE):
            (Path(out) / name).unlink(missing_ok=True)
    with StoreWriter(
        out,
        features=features,
        shard_bytes=int(shard_bytes),
        allow_nan=True,  # the values were accepted once; copy them as they are
        overwrite=overwrite,
        fsync=fsync,
    ) as writer:
        for e in order.tolist():
            ids = np.arange(starts[e], starts[e] + lengths[e], dtype=np.int64)
            frames = old.gather(ids, features=list(features), threads=1)
            writer.add_episode(
                names[tasks[e]],
                {name: frames[name] for name in features},
                instruction=instructions[tasks[e]],
            )
    out = Path(out)
    _write_atomic(out / OLD_EPISODES_FILE, _npy_bytes(order.astype(np.int64)), fsync)
    meta = {
        "format": _FORMAT,
        "version": _VERSION,
        "group_by": group_by,
        "source": str(old.url or old.path),
        "source_manifest_shards": len(old.shard_bytes),
        "shard_bytes": int(shard_bytes),
    }
    _carry_sources(old, out, order, fsync)
    _write_atomic(out / RESHARD_FILE, json.dumps(meta, indent=2).encode(), fsync)
    return Store.open(out)


def old_episode_index(store: Union[Store, PathLike]) -> Optional[np.ndarray]:
    """The old ``episode_index`` of each episode of a resharded store (int64
    ``[num_episodes]``), or ``None`` for a store not written by :func:`reshard`."""
    st = store if isinstance(store, Store) else Store.open(store)
    path = Path(st.path) / OLD_EPISODES_FILE
    if not path.exists():
        return None
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise StoreCorruptError(f"{path}: cannot read the episode mapping: {exc}") from None
    if arr.dtype != np.int64 or arr.shape != (st.num_episodes,):
        raise StoreCorruptError(
            f"{path}: expected int64 [{st.num_episodes}], got {arr.dtype} {list(arr.shape)}"
        )
    return arr


def _carry_sources(old: Store, out: Path, order: np.ndarray, fsync: bool) -> None:
    from tempsample_rs.ingest.combine import SOURCE_EPISODES_FILE, SOURCES_FILE

    sources = Path(old.path) / SOURCES_FILE
    if sources.exists():
        meta = json.loads(sources.read_text())
        # Per-source episode and frame ranges no longer hold: the episodes moved.
        for row in meta.get("sources", []):
            for key in ("episodes", "frames"):
                row.pop(key, None)
        _write_atomic(out / SOURCES_FILE, json.dumps(meta, indent=2).encode(), fsync)
    rows = Path(old.path) / SOURCE_EPISODES_FILE
    if rows.exists():
        arr = np.load(rows, allow_pickle=False)
        _write_atomic(out / SOURCE_EPISODES_FILE, _npy_bytes(arr[order]), fsync)


def _npy_bytes(arr: np.ndarray) -> bytes:
    import io

    f = io.BytesIO()
    np.save(f, arr, allow_pickle=False)
    return f.getvalue()


def _write_atomic(path: Path, data: bytes, fsync: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)


def _describe(store: Any) -> str:
    per_task = [
        len(np.unique(store.episode_shards[store.episode_tasks == t]))
        for t in range(store.num_tasks)
    ]
    return (
        f"{store.num_episodes} episodes, {store.num_frames} frames, {len(store.shard_bytes)} "
        f"shards; shards per task: {per_task}"
    )
