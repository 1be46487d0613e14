"""One store from several stores, without rewriting their shard bytes.

:func:`assemble_stores` joins the parts of a parallel ingest (``tempsample ingest ...
--workers N``, ``examples/ingest_ray.py``) or whole datasets ingested separately into a new
store (``docs/import.md``):

- **Shards** are hard-linked into the new store (same filesystem: no byte is copied, and the
  parts stay intact); across filesystems they are copied, with a progress bar, and each copy's
  xxh3-64 is checked against the part's manifest. Shard ``k`` of part ``p`` becomes shard
  ``sum(shards of parts before p) + k``. (A linked shard's safetensors ``__metadata__`` still
  says its number in the part; readers do not use it.)
- **Episodes** keep their order: every episode of part 0, then of part 1, ... The episode
  table is the parts' tables with task and shard numbers renumbered.
- **Tasks** are merged by name, numbered in order of first appearance (as the writer numbers
  them), each with its first non-null instruction. Tasks written by
  :func:`~tempsample_rs.ingest.combine.ingest_sources` are already namespaced by dataset
  (``bridge/put carrot in pot``); ``names=`` namespaces the tasks of parts without such a
  sidecar.
- **Statistics** (``stats.json``) are merged from the parts' moments: counts add, min/max are
  the element-wise min/max, and mean and std are combined with Chan et al.'s pairwise formula
  (``M2 = std^2 count`` per part). This is exact up to float64 rounding: an assembled store's
  mean/std agree with a single writer's to about 1e-15 relative, not bit for bit, because the
  writer merges episode by episode and assemble part by part. The statistics hold no quantiles
  (no store statistic is a quantile); keys of a part's statistics other than count, mean, std,
  min and max are not merged and are named in :attr:`AssembleReport.notes`.
- **Sidecars** (``sources.json``, ``source_episodes.npy``) are merged: source rows get the new
  episode/frame ranges, parts that are units of one source (``unit`` in their row) are joined
  back into one source row, and ``source_episodes`` is renumbered.

Crash safety is the writer's: the directory holds no ``manifest.json`` until everything else
is written and fsynced, so a killed assemble leaves nothing that opens, and the parts are never
modified (links and copies only read them). A rerun with ``overwrite=True`` replaces the
leftovers.

Remote parts (URLs) are refused: a manifest cannot reference shards outside its directory
(``docs/remote.md``).
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import sys
import types
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from tempsample_rs import _core
from tempsample_rs.errors import (
    IngestError,
    InvalidArgumentError,
    SchemaError,
    StoreCorruptError,
    StoreError,
    StoreExistsError,
)

__all__ = ["LINK_MODES", "AssembleReport", "assemble_stores"]

#: ``link=`` values: ``"auto"`` hard-links and copies only across filesystems.
LINK_MODES = ("auto", "hardlink", "copy")

PathLike = Union[str, "os.PathLike[str]"]

_MANIFEST = "manifest.json"
_EPISODES = "episodes.bin"
_STATS = "stats.json"
_LOCK = ".tempsample-writer.lock"
_SHARDS = "shards"
_TABLE_MAGIC = b"TSEPISOD"  # episodes.bin: this header, then _TABLE_DTYPE rows
_TABLE_DTYPE = np.dtype([("task", "<u4"), ("shard", "<u4"), ("offset", "<u8"), ("length", "<u8")])
_MOMENT_KEYS = ("count", "mean", "std", "min", "max")
_COPY_CHUNK = 8 << 20


@dataclasses.dataclass
class AssembleReport:
    """What :func:`assemble_stores` wrote.

    Attributes:
        path: The new store.
        num_parts: Parts given.
        num_episodes, num_frames, num_tasks, num_shards: Totals of the new store.
        linked_shards: Shards hard-linked from a part.
        copied_shards: Shards copied (across filesystems, ``link="copy"``, or rewritten to
            drop features).
        copied_bytes: Bytes those copies wrote.
        features: The new store's schema.
        dropped_features: Per part (by position), features left out (``features="common"``
            or a list).
        notes: What was not carried over (statistics keys that do not merge, parts without
            statistics).
    """

    path: Path
    num_parts: int
    num_episodes: int
    num_frames: int
    num_tasks: int
    num_shards: int
    linked_shards: int
    copied_shards: int
    copied_bytes: int
    features: Dict[str, Dict[str, Any]]
    dropped_features: Dict[int, List[str]]
    notes: List[str]

    def summary(self) -> str:
        """A few human-readable lines."""
        lines = [
            f"assembled {self.path} from {self.num_parts} part(s): {self.num_episodes:,} "
            f"episodes, {self.num_frames:,} frames, {self.num_tasks} tasks, {self.num_shards} "
            f"shards ({self.linked_shards} linked, {self.copied_shards} copied, "
            f"{self.copied_bytes / 2**20:.1f} MiB copied)"
        ]
        for part, names in self.dropped_features.items():
            lines.append(f"  part {part}: dropped {', '.join(names)}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


@dataclasses.dataclass
class _Part:
    path: Path
    label: str
    manifest: Dict[str, Any]
    table: np.ndarray
    stats: Optional[Dict[str, Any]]
    sources: Optional[Dict[str, Any]]
    source_episodes: Optional[np.ndarray]
    namespace: Optional[str]


def _open_part(path: PathLike, namespace: Optional[str]) -> _Part:
    from tempsample_rs.ingest import combine
    from tempsample_rs.remote import is_url
    from tempsample_rs.store import Store

    if is_url(path):
        raise InvalidArgumentError(
            f"part {path!r} is a URL; assemble joins local stores only (a manifest cannot "
            "reference shards outside its directory). Assemble the parts where they were "
            "written and upload the result, or download the parts first (docs/remote.md)"
        )
    # Lazily: no shard is opened here (the new store's Store.open checks every shard).
    store = Store.open(path, lazy_shards=True)
    root = Path(store.path)
    table = np.zeros(store.num_episodes, dtype=_TABLE_DTYPE)
    shards = store.episode_shards
    table["task"] = store.episode_tasks
    table["shard"] = shards
    table["length"] = store.episode_lengths
    if len(table):
        # Episodes tile the shards in order: an episode's row in its shard is its start minus
        # the start of the shard's first episode.
        _, first = np.unique(shards, return_index=True)
        shard_start = np.zeros(int(shards.max()) + 1, dtype=np.int64)
        shard_start[shards[first]] = store.episode_starts[first]
        table["offset"] = store.episode_starts - shard_start[shards]
    sources = combine.read_sources(store)
    source_episodes = None
    if sources is not None:
        source_episodes = sources.pop("source_episodes", None)
        if source_episodes is None or source_episodes.shape != (store.num_episodes, 2):
            raise IngestError(
                f"{root / combine.SOURCE_EPISODES_FILE}: missing or not int64 "
                f"[{store.num_episodes}, 2] beside {combine.SOURCES_FILE}"
            )
        if namespace is not None:
            raise InvalidArgumentError(
                f"part {str(root)!r} has {combine.SOURCES_FILE}: its tasks are already named by "
                f"dataset ({', '.join(sources['datasets'])}); give NAME= only for parts without it"
            )
    return _Part(
        path=root,
        label=namespace or root.name,
        manifest=store.manifest,
        table=table,
        stats=store.stats,
        sources=sources,
        source_episodes=source_episodes,
        namespace=namespace,
    )


def _spec_key(spec: Mapping[str, Any]) -> Tuple[str, Tuple[int, ...]]:
    return (str(spec["dtype"]), tuple(int(d) for d in spec["shape"]))


def _schema(parts: List[_Part], features: Union[str, Sequence[str]]) -> Dict[str, Dict[str, Any]]:
    """The new store's schema under the ``features`` policy (errors name the feature)."""
    from tempsample_rs.ingest.combine import _resolve_features

    first = parts[0]
    if isinstance(features, str) and features == "all":
        want = first.manifest["features"]
        for p in parts[1:]:
            have = p.manifest["features"]
            for name in [*want, *(n for n in have if n not in want)]:
                a, b = want.get(name), have.get(name)
                if a is None or b is None or _spec_key(a) != _spec_key(b):

                    def desc(s: Optional[Mapping[str, Any]]) -> str:
                        return "absent" if s is None else f"{s['dtype']}{list(s['shape'])}"

                    raise SchemaError(
                        f"feature {name!r} is {desc(a)} in part {str(first.path)!r} but "
                        f"{desc(b)} in part {str(p.path)!r}; pass features='common' "
                        "(--features common) to keep only the features every part has alike, "
                        "or a list of names"
                    )
        return {k: dict(v) for k, v in want.items()}
    if isinstance(features, str) and features != "common":
        features = [f.strip() for f in features.split(",") if f.strip()]
    views = [
        types.SimpleNamespace(
            name=str(p.path), path=p.path, features=p.manifest["features"], skipped={}
        )
        for p in parts
    ]
    try:
        return _resolve_features(views, features)  # type: ignore[arg-type]
    except IngestError as exc:
        raise SchemaError(str(exc).replace("source ", "part ")) from None


