"""Many datasets, one store; mixtures over datasets and their tasks.

Importers (:mod:`tempsample_rs.ingest.lerobot`, :mod:`tempsample_rs.ingest.rlds`) turn a source
directory into a *reader*: an object with a feature schema and an iterator of episodes. This
module writes one or several readers into a single store (stores are immutable, so "adding a
dataset" means writing a new store from all of its sources) and builds Octo/OpenVLA-style
mixtures over the result:

- Task names are namespaced by dataset (``"bridge/put carrot in pot"``) so tasks of different
  sources never merge; the raw string stays the task's instruction.
- Next to the manifest the store gets ``sources.json`` (which dataset each task and episode came
  from, fps, skipped features, ...) and ``source_episodes.npy`` (int64 ``[num_episodes, 2]``:
  source number, episode index in that source). The store format has no field for such
  metadata, so they are sidecar files; :func:`read_sources` reads them.
- :func:`mixture_over_sources` turns a table ``{"bridge": 1.0, "fractal": 0.5}`` into a
  :class:`~tempsample_rs.TaskMixture` at the dataset or the task level.

Example::

    from tempsample_rs.ingest import combine, lerobot, rlds
    readers = [lerobot.LeRobotReader("data/aloha", name="aloha"),
               rlds.RLDSReader("data/bridge/0.1.0", name="bridge")]
    combine.ingest_sources(readers, "stores/mix", features=["action"])
    store = ts.Store.open("stores/mix")
    mix = combine.mixture_over_sources(store, {"aloha": 1.0, "bridge": 0.5}, level="dataset",
                                       tau=2.0)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import (
    Any,
    Callable,
    Dict,
    Iterator,
    List,
    Mapping,
    Optional,
    Protocol,
    Sequence,
    Tuple,
    Union,
)

import numpy as np

from tempsample_rs.errors import IngestError, InvalidArgumentError
from tempsample_rs.jsonfile import read_json

__all__ = [
    "SOURCES_FILE",
    "SOURCE_EPISODES_FILE",
    "IngestReport",
    "SourceEpisode",
    "SourceReader",
    "add_common_arguments",
    "add_parallel_arguments",
    "parse_slice",
    "dataset_sizes",
    "ingest_sources",
    "mixture_over_sources",
    "read_sources",
    "run_cli",
    "source_stats",
    "task_datasets",
]

#: Sidecar written next to ``manifest.json``: which source each task/episode came from.
SOURCES_FILE = "sources.json"
#: Sidecar ``int64 [num_episodes, 2]``: (source number, episode index within the source).
SOURCE_EPISODES_FILE = "source_episodes.npy"
#: The sidecar files, written before the manifest (inside the store's commit).
SIDECAR_NAMES = (SOURCES_FILE, SOURCE_EPISODES_FILE)
_SIDECAR_FORMAT = "tempsample-sources"
_SIDECAR_VERSION = 1

PathLike = Union[str, "os.PathLike[str]"]


@dataclasses.dataclass
class SourceEpisode:
    """One episode as a reader yields it.

    Attributes:
        task: Task string in the source (not namespaced; :func:`ingest_sources` adds the
            dataset prefix).
        instruction: Language instruction (usually the same string as ``task``) or ``None``.
        data: ``{feature: ndarray [T, *shape]}`` for every feature of the reader's schema.
        source_index: The episode's index in the source (LeRobot ``episode_index``; RLDS
            record number).
        source_task_index: The task's number in the source (LeRobot ``task_index``), if it
            has one; ``sources.json`` maps the store's task numbers to these.
    """

    task: str
    instruction: Optional[str]
    data: Dict[str, np.ndarray]
    source_index: int
    source_task_index: Optional[int] = None


class SourceReader(Protocol):
    """What :func:`ingest_sources` needs from an importer.

    Attributes:
        name: Dataset name, used as the task namespace (``"bridge"``).
        format: ``"lerobot"`` or ``"rlds"``.
        path: The source directory.
        features: Store-ready schema ``{name: {"dtype", "shape"[, "names"]}}`` of what
            :meth:`episodes` yields.
        skipped: Source features that are not imported, with the reason.
        metadata: JSON-able facts about the source (fps, codebase version, ...).
        num_episodes: Episodes :meth:`episodes` will yield, if known (for progress bars).

    A reader may also have ``warnings``: a list of lines about the episodes read (e.g. data
    relabelled), which :func:`ingest_sources` logs and keeps in the report.
    """

    name: str
    format: str
    path: Path
    features: Dict[str, Dict[str, Any]]
    skipped: Dict[str, str]
    metadata: Dict[str, Any]
    num_episodes: Optional[int]

    def episodes(self) -> Iterator[SourceEpisode]:
        """Yields the episodes in source order; raises ``IngestError`` on bad input."""
        ...


@dataclasses.dataclass
class IngestReport:
    """What :func:`ingest_sources` wrote.

    Attributes:
        path: The store directory.
        num_episodes: Episodes written.
        num_frames: Frames written.
        num_tasks: Distinct (namespaced) tasks.
        features: The store's feature schema.
        sources: Per source: name, format, path, episodes, frames, tasks, skipped and dropped
            features, metadata (the entries of ``sources.json``).
    """

    path: Path
    num_episodes: int
    num_frames: int
    num_tasks: int
    features: Dict[str, Dict[str, Any]]
    sources: List[Dict[str, Any]]

    def summary(self) -> str:
        """A few human-readable lines."""
        lines = [
            f"wrote {self.path}: {self.num_episodes:,} episodes, {self.num_frames:,} frames, "
            f"{self.num_tasks} tasks, features: {', '.join(self.features) or '-'}"
        ]
        for s in self.sources:
            lines.append(
                f"  {s['name']} ({s['format']}, {s['path']}): {s['num_episodes']:,} episodes, "
                f"{s['num_frames']:,} frames, {len(s['tasks'])} tasks"
            )
            for feat, why in s["skipped_features"].items():
                lines.append(f"    skipped {feat}: {why}")
            why = s.get("dropped_why", {})
            for feat in s["dropped_features"]:
                lines.append(f"    dropped {feat}: {why.get(feat, 'not common to all sources')}")
            for warning in s.get("warnings", []):
                lines.append(f"    warning: {warning}")
        return "\n".join(lines)


def _spec_key(spec: Mapping[str, Any]) -> Tuple[str, Tuple[int, ...]]:
    return (str(spec["dtype"]), tuple(int(d) for d in spec["shape"]))


def _resolve_features(
    readers: Sequence[SourceReader], features: Union[None, str, Sequence[str]]
) -> Dict[str, Dict[str, Any]]:
    """The store schema for ``readers`` under the ``features`` policy (see ingest_sources)."""
    if features is None:
        features = "all" if len(readers) == 1 else "common"
    first = readers[0]
    if isinstance(features, str) and features in ("all", "common"):
        if features == "all":
            for r in readers[1:]:
                if {k: _spec_key(v) for k, v in r.features.items()} != {
                    k: _spec_key(v) for k, v in first.features.items()
                }:
                    raise IngestError(
                        f"sources {first.name!r} ({first.path}) and {r.name!r} ({r.path}) have "
                        f"different features: {_describe(first.features)} vs "
                        f"{_describe(r.features)}; pass features='common' or a list of names"
                    )
            return {k: dict(v) for k, v in first.features.items()}
        out = {}
        for name, first_spec in first.features.items():
            if all(
                name in r.features and _spec_key(r.features[name]) == _spec_key(first_spec)
                for r in readers[1:]
            ):
                out[name] = dict(first_spec)
        if not out:
            raise IngestError(
                "the sources share no feature with the same dtype and shape: "
                + "; ".join(f"{r.name}: {_describe(r.features)}" for r in readers)
            )
        return out
    names = [features] if isinstance(features, str) else list(features)
    out = {}
    for name in names:
        spec: Optional[Dict[str, Any]] = None
        for r in readers:
            if name not in r.features:
                raise IngestError(
                    f"source {r.name!r} ({r.path}) has no feature {name!r}; it has: "
                    f"{', '.join(r.features) or '-'}"
                    + (f" (skipped: {', '.join(r.skipped)})" if r.skipped else "")
                )
            if spec is None:
                spec = r.features[name]
            elif _spec_key(r.features[name]) != _spec_key(spec):
                raise IngestError(
                    f"feature {name!r} is {_describe({name: spec})} in {readers[0].name!r} "
                    f"but {_describe({name: r.features[name]})} in {r.name!r} ({r.path})"
                )
        assert spec is not None
        out[name] = dict(spec)
    return out


def _dropped_reason(
    name: str,
    reader: SourceReader,
    readers: Sequence[SourceReader],
    features: Union[None, str, Sequence[str]],
) -> str:
    """Why feature ``name`` of ``reader`` is not in the store (for the report)."""
    if features is not None and not (isinstance(features, str) and features in ("all", "common")):
        return "not selected (--features)"
    others = [r for r in readers if r is not reader]
    lacking = [r.name for r in others if name not in r.features]
    if lacking:
        return f"not common to all sources ({', '.join(lacking)} lack it)"
    mine = _spec_key(reader.features[name])
    differ = [r.name for r in others if _spec_key(r.features[name]) != mine]
    return f"not common to all sources (dtype or shape differs in {', '.join(differ)})"


def _describe(features: Mapping[str, Mapping[str, Any]]) -> str:
    return ", ".join(f"{k} {v['dtype']}{list(v['shape'])}" for k, v in features.items()) or "-"


def ingest_sources(
    readers: Sequence[SourceReader],
    out: PathLike,
    *,
    features: Union[None, str, Sequence[str]] = None,
    namespace: bool = True,
    shard_bytes: Optional[int] = None,
    overwrite: bool = False,
    allow_nan: bool = False,
    fsync: bool = True,
    progress: bool = True,
    log: Optional[Callable[[str], None]] = None,
) -> IngestReport:
    """Writes the episodes of every reader, in order, into one new store at ``out``.

    Args:
        readers: Sources, e.g. :class:`~tempsample_rs.ingest.lerobot.LeRobotReader`,
            :class:`~tempsample_rs.ingest.rlds.RLDSReader`. Names must be distinct.
        out: Store directory to create.
        features: ``"all"`` (every source has the same schema; the default for one source),
            ``"common"`` (features present in every source with equal dtype and shape; the
            default for several), or a list of names every source must have.
        namespace: Prefix task names with ``"<dataset>/"``. Turn off only for one source (or
            sources whose task strings must merge).
        shard_bytes: Target shard size (default: the store's default).
        overwrite, allow_nan, fsync: Passed to :class:`~tempsample_rs.StoreWriter`.
        progress: Show a tqdm bar per source (on stderr).
        log: Called with each notice (skipped features, ...); default prints to stderr.

    Returns:
        An :class:`IngestReport`.

    Raises:
        IngestError: bad input (the message names file, episode and field), clashing names or
            schemas. No store is left behind.
    """
    from tempsample_rs.store import DEFAULT_SHARD_BYTES, StoreWriter

    if not readers:
        raise InvalidArgumentError("ingest_sources needs at least one source")
    names = [r.name for r in readers]
    if len(set(names)) != len(names):
        raise IngestError(
            f"two sources have the same dataset name: {names}; give each its own name "
            "(--dataset-name or NAME=DIR)"
        )
    for n in names:
        if not n or "/" in n:
            raise IngestError(f"dataset name {n!r} must be non-empty and hold no '/'")
    if log is None:

        def log(msg: str) -> None:
            print(msg, file=sys.stderr)

    schema = _resolve_features(readers, features)
    # With overwrite, the old store's sidecars are removed by the writer itself, once it has
    # checked the whole directory: a refused overwrite deletes nothing.
    tqdm = _tqdm(progress)
    source_rows: List[Dict[str, Any]] = []
    episode_sources: List[Tuple[int, int]] = []
    task_source: Dict[str, int] = {}
    source_tasks: List[set] = [set() for _ in readers]
    source_task_ids: List[Dict[str, set]] = [{} for _ in readers]
    instructions: Dict[str, str] = {}
    task_order: Dict[str, int] = {}  # the writer numbers tasks in order of first appearance
    with StoreWriter(
        out,
        schema,
        shard_bytes=int(shard_bytes or DEFAULT_SHARD_BYTES),
        allow_nan=allow_nan,
        overwrite=overwrite,
        fsync=fsync,
    ) as writer:
        for si, reader in enumerate(readers):
            for feat, why in reader.skipped.items():
                log(f"{reader.name}: skipping feature {feat!r}: {why}")
            dropped = [f for f in reader.features if f not in schema]
            dropped_why = {f: _dropped_reason(f, reader, readers, features) for f in dropped}
            first_episode = writer.num_episodes
            first_frame = writer.num_frames
            tasks: List[int] = []
            bar = tqdm(total=reader.num_episodes, desc=f"ingest {reader.name}", unit="ep")
            try:
                for ep in reader.episodes():
                    task = f"{reader.name}/{ep.task}" if namespace else ep.task
                    owner = task_source.setdefault(task, si)
                    if owner != si and namespace:  # pragma: no cover - names are distinct
                        raise IngestError(f"task {task!r} appears in two sources")
                    # Without namespaces sources may share a task string: the task counts
                    # for each of them (sources.json's task_dataset keeps the first owner).
                    source_tasks[si].add(task)
                    if ep.source_task_index is not None:
                        source_task_ids[si].setdefault(task, set()).add(int(ep.source_task_index))
                    data = {k: ep.data[k] for k in schema}
                    # The store keeps one instruction per task: the first one given.
                    instruction = ep.instruction
                    if task in instructions:
                        instruction = None
                    elif instruction is not None:
                        instructions[task] = instruction
                    writer.add_episode(task, data, instruction=instruction)
                    task_order.setdefault(task, len(task_order))
                    episode_sources.append((si, int(ep.source_index)))
                    bar.update(1)
            finally:
                bar.close()
            if writer.num_episodes == first_episode:
                raise IngestError(f"source {reader.name!r} ({reader.path}) holds no episodes")
            warnings = list(getattr(reader, "warnings", []) or [])
            for warning in warnings:
                log(f"warning: {warning}")
            source_rows.append(
                {
                    "name": reader.name,
                    "format": reader.format,
                    "path": str(Path(reader.path).resolve()),
                    "episodes": [first_episode, writer.num_episodes],
                    "frames": [first_frame, writer.num_frames],
                    "num_episodes": writer.num_episodes - first_episode,
                    "num_frames": writer.num_frames - first_frame,
                    "tasks": tasks,
                    "skipped_features": dict(reader.skipped),
                    "dropped_features": dropped,
                    "dropped_why": dropped_why,
                    "warnings": warnings,
                    "metadata": dict(reader.metadata),
                }
            )
            # A unit of a parallel ingest (tempsample_rs.ingest.parts): assemble joins the
            # units of one source back into one row.
            if getattr(reader, "unit", None) is not None:
                source_rows[-1]["unit"] = dict(reader.unit)
        num_episodes, num_frames = writer.num_episodes, writer.num_frames
        task_index = task_order
        task_dataset = [0] * len(task_index)
        for task, si in task_source.items():
            task_dataset[task_index[task]] = si
        for si, row in enumerate(source_rows):
            row["tasks"] = sorted(task_index[t] for t in source_tasks[si])
            if source_task_ids[si]:
                # store task number -> the source's task numbers (LeRobot task_index); JSON
                # keys are strings
                row["source_task_index"] = {
                    str(task_index[t]): sorted(ids)
                    for t, ids in sorted(
                        source_task_ids[si].items(), key=lambda kv: task_index[kv[0]]
                    )
                }
        sidecar = {
            "format": _SIDECAR_FORMAT,
            "version": _SIDECAR_VERSION,
            "namespaced": bool(namespace),
            "datasets": names,
            "task_dataset": task_dataset,
            "sources": source_rows,
        }
        # The sidecars go in before the writer commits (the manifest comes last), so a store
        # that opens always has them: a crash before the manifest leaves no store at all.
        sides = [Path(out) / SOURCES_FILE, Path(out) / SOURCE_EPISODES_FILE]
        try:
            _write_atomic(sides[0], json.dumps(sidecar, indent=2).encode(), fsync)
            arr = np.asarray(episode_sources, dtype=np.int64).reshape(-1, 2)
            _write_atomic(sides[1], _npy_bytes(arr), fsync)
            writer.commit()
        except BaseException:
            for side in sides:
                for p in (side, side.with_name(side.name + ".tmp")):
                    p.unlink(missing_ok=True)
            raise
    from tempsample_rs.store import Store

    store = Store.open(out)
    if list(store.task_names) != sorted(task_index, key=task_index.__getitem__):
        raise IngestError(  # pragma: no cover - the writer numbers tasks as counted here
            f"{out}: the store's task order differs from the one sources.json was written for"
        )
    return IngestReport(
        path=Path(out),
        num_episodes=num_episodes,
        num_frames=num_frames,
        num_tasks=store.num_tasks,
        features=schema,
        sources=source_rows,
    )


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


def _tqdm(progress: bool) -> Any:
    if progress:
        try:
            from tqdm.auto import tqdm

            return lambda **kw: tqdm(file=sys.stderr, **kw)
        except ImportError:  # pragma: no cover - tqdm is a dependency
            pass

    class _Null:
        def update(self, n: int = 1) -> None:
            pass

        def close(self) -> None:
            pass

    return lambda **kw: _Null()


# -- reading the sidecar and building mixtures -------------------------------------------------


def _store(store: Any) -> Any:
    from tempsample_rs.store import Store

    return store if isinstance(store, Store) else Store.open(store)


def read_sources(store: Any) -> Optional[Dict[str, Any]]:
    """The parsed ``sources.json`` of a store (a :class:`~tempsample_rs.Store` or a path), or
    ``None`` if it has none (a store not written by :func:`ingest_sources`). Adds
    ``"source_episodes"`` (int64 ``[num_episodes, 2]``) when that sidecar exists."""
    st = _store(store)
    path = Path(st.path) / SOURCES_FILE
    if not path.exists():
        return None
    try:
        meta = read_json(path, IngestError)
    except (FileNotFoundError, IngestError) as exc:
        raise IngestError(f"cannot read the sources sidecar: {exc}") from None
    if not isinstance(meta, dict):
        raise IngestError(f"{path}: the sources sidecar is not a JSON object")
    if meta.get("format") != _SIDECAR_FORMAT or len(meta.get("task_dataset", ())) != st.num_tasks:
        raise IngestError(
            f"{path}: not a {_SIDECAR_FORMAT} file for this store "
            f"(expected task_dataset with {st.num_tasks} entries)"
        )
    npy = Path(st.path) / SOURCE_EPISODES_FILE
    if npy.exists():
        meta["source_episodes"] = np.load(npy, allow_pickle=False)
    return meta


def source_stats(store: Any, source: Union[None, int, str] = None) -> Dict[str, Any]:
    """A source's own statistics as the importer kept them (LeRobot ``meta/stats.json``:
    mean, std, min, max and, from v3, the quantiles ``q01`` .. ``q99``), in the layout of
    :attr:`Store.stats <tempsample_rs.Store.stats>` (``{"features": {name: {...}}}``), so
    ``Normalizer(source_stats(store), "quantiles", features=store.features)`` normalises as
    LeRobot's QUANTILES mode does. ``source``: the source's name or number (needed when the
    store has several).

    Raises:
        InvalidArgumentError: no such source, several sources and none named, or a source
            that recorded no statistics.
    """
    st = _store(store)
    meta = read_sources(st)
    rows = (meta or {}).get("sources", [])
    if source is None:
        if len(rows) != 1:
            raise InvalidArgumentError(
                f"the store has {len(rows)} sources; name one: "
                + ", ".join(r.get("name", "?") for r in rows)
            )
        row = rows[0]
    else:
        found = [r for i, r in enumerate(rows) if source == i or source == r.get("name")]
        if not found:
            raise InvalidArgumentError(
                f"no source {source!r}; the store has: "
                + (", ".join(r.get("name", "?") for r in rows) or "none (no sources.json)")
            )
        row = found[0]
    stats = row.get("metadata", {}).get("stats")
    if not stats:
        raise InvalidArgumentError(
            f"source {row.get('name')!r} recorded no statistics (LeRobot meta/stats.json); "
            "use tempsample_rs.stats.compute_stats(store, quantiles=True)"
        )
    return {"features": {n: dict(v) for n, v in stats.items()}}


def task_datasets(store: Any) -> Tuple[List[str], np.ndarray]:
    """Dataset names and the dataset number of every task (int64 ``[num_tasks]``).

    Uses ``sources.json`` when present; otherwise splits each task name at its first ``/``
    (``"bridge/put carrot"`` -> ``"bridge"``; a name without ``/`` is its own dataset).
    """
    st = _store(store)
    meta = read_sources(st)
    if meta is not None:
        return list(meta["datasets"]), np.asarray(meta["task_dataset"], dtype=np.int64)
    names: List[str] = []
    index: Dict[str, int] = {}
    out = np.zeros(st.num_tasks, dtype=np.int64)
    for i, task in enumerate(st.task_names):
        ds = task.split("/", 1)[0]
        out[i] = index.setdefault(ds, len(names))
        if out[i] == len(names):
            names.append(ds)
    return names, out


def dataset_sizes(store: Any, unit: str = "frames") -> Dict[str, int]:
    """Size of each dataset in ``unit`` (``"frames"`` or ``"episodes"``)."""
    from tempsample_rs.mixtures import task_sizes

    st = _store(store)
    names, of_task = task_datasets(st)
    sizes = task_sizes(st.episode_lengths, st.episode_tasks, unit, st.num_tasks)
    per = np.bincount(of_task, weights=sizes, minlength=len(names)).astype(np.int64)
    return {n: int(s) for n, s in zip(names, per)}


def mixture_over_sources(
    store: Any,
    table: Optional[Mapping[str, float]] = None,
    *,
    level: str = "task",
    tau: Any = 1.0,
    unit: str = "frames",
) -> Any:
    """A :class:`~tempsample_rs.TaskMixture` over the tasks of a multi-dataset store.

    Let ``n_t`` be the size of task ``t`` (in ``unit``), ``d(t)`` its dataset, ``N_d`` the
    size of dataset ``d`` and ``w_d = table[d]`` (1 for every dataset when ``table`` is None).

    - ``level="task"``: temperature over tasks with per-dataset base weights,
      ``p_t ∝ (w_d(t) n_t)^(1/tau)``; ``tau`` may be a float or a
      :class:`~tempsample_rs.Schedule` (``TaskMixture.temperature(n, tau,
      base_weights=w[d(t)])``).
    - ``level="dataset"``: temperature over datasets, split within a dataset in proportion to
      task size: ``p_d ∝ (w_d N_d)^(1/tau)``, ``p_t = p_d(t) n_t / N_d(t)``. ``tau`` must be a
      float (the result is a fixed-weights mixture).

    With ``tau=1`` and ``level="dataset"`` this is the Octo/OpenVLA mixture
    (``p_d ∝ w_d N_d``). A weight of 0 leaves a dataset out.

    Raises:
        InvalidArgumentError: an unknown ``level``/``unit``, a table naming a dataset the store
            lacks or missing one it has, a negative or non-finite weight, or a schedule with
            ``level="dataset"``.
    """
    from tempsample_rs import TaskMixture
    from tempsample_rs.mixtures import task_sizes

    st = _store(store)
    names, of_task = task_datasets(st)
    if level not in ("task", "dataset"):
        raise InvalidArgumentError(f"level = {level!r}; expected 'task' or 'dataset'")
    if table is None:
        w = np.ones(len(names))
    else:
        unknown = sorted(set(table) - set(names))
        missing = [n for n in names if n not in table]
        if unknown or missing:
            raise InvalidArgumentError(
                "the mixture table must name exactly the store's datasets "
                f"({', '.join(names)}); "
                + (f"unknown: {', '.join(unknown)}" if unknown else "")
                + ("; " if unknown and missing else "")
                + (f"missing: {', '.join(missing)}" if missing else "")
            )
        w = np.array([float(table[n]) for n in names])
        bad = [n for n, x in zip(names, w) if not np.isfinite(x) or x < 0]
        if bad:
            raise InvalidArgumentError(
                f"mixture weights must be finite and >= 0; got {[(n, table[n]) for n in bad]}"
            )
        if not (w > 0).any():
            raise InvalidArgumentError("every dataset has weight 0")
    sizes = task_sizes(st.episode_lengths, st.episode_tasks, unit, st.num_tasks).astype(np.float64)
    if level == "task":
        return TaskMixture.temperature(sizes, tau, base_weights=w[of_task])
    if not isinstance(tau, (int, float, np.floating, np.integer)) or isinstance(tau, bool):
        raise InvalidArgumentError(
            f"level='dataset' takes a float tau, got {tau!r}; use level='task' for schedules"
        )
    tau = float(tau)
    if np.isnan(tau) or tau <= 0:
        raise InvalidArgumentError(f"tau must be > 0 (inf: uniform over datasets), got {tau}")
    big = np.bincount(of_task, weights=sizes, minlength=len(names))
    p_d = _temperature(w * big, tau)
    share = np.divide(sizes, big[of_task], out=np.zeros_like(sizes), where=big[of_task] > 0)
    return TaskMixture.weights(p_d[of_task] * share)


def _temperature(x: np.ndarray, tau: float) -> np.ndarray:
    """``x^(1/tau)`` normalised, computed in log space; zeros stay zero."""
    out = np.zeros_like(x, dtype=np.float64)
    pos = x > 0
    if tau == float("inf"):
        out[pos] = 1.0
    else:
        logs = np.log(x[pos]) / tau
        out[pos] = np.exp(logs - logs.max())
    return out / out.sum()


# -- the CLI pieces shared by the importers -------------------------------------------------


def add_common_arguments(p: argparse.ArgumentParser, fmt: str) -> None:
    """Arguments every ``tempsample ingest <format>`` takes (sources, output, naming)."""
    p.add_argument(
        "sources",
        nargs="+",
        metavar="[NAME=]DIR",
        help=f"{fmt} dataset directories; NAME= sets the dataset name (task namespace)",
    )
    p.add_argument("--out", required=True, help="store directory to create")
    p.add_argument(
        "--dataset-name",
        action="append",
        default=None,
        metavar="NAME",
        help="dataset name of each source in order (repeat once per DIR; default: from the "
        "source's metadata or directory)",
    )
    p.add_argument(
        "--add",
        action="append",
        default=[],
        metavar="FORMAT:[NAME=]DIR",
        help="also ingest a source of another format into the same store, e.g. "
        "--add rlds:bridge=/data/bridge/0.1.0 (repeatable)",
    )
    p.add_argument(
        "--features",
        default=None,
        help="'all', 'common' (default with several sources) or a comma list of features",
    )
    p.add_argument(
        "--no-namespace",
        action="store_true",
        help="do not prefix task names with '<dataset>/'",
    )
    p.add_argument("--task", default=None, help="task of episodes whose source names none")
    p.add_argument("--max-episodes", type=int, default=None, help="ingest at most N per source")
    p.add_argument("--shard-mib", type=int, default=256, help="target shard size in MiB")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    p.add_argument("--allow-nan", action="store_true", help="keep NaN/inf in float features")
    p.add_argument("--no-fsync", action="store_true", help="skip fsync (scratch data only)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_parallel_arguments(p)


def add_parallel_arguments(p: argparse.ArgumentParser) -> None:
    """``--workers`` and the options of a parallel ingest (tempsample_rs.ingest.parts)."""
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="ingest the sources' units (TFRecord, data or MCAP files) into parts with N "
        "processes, then assemble them; the store is the same for every N",
    )
    p.add_argument(
        "--unit-mib",
        type=float,
        default=64,
        help="with --workers: least source MiB per unit (consecutive files are grouped)",
    )
    p.add_argument(
        "--parts-dir",
        default=None,
        help="with --workers: where the parts go (default: <out>.parts); a rerun resumes there",
    )
    p.add_argument(
        "--keep-parts", action="store_true", help="with --workers: keep the parts afterwards"
    )
    p.add_argument(
        "--slice",
        default=None,
        metavar="I/N",
        help="job arrays: ingest only units k with k %% N == I into --parts-dir (shared "
        "storage) and stop; run 'tempsample assemble --parts-dir DIR --out OUT' once every "
        "slice is done",
    )


def parse_slice(spec: Optional[str]) -> Optional[Tuple[int, int]]:
    """``"I/N"`` (``--slice``) as ``(I, N)``."""
    if spec is None:
        return None
    i, sep, n = spec.partition("/")
    try:
        out = (int(i), int(n))
    except ValueError:
        out = (-1, 0)
    if not sep or out[1] < 1 or not 0 <= out[0] < out[1]:
        raise IngestError(f"--slice {spec!r}: expected I/N with 0 <= I < N, e.g. 0/8")
    return out


def _split_source(spec: str) -> Tuple[Optional[str], str]:
    name, sep, path = spec.partition("=")
    if sep and name and "/" not in name and not os.path.exists(spec):
        return name, path
    return None, spec


def run_cli(
    args: argparse.Namespace,
    fmt: str,
    open_reader: Callable[[str, Optional[str], argparse.Namespace], SourceReader],
) -> int:
    """Runs ``tempsample ingest <fmt>``: builds readers for the sources and ``--add``, writes
    the store, prints the report. Returns the exit status."""
    import importlib

    specs: List[Tuple[str, Optional[str], str]] = [(fmt, *_split_source(s)) for s in args.sources]
    for extra in args.add:
        other, sep, rest = extra.partition(":")
        if not sep or not rest:
            raise IngestError(f"--add {extra!r}: expected FORMAT:[NAME=]DIR, e.g. rlds:bridge=DIR")
        specs.append((other, *_split_source(rest)))
    names = args.dataset_name or []
    if len(names) > len(specs):
        raise IngestError(f"{len(names)} --dataset-name values for {len(specs)} sources")
    readers: List[SourceReader] = []
    for i, (f, name, path) in enumerate(specs):
        if i < len(names):
            name = names[i]
        if f == fmt:
            readers.append(open_reader(path, name, args))
        else:
            try:
                module = importlib.import_module(f"tempsample_rs.ingest.{f}")
            except ModuleNotFoundError:
                raise IngestError(f"--add: unknown format {f!r} (lerobot or rlds)") from None
            if not hasattr(module, "open_reader"):
                raise IngestError(f"--add: format {f!r} cannot be combined")
            readers.append(module.open_reader(path, name, args))
    if args.features in (None, "all", "common"):
        features: Union[None, str, List[str]] = args.features
    else:
        features = [f.strip() for f in args.features.split(",") if f.strip()]
    options: Dict[str, Any] = dict(
        features=features,
        namespace=not args.no_namespace,
        shard_bytes=int(args.shard_mib) << 20,
        overwrite=args.overwrite,
        allow_nan=args.allow_nan,
        fsync=not args.no_fsync,
        progress=not args.no_progress,
    )
    unit_slice = parse_slice(getattr(args, "slice", None))
    if getattr(args, "workers", None) is not None or unit_slice is not None:
        from tempsample_rs.ingest.parts import ingest_parallel

        report = ingest_parallel(
            readers,
            args.out,
            workers=args.workers or 1,
            unit_bytes=max(1, int(args.unit_mib * 2**20)),
            parts_dir=args.parts_dir,
            keep_parts=args.keep_parts,
            unit_slice=unit_slice,
            **options,
        )
        if report is None:  # one slice of a job array: no store yet
            return 0
    else:
        report = ingest_sources(readers, args.out, **options)
    if args.json:
        print(
            json.dumps(
                {
                    "path": str(report.path),
                    "num_episodes": report.num_episodes,
                    "num_frames": report.num_frames,
                    "num_tasks": report.num_tasks,
                    "features": report.features,
                    "sources": report.sources,
                },
                indent=2,
            )
        )
    else:
        print(report.summary())
    return 0