# -- statistics ------------------------------------------------------------------------------


def _moments(
    entry: Mapping[str, Any],
) -> Tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    def arr(key: str) -> np.ndarray:
        a = np.asarray(entry[key], dtype=object)
        return np.where(a == None, np.nan, a).astype(np.float64)  # noqa: E711 - null is NaN

    n = int(entry["count"])
    std = arr("std")
    return n, arr("mean"), std * std * n, arr("min"), arr("max")


def _merge_entries(entries: List[Mapping[str, Any]]) -> Dict[str, Any]:
    from tempsample_rs.stats import _entry, merge_moments

    acc = _moments(entries[0])
    for e in entries[1:]:
        acc = merge_moments(acc, _moments(e))
    return _entry(acc)


def _merge_stats(
    parts: List[_Part], schema: Mapping[str, Any], task_names: List[str], notes: List[str]
) -> Optional[Dict[str, Any]]:
    missing = [str(p.path) for p in parts if p.stats is None]
    if missing:
        notes.append(
            f"no statistics: {len(missing)} part(s) have none ({', '.join(missing[:3])}); "
            "tempsample_rs.compute_stats(store) computes them from the data"
        )
        return None
    extra = sorted(
        {
            key
            for p in parts
            for group in [p.stats["features"], *p.stats["tasks"].values()]  # type: ignore[index]
            for entry in group.values()
            for key in entry
            if key not in _MOMENT_KEYS
        }
    )
    if extra:
        notes.append(f"statistics {', '.join(extra)} are not merged (only count/mean/std/min/max)")

    def merged(groups: List[Mapping[str, Any]]) -> Dict[str, Any]:
        out = {}
        for name in schema:
            entries = [g[name] for g in groups if name in g]
            if entries:
                out[name] = _merge_entries(entries)
        return out

    overall = merged([p.stats["features"] for p in parts])  # type: ignore[index]
    tasks = {
        t: merged([p.stats["tasks"][t] for p in parts if t in p.stats["tasks"]])  # type: ignore[index]
        for t in task_names
    }
    first = next(iter(overall.values()), {"count": 0})
    return {
        "format": "tempsample-stats",
        "version": 1,
        "num_frames": int(first["count"]),
        "max_task_stats_elements": int(_core.STORE_MAX_TASK_STATS_ELEMENTS),
        "features": overall,
        "tasks": tasks,
    }


# -- sidecars --------------------------------------------------------------------------------


def _merge_sidecars(
    parts: List[_Part],
    task_names: List[str],
    episode_base: List[int],
    frame_base: List[int],
    episode_tasks: np.ndarray,
) -> Optional[Tuple[Dict[str, Any], np.ndarray]]:
    """The merged ``sources.json`` and ``source_episodes``; ``None`` if no part has sidecars
    and none was given a name."""
    if all(p.sources is None and p.namespace is None for p in parts):
        return None
    rows: List[Dict[str, Any]] = []
    pairs: List[np.ndarray] = []
    task_index = {t: i for i, t in enumerate(task_names)}
    task_dataset = [-1] * len(task_names)
    namespaced = True
    # Units of one source: key -> (row number, episodes of that source so far, last unit).
    open_units: Dict[Tuple[str, str, str], List[Any]] = {}
    for pi, p in enumerate(parts):
        n_ep = len(p.table)
        if p.sources is None:
            namespaced = namespaced and p.namespace is not None
            src_rows = [
                {
                    "name": p.label,
                    "format": "store",
                    "path": str(p.path),
                    "episodes": [0, n_ep],
                    "frames": [0, int(p.table["length"].sum())],
                    "skipped_features": {},
                    "dropped_features": [],
                    "metadata": {},
                }
            ]
            local = np.stack([np.zeros(n_ep, np.int64), np.arange(n_ep, dtype=np.int64)], axis=1)
            of_task = [0] * len(p.manifest["tasks"])
        else:
            namespaced = namespaced and bool(p.sources.get("namespaced", True))
            src_rows = [dict(r) for r in p.sources["sources"]]
            local = np.asarray(p.source_episodes, dtype=np.int64)
            of_task = [int(x) for x in p.sources["task_dataset"]]
        remap = np.zeros(len(src_rows), dtype=np.int64)
        shift = np.zeros(len(src_rows), dtype=np.int64)
        for si, row in enumerate(src_rows):
            unit = row.pop("unit", None)
            key = (str(row["name"]), str(row["format"]), str(row["path"]))
            count = int((local[:, 0] == si).sum())
            if unit is not None and key in open_units:
                target, seen, last = open_units[key]
                if int(unit["index"]) <= last:
                    raise InvalidArgumentError(
                        f"part {str(p.path)!r} is unit {unit['index']} of source {key[0]!r}, "
                        f"after unit {last}: give the parts in unit order (episodes keep the "
                        "source's order)"
                    )
                merged = rows[target]
                if row.get("warnings"):
                    merged["warnings"] = list(merged.get("warnings", [])) + list(row["warnings"])
                for g, ids in _global_task_ids(p, row, task_index).items():
                    have = merged.setdefault("source_task_index", {}).get(g, [])
                    merged["source_task_index"][g] = sorted(set(have) | set(ids))
                merged["episodes"][1] = episode_base[pi] + int(row["episodes"][1])
                merged["frames"][1] = frame_base[pi] + int(row["frames"][1])
                for k in unit.get("additive", ()):
                    a, b = merged["metadata"].get(k), row["metadata"].get(k)
                    if isinstance(a, list) or isinstance(b, list):
                        merged["metadata"][k] = list(a or []) + list(b or [])
                    elif isinstance(a, dict) or isinstance(b, dict):  # counts by name
                        both = dict(a or {})
                        for name, n in (b or {}).items():
                            both[name] = both.get(name, 0) + n
                        merged["metadata"][k] = both
                    else:
                        merged["metadata"][k] = (a or 0) + (b or 0)
                if unit.get("numbering") == "local":
                    shift[si] = seen
                open_units[key] = [target, seen + count, int(unit["index"])]
                remap[si] = target
                continue
            if unit is not None:
                open_units[key] = [len(rows), count, int(unit["index"])]
                if "dropped_why" in unit:
                    row["dropped_why"] = dict(unit["dropped_why"])
            if "source_task_index" in row:
                row["source_task_index"] = _global_task_ids(p, row, task_index)
            row["episodes"] = [episode_base[pi] + int(x) for x in row["episodes"]]
            row["frames"] = [frame_base[pi] + int(x) for x in row["frames"]]
            row["metadata"] = json.loads(json.dumps(row.get("metadata", {})))
            remap[si] = len(rows)
            rows.append(row)
        pairs.append(np.stack([remap[local[:, 0]], local[:, 1] + shift[local[:, 0]]], axis=1))
        for ti, task in enumerate(p.manifest["tasks"]):
            g = task_index[_task_name(p, task["name"])]
            if task_dataset[g] < 0:
                task_dataset[g] = int(remap[of_task[ti]])
    names = [str(r["name"]) for r in rows]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise IngestError(
            f"two parts hold different sources named {dup}: dataset names must be distinct "
            "(give the parts NAME=PART, or re-ingest one with another --dataset-name)"
        )
    for r in rows:
        if "source_task_index" in r:  # in store task order, as ingest_sources writes it
            r["source_task_index"] = dict(
                sorted(r["source_task_index"].items(), key=lambda kv: int(kv[0]))
            )
        r["num_episodes"] = int(r["episodes"][1] - r["episodes"][0])
        r["num_frames"] = int(r["frames"][1] - r["frames"][0])
    # A source's tasks are those its episodes have (without namespaces sources may share one;
    # task_dataset names its first owner), as ingest_sources lists them.
    source_of = np.concatenate(pairs)[:, 0] if pairs else np.zeros(0, np.int64)
    for si, r in enumerate(rows):
        r["tasks"] = sorted({int(t) for t in episode_tasks[source_of == si]})
    from tempsample_rs.ingest.combine import _SIDECAR_FORMAT, _SIDECAR_VERSION

    sidecar = {
        "format": _SIDECAR_FORMAT,
        "version": _SIDECAR_VERSION,
        "namespaced": namespaced,
        "datasets": names,
        "task_dataset": task_dataset,
        "sources": rows,
    }
    return sidecar, np.concatenate(pairs).astype(np.int64).reshape(-1, 2)


def _global_task_ids(
    part: _Part, row: Mapping[str, Any], task_index: Mapping[str, int]
) -> Dict[str, List[int]]:
    """A part's ``source_task_index`` (keyed by the part's task numbers) keyed by the
    assembled store's task numbers."""
    out: Dict[str, List[int]] = {}
    for local, ids in (row.get("source_task_index") or {}).items():
        name = part.manifest["tasks"][int(local)]["name"]
        out[str(task_index[_task_name(part, name)])] = sorted(int(i) for i in ids)
    return out


def _task_name(part: _Part, name: str) -> str:
    return f"{part.namespace}/{name}" if part.namespace is not None else name


# -- files -----------------------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_atomic(path: Path, data: bytes, fsync: bool) -> Tuple[int, str]:
    """Writes ``data`` via a ``.tmp`` file and a rename; returns (size, xxh3-64 hex)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    digest, size = _core.xxh3_file(os.fspath(tmp))
    os.replace(tmp, path)
    return int(size), f"{int(digest):016x}"


def _is_own_file(name: str) -> bool:
    from tempsample_rs.ingest.combine import SOURCE_EPISODES_FILE, SOURCES_FILE

    base = name[:-4] if name.endswith(".tmp") else name
    return base in (
        _MANIFEST,
        _EPISODES,
        _STATS,
        _LOCK,
        _SHARDS,
        SOURCES_FILE,
        SOURCE_EPISODES_FILE,
    )


class _Claim:
    """The output directory, locked like the writer's (``flock`` on its lock file), with
    everything not ours refused and, under ``overwrite``, our old files removed (manifest
    first, so an old store stops opening before anything else changes)."""

    def __init__(self, root: Path, overwrite: bool, fsync: bool) -> None:
        import fcntl

        self.root = root
        self.created = not root.exists()
        if root.exists() and not root.is_dir():
            raise StoreExistsError(f"{root}: exists and is not a directory")
        if (root / _MANIFEST).exists() and not overwrite:
            raise StoreExistsError(
                f"{root}: already holds a store (manifest.json); pass overwrite=True "
                "(--overwrite) to replace it"
            )
        root.mkdir(parents=True, exist_ok=True)
        self._lock = open(root / _LOCK, "a+")
        try:
            fcntl.flock(self._lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise StoreExistsError(
                f"{root}: another writer or assemble holds {_LOCK}; wait for it to finish"
            ) from None
        try:
            self._claim(overwrite, fsync)
        except BaseException:
            self.release()
            raise

    def _claim(self, overwrite: bool, fsync: bool) -> None:
        root = self.root
        leftovers: List[Path] = []
        for entry in sorted(os.listdir(root)):
            if not _is_own_file(entry):
                raise StoreExistsError(
                    f"{root}: is not empty and does not look like a store (found {entry!r}); "
                    "refusing to write into it"
                )
            if entry == _SHARDS:
                for name in sorted(os.listdir(root / _SHARDS)):
                    if not (name.startswith("shard-") and ".safetensors" in name):
                        raise StoreExistsError(
                            f"{root}: {_SHARDS}/ holds {name!r}, which is not a shard; "
                            "refusing to write"
                        )
                    leftovers.append(root / _SHARDS / name)
            elif entry != _LOCK:
                leftovers.append(root / entry)
        if leftovers and not overwrite:
            raise StoreExistsError(
                f"{root}: holds an incomplete store ({len(leftovers)} files, no manifest.json) "
                "left by a writer or assemble that did not finish; pass overwrite=True "
                "(--overwrite) to replace it"
            )
        manifest = root / _MANIFEST
        if manifest in leftovers:
            manifest.unlink()
            if fsync:
                _fsync_dir(root)
            leftovers.remove(manifest)
        for f in leftovers:
            f.unlink()
        (root / _SHARDS).mkdir(exist_ok=True)

    def release(self) -> None:
        if not self._lock.closed:
            self._lock.close()

    def abort(self) -> None:
        """Removes what was written (and the directory if this claim created it)."""
        from tempsample_rs.ingest.combine import SOURCE_EPISODES_FILE, SOURCES_FILE

        shards = self.root / _SHARDS
        if shards.is_dir():
            for name in os.listdir(shards):
                (shards / name).unlink()
            shards.rmdir()
        for name in (_EPISODES, _STATS, SOURCES_FILE, SOURCE_EPISODES_FILE, _MANIFEST):
            for f in (self.root / name, self.root / (name + ".tmp")):
                if f.exists():
                    f.unlink()
        self.release()
        if self.created:
            (self.root / _LOCK).unlink(missing_ok=True)
            try:
                self.root.rmdir()
            except OSError:
                pass


def _copy_file(src: Path, dst: Path, fsync: bool, bar: Any) -> None:
    tmp = dst.with_name(dst.name + ".tmp")
    with open(src, "rb") as fin, open(tmp, "wb") as fout:
        while True:
            chunk = fin.read(_COPY_CHUNK)
            if not chunk:
                break
            fout.write(chunk)
            bar.update(len(chunk))
        if fsync:
            fout.flush()
            os.fsync(fout.fileno())
    os.replace(tmp, dst)


def _subset_shard(src: Path, dst: Path, keep: Sequence[str], fsync: bool, bar: Any) -> None:
    """Writes a copy of safetensors shard ``src`` holding only the tensors in ``keep``
    (same order, so the widest-first alignment of the writer holds)."""
    with open(src, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        data_start = 8 + n
        tensors = sorted(
            ((k, v) for k, v in header.items() if k != "__metadata__" and k in keep),
            key=lambda kv: kv[1]["data_offsets"][0],
        )
        new: Dict[str, Any] = {"__metadata__": header.get("__metadata__", {})}
        at = 0
        for k, v in tensors:
            lo, hi = v["data_offsets"]
            new[k] = {**v, "data_offsets": [at, at + hi - lo]}
            at += hi - lo
        text = json.dumps(new, separators=(",", ":")).encode()
        text += b" " * (-(8 + len(text)) % 8)
        tmp = dst.with_name(dst.name + ".tmp")
        with open(tmp, "wb") as out:
            out.write(len(text).to_bytes(8, "little"))
            out.write(text)
            for _, v in tensors:
                lo, hi = v["data_offsets"]
                f.seek(data_start + lo)
                left = hi - lo
                while left:
                    chunk = f.read(min(left, _COPY_CHUNK))
                    if not chunk:
                        raise StoreCorruptError(f"{src}: shorter than its header says")
                    out.write(chunk)
                    bar.update(len(chunk))
                    left -= len(chunk)
            if fsync:
                out.flush()
                os.fsync(out.fileno())
    os.replace(tmp, dst)


def _progress(progress: bool, total: int, desc: str) -> Any:
    from tempsample_rs.ingest.combine import _tqdm

    return _tqdm(progress)(total=total, desc=desc, unit="B", unit_scale=True)


def assemble_stores(
    parts: Sequence[PathLike],
    out: PathLike,
    *,
    features: Union[str, Sequence[str]] = "all",
    names: Optional[Sequence[Optional[str]]] = None,
    link: str = "auto",
    overwrite: bool = False,
    fsync: bool = True,
    progress: bool = True,
    log: Optional[Callable[[str], None]] = None,
) -> AssembleReport:
    """Writes one store at ``out`` holding the episodes of every part, in order.

    Args:
        parts: Local store directories (a parallel ingest's parts, or whole stores).
        out: Directory of the new store (must not exist, be empty, or, with ``overwrite``,
            hold a store or the leftovers of a writer or assemble that did not finish).
        features: ``"all"``: every part has the same features (else ``SchemaError`` naming
            the first that differs); ``"common"``: the features every part has with the same
            dtype and shape; or a list of names. Parts that lose a feature have their shards
            rewritten without it (a copy); the others are still linked.
        names: A dataset name per part (``None`` entries: none), for parts without
            ``sources.json``: their tasks become ``<name>/<task>`` and ``sources.json`` lists
            them under that name.
        link: ``"auto"`` (hard links; copies where the link fails because ``out`` is on
            another filesystem), ``"hardlink"`` (never copy: a failed link is an error) or
            ``"copy"``.
        overwrite: Replace a store or leftovers at ``out``.
        fsync: fsync every file and directory (off only for scratch data).
        progress: A tqdm bar (stderr) for copied bytes.
        log: Called with each notice; default prints to stderr.

    Returns:
        An :class:`AssembleReport`.

    Raises:
        InvalidArgumentError: no parts, a URL, ``out`` among the parts, bad ``link`` or
            ``names``, parts of one source out of unit order.
        SchemaError: parts whose features differ (under ``features="all"``).
        StoreExistsError: ``out`` holds a store or leftovers and ``overwrite`` is off, or
            foreign files.
        StoreError: a link or copy failed (``out`` is left without a manifest).
    """
    if log is None:

        def log(msg: str) -> None:
            print(msg, file=sys.stderr)

    if link not in LINK_MODES:
        raise InvalidArgumentError(f"link = {link!r}; expected one of {', '.join(LINK_MODES)}")
    parts = list(parts)
    if not parts:
        raise InvalidArgumentError("assemble_stores needs at least one part")
    if names is not None and len(names) != len(parts):
        raise InvalidArgumentError(f"{len(names)} names for {len(parts)} parts")
    for n in names or ():
        if n is not None and (not n or "/" in n):
            raise InvalidArgumentError(f"dataset name {n!r} must be non-empty and hold no '/'")
    from tempsample_rs.remote import is_url

    root = Path(out)
    if is_url(out):
        raise InvalidArgumentError(f"out {out!r} is a URL; assemble writes a local store")
    opened = [_open_part(p, None if names is None else names[i]) for i, p in enumerate(parts)]
    for p in opened:
        if root.exists() and os.path.samefile(p.path, root):
            raise InvalidArgumentError(f"out {str(root)!r} is also a part")
    versions = sorted({int(p.manifest["version"]) for p in opened})
    if len(versions) > 1:
        raise StoreError(
            f"the parts have store format versions {versions}; assemble joins parts of one "
            "version (re-ingest the older ones)"
        )
    schema = _schema(opened, features)
    dropped = {
        i: [f for f in p.manifest["features"] if f not in schema] for i, p in enumerate(opened)
    }
    dropped = {i: v for i, v in dropped.items() if v}
    notes: List[str] = []

    # Tasks by name, in order of first appearance; episode table renumbered.
    task_names: List[str] = []
    instructions: List[Optional[str]] = []
    index_of: Dict[str, int] = {}
    tables = []
    shard_entries: List[Tuple[_Part, Dict[str, Any], bool]] = []
    episode_base, frame_base = [], []
    n_ep = n_frames = 0
    for pi, p in enumerate(opened):
        episode_base.append(n_ep)
        frame_base.append(n_frames)
        remap = np.zeros(len(p.manifest["tasks"]), dtype=np.uint32)
        for ti, task in enumerate(p.manifest["tasks"]):
            name = _task_name(p, task["name"])
            g = index_of.setdefault(name, len(task_names))
            if g == len(task_names):
                task_names.append(name)
                instructions.append(task.get("instruction"))
            elif instructions[g] is None:
                instructions[g] = task.get("instruction")
            remap[ti] = g
        t = p.table.copy()
        t["task"] = remap[t["task"]]
        t["shard"] += len(shard_entries)
        tables.append(t)
        subset = pi in dropped
        shard_entries += [(p, dict(s), subset) for s in p.manifest["shards"]]
        n_ep += len(t)
        n_frames += int(t["length"].sum())
    table = np.concatenate(tables) if tables else np.zeros(0, _TABLE_DTYPE)
    stats = _merge_stats(opened, schema, task_names, notes)
    sidecars = _merge_sidecars(opened, task_names, episode_base, frame_base, table["task"])

    claim = _Claim(root, overwrite, fsync)
    linked = copied = copied_bytes = 0
    try:
        to_copy = sum(int(s["num_bytes"]) for _, s, sub in shard_entries if sub or link == "copy")
        bar = _progress(progress and to_copy > 0, to_copy, "assemble (copy)")
        mode = link
        new_shards = []
        try:
            for i, (p, entry, subset) in enumerate(shard_entries):
                src = p.path / entry["file"]
                rel = f"{_SHARDS}/shard-{i:06d}.safetensors"
                dst = root / rel
                if subset:
                    _subset_shard(src, dst, list(schema), fsync, bar)
                    digest, size = _core.xxh3_file(os.fspath(dst))
                    entry = {**entry, "num_bytes": int(size), "xxh3_64": f"{int(digest):016x}"}
                    copied += 1
                    copied_bytes += int(size)
                    new_shards.append({**entry, "file": rel})
                    continue
                if mode != "copy":
                    try:
                        os.link(src, dst)
                        linked += 1
                        new_shards.append({**entry, "file": rel})
                        continue
                    except OSError as exc:
                        if mode == "hardlink" or exc.errno not in (
                            errno.EXDEV,
                            errno.EPERM,
                            errno.EMLINK,
                            errno.ENOTSUP,
                        ):
                            raise StoreError(
                                f"cannot hard-link {src} to {dst}: {exc.strerror}"
                                + ("" if mode == "hardlink" else "")
                            ) from None
                        # Another filesystem: copy this shard and every later one.
                        mode = "copy"
                        left = sum(
                            int(s["num_bytes"]) for _, s, sub in shard_entries[i:] if not sub
                        )
                        log(
                            f"assemble: {root} is on another filesystem than {src} "
                            f"({exc.strerror}); copying {left / 2**20:.1f} MiB of shards"
                        )
                        bar.close()
                        bar = _progress(progress, left, "assemble (copy)")
                _copy_file(src, dst, fsync, bar)
                digest, size = _core.xxh3_file(os.fspath(dst))
                if (
                    int(size) != int(entry["num_bytes"])
                    or f"{int(digest):016x}" != entry["xxh3_64"]
                ):
                    raise StoreCorruptError(
                        f"{src}: the copy at {dst} has size {size} and xxh3-64 "
                        f"{int(digest):016x}; the part's manifest says {entry['num_bytes']} and "
                        f"{entry['xxh3_64']} (was the part modified?)"
                    )
                copied += 1
                copied_bytes += int(size)
                new_shards.append({**entry, "file": rel})
        finally:
            bar.close()
        if fsync:
            _fsync_dir(root / _SHARDS)

        header = _TABLE_MAGIC + (1).to_bytes(4, "little") + bytes(4) + n_ep.to_bytes(8, "little")
        t_size, t_hash = _write_atomic(root / _EPISODES, header + table.tobytes(), fsync)
        manifest: Dict[str, Any] = {
            "format": opened[0].manifest["format"],
            "version": versions[0],
            "created_by": f"tempsample_rs {_core.__version__} (assemble)",
            "features": schema,
            "tasks": [{"name": n, "instruction": i} for n, i in zip(task_names, instructions)],
            "episodes": {
                "file": _EPISODES,
                "num_episodes": n_ep,
                "num_bytes": t_size,
                "xxh3_64": t_hash,
            },
            "shards": new_shards,
            "totals": {
                "num_frames": n_frames,
                "num_episodes": n_ep,
                "num_tasks": len(task_names),
                "num_shards": len(new_shards),
                "num_bytes": sum(int(s["num_bytes"]) for s in new_shards),
            },
        }
        if stats is not None:
            text = json.dumps(stats, sort_keys=True, separators=(",", ":"), allow_nan=False)
            s_size, s_hash = _write_atomic(root / _STATS, (text + "\n").encode(), fsync)
            manifest["stats"] = {"file": _STATS, "num_bytes": s_size, "xxh3_64": s_hash}
        if sidecars is not None:
            from tempsample_rs.ingest.combine import SOURCE_EPISODES_FILE, SOURCES_FILE, _npy_bytes

            sidecar, pairs = sidecars
            _write_atomic(root / SOURCES_FILE, json.dumps(sidecar, indent=2).encode(), fsync)
            _write_atomic(root / SOURCE_EPISODES_FILE, _npy_bytes(pairs), fsync)
        if fsync:
            _fsync_dir(root)
        _write_atomic(root / _MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode(), fsync)
        if fsync:
            _fsync_dir(root)
    except BaseException:
        claim.abort()
        raise
    claim.release()
    from tempsample_rs.store import Store

    Store.open(root)  # the reader's checks, before anyone else relies on the result
    return AssembleReport(
        path=root,
        num_parts=len(opened),
        num_episodes=n_ep,
        num_frames=n_frames,
        num_tasks=len(task_names),
        num_shards=len(new_shards),
        linked_shards=linked,
        copied_shards=copied,
        copied_bytes=copied_bytes,
        features=schema,
        dropped_features=dropped,
        notes=notes,
    )
