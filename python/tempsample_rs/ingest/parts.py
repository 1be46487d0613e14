"""Parallel ingest: sources split into units, one part store per unit, then one assemble.

``tempsample ingest lerobot|rlds|mcap ... --workers N`` (and :func:`ingest_parallel`,
:func:`ingest_mcap_parallel`) split every source into *units* and ingest each unit into its own
part store in a process pool; :func:`~tempsample_rs.assemble.assemble_stores` then links the
parts' shards into the final store.

- **Units** are runs of consecutive source files: TFRecord files (RLDS), data files (LeRobot;
  in v2 one per episode) or MCAP files, grouped in order until a unit holds at least
  ``unit_bytes`` of source files (``--unit-mib``, default 64). The plan depends on the sources
  and ``unit_bytes`` only, never on the number of workers, so the final store (its episode
  table, shards and values) is the same for every N. Episodes stay in source order.
- **Parts** are written under ``parts_dir`` (default ``<out>.parts``, beside the output so
  that hard links work), each with a ``.json`` note of its unit. A run that is killed leaves
  the finished parts; the next run with the same plan reuses them and ingests the rest. After
  the assemble the parts directory is removed (``keep_parts=True`` keeps it).
- The parts of one source are joined back into one ``sources.json`` row; the result equals a
  single-process ingest episode for episode and value for value (statistics: to float64
  rounding, see :mod:`tempsample_rs.assemble`).

The same functions drive other engines: :func:`plan_units` and :func:`ingest_unit` are what
``examples/ingest_ray.py`` runs as Ray tasks.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

from tempsample_rs.errors import IngestError, InvalidArgumentError

__all__ = [
    "DEFAULT_UNIT_BYTES",
    "Unit",
    "assemble_parts",
    "default_parts_dir",
    "dropped_reasons",
    "ingest_mcap_parallel",
    "ingest_parallel",
    "ingest_unit",
    "plan_units",
    "resolve_schema",
]

#: Default least source bytes of one unit.
DEFAULT_UNIT_BYTES = 64 << 20

PathLike = Union[str, "os.PathLike[str]"]
_PLAN_FILE = "plan.json"


@dataclasses.dataclass
class Unit:
    """One unit of a parallel ingest.

    Attributes:
        source: Position of its source among the readers.
        index: Its position among its source's units.
        count: Units of that source.
        items: Positions in the reader's ``units()`` list.
        keys: The files (paths relative to the source) it reads.
        num_bytes: Their total size.
    """

    source: int
    index: int
    count: int
    items: List[int]
    keys: List[str]
    num_bytes: int


def _group(sizes: Sequence[int], unit_bytes: int) -> List[List[int]]:
    """Consecutive runs of items, each closed once it holds >= ``unit_bytes``."""
    groups: List[List[int]] = []
    acc = unit_bytes
    for i, size in enumerate(sizes):
        if acc >= unit_bytes:
            groups.append([])
            acc = 0
        groups[-1].append(i)
        acc += int(size)
    return groups


def plan_units(readers: Sequence[Any], unit_bytes: int = DEFAULT_UNIT_BYTES) -> List[Unit]:
    """The units of every reader, in ingest order (source by source)."""
    if not isinstance(unit_bytes, int) or unit_bytes <= 0:
        raise InvalidArgumentError(f"unit_bytes must be an int > 0, got {unit_bytes!r}")
    out: List[Unit] = []
    for si, reader in enumerate(readers):
        if not hasattr(reader, "units"):
            raise IngestError(f"source {reader.name!r} ({reader.path}) cannot be split into units")
        items = reader.units()
        groups = _group([size for _, size in items], unit_bytes)
        for k, g in enumerate(groups):
            out.append(
                Unit(
                    source=si,
                    index=k,
                    count=len(groups),
                    items=g,
                    keys=[items[i][0] for i in g],
                    num_bytes=sum(items[i][1] for i in g),
                )
            )
    return out


def resolve_schema(
    readers: Sequence[Any], features: Union[None, str, Sequence[str]] = None
) -> Dict[str, Dict[str, Any]]:
    """The store schema of ``readers`` under ``features`` (as ``ingest_sources`` resolves it):
    plan it once, then pass ``list(schema)`` to every :func:`ingest_unit`."""
    from tempsample_rs.ingest.combine import _resolve_features

    return _resolve_features(readers, features)


def dropped_reasons(
    readers: Sequence[Any], schema: Mapping[str, Any], features: Union[None, str, Sequence[str]]
) -> List[Dict[str, str]]:
    """Per reader: why each of its features outside ``schema`` is not in the store."""
    from tempsample_rs.ingest.combine import _dropped_reason

    return [
        {f: _dropped_reason(f, r, readers, features) for f in r.features if f not in schema}
        for r in readers
    ]


def _silent(msg: str) -> None:
    pass


def ingest_unit(
    reader: Any,
    unit: Unit,
    part: PathLike,
    *,
    features: Sequence[str],
    namespace: bool = True,
    shard_bytes: Optional[int] = None,
    allow_nan: bool = False,
    fsync: bool = True,
    dropped_why: Optional[Mapping[str, str]] = None,
) -> Optional[Dict[str, Any]]:
    """Ingests ``unit`` of ``reader`` (the whole source's reader) into the part store
    ``part`` (replacing whatever is there). Returns ``{"episodes", "frames",
    "cpu_seconds"}`` (the CPU time of this call), or ``None``
    when the unit holds no episode (no part is written then). ``dropped_why``: why the
    features of ``reader`` outside ``features`` were dropped, in the whole ingest's terms
    (:func:`dropped_reasons`), for ``sources.json``."""
    from tempsample_rs.ingest.combine import ingest_sources

    cpu0 = time.process_time()
    sub = reader.unit_reader(unit.items, unit.index, unit.count)
    if dropped_why is not None:
        sub.unit["dropped_why"] = dict(dropped_why)
    counted = _Counting(sub)
    try:
        report = ingest_sources(
            [counted],  # type: ignore[list-item]
            part,
            features=list(features),
            namespace=namespace,
            shard_bytes=shard_bytes,
            overwrite=True,
            allow_nan=allow_nan,
            fsync=fsync,
            progress=False,
            log=_silent,
        )
    except IngestError:
        if counted.exhausted and counted.yielded == 0:
            return None  # the unit holds no episode (an empty TFRecord file)
        raise
    return {
        "episodes": report.num_episodes,
        "frames": report.num_frames,
        "cpu_seconds": time.process_time() - cpu0,
    }


class _Counting:
    """A reader that counts the episodes it yields (an empty unit is not an error)."""

    def __init__(self, reader: Any) -> None:
        self._reader = reader
        self.yielded = 0
        self.exhausted = False  # the source's iterator ended without an error

    def __getattr__(self, name: str) -> Any:
        return getattr(self._reader, name)

    def episodes(self) -> Any:
        for ep in self._reader.episodes():
            self.yielded += 1
            yield ep
        self.exhausted = True


def default_parts_dir(out: PathLike) -> Path:
    """``<out>.parts``: beside the output, so the parts' shards can be hard-linked into it."""
    p = Path(out)
    return p.with_name(p.name + ".parts")


class _PartsDir:
    """The parts directory of one plan: reuses finished parts of an earlier run of the same
    plan, and starts over when the plan differs."""

    def __init__(self, root: Path, plan: Dict[str, Any]) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        plan_path = root / _PLAN_FILE
        old = None
        if plan_path.exists():
            try:
                old = json.loads(plan_path.read_text())
            except (OSError, ValueError):
                old = None
        elif any(root.iterdir()):
            raise IngestError(
                f"{root}: parts directory holds files but no {_PLAN_FILE}; it is not a parts "
                "directory of tempsample ingest (pass another --parts-dir)"
            )
        if old != plan:
            for entry in root.iterdir():
                if entry.name.startswith("part-"):
                    if entry.is_dir():
                        shutil.rmtree(entry)
                    else:
                        entry.unlink()
            tmp = plan_path.with_name(_PLAN_FILE + ".tmp")
            tmp.write_text(json.dumps(plan, indent=1))
            os.replace(tmp, plan_path)

    def part(self, k: int) -> Path:
        return self.root / f"part-{k:06d}"

    def done(self, k: int) -> Optional[Dict[str, Any]]:
        """The result of a finished part ``k`` (``None``: not finished)."""
        note = self.root / f"part-{k:06d}.json"
        if not note.exists():
            return None
        try:
            result = json.loads(note.read_text())
        except (OSError, ValueError):
            return None
        if result.get("empty"):
            return result
        from tempsample_rs.errors import StoreError
        from tempsample_rs.store import Store

        try:
            Store.open(self.part(k))
        except StoreError:
            return None
        return result

    def finish(self, k: int, result: Optional[Dict[str, Any]]) -> None:
        note = self.root / f"part-{k:06d}.json"
        tmp = note.with_name(note.name + ".tmp")
        tmp.write_text(json.dumps(result if result is not None else {"empty": True}))
        os.replace(tmp, note)


def _run_pool(
    jobs: List[Tuple[int, Callable[..., Any], Tuple[Any, ...], Dict[str, Any]]],
    workers: int,
    on_done: Callable[[int, Any], None],
) -> None:
    """Runs ``fn(*args, **kwargs)`` of each job: in this process for one worker, else in a
    pool of ``workers`` processes forked from a fresh single-threaded server process
    (``forkserver``: forking this process is unsafe once the core's threads run; the server
    outlives the pool, so later pools start in milliseconds), or spawned where there is none."""
    if workers == 1 or len(jobs) <= 1:
        for k, fn, args, kwargs in jobs:
            on_done(k, fn(*args, **kwargs))
        return
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["tempsample_rs.ingest.parts", "tempsample_rs.ingest.combine"])
    else:  # pragma: no cover - not Linux/macOS
        ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx) as pool:
        futures = {pool.submit(fn, *args, **kwargs): k for k, fn, args, kwargs in jobs}
        try:
            for fut in concurrent.futures.as_completed(futures):
                try:
                    result = fut.result()
                except concurrent.futures.process.BrokenProcessPool:
                    raise IngestError(
                        "an ingest worker process died (killed, or out of memory); the parts "
                        "finished so far are kept: run the same command again to resume"
                    ) from None
                on_done(futures[fut], result)
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def ingest_parallel(
    readers: Sequence[Any],
    out: PathLike,
    *,
    workers: int = 2,
    unit_bytes: int = DEFAULT_UNIT_BYTES,
    parts_dir: Optional[PathLike] = None,
    keep_parts: bool = False,
    features: Union[None, str, Sequence[str]] = None,
    namespace: bool = True,
    shard_bytes: Optional[int] = None,
    overwrite: bool = False,
    allow_nan: bool = False,
    fsync: bool = True,
    progress: bool = True,
    log: Optional[Callable[[str], None]] = None,
    unit_slice: Optional[Tuple[int, int]] = None,
) -> Any:
    """:func:`~tempsample_rs.ingest.combine.ingest_sources` in parallel: every reader's units
    ingested into parts by ``workers`` processes, then assembled into ``out``.

    Takes the arguments of ``ingest_sources`` plus ``workers``, ``unit_bytes`` (least source
    bytes of one unit), ``parts_dir`` (default ``<out>.parts``) and ``keep_parts``. Returns
    an :class:`~tempsample_rs.ingest.combine.IngestReport`.

    ``unit_slice=(i, n)`` ingests only the units ``k`` with ``k % n == i`` and returns
    ``None`` without assembling: machine ``i`` of a job array of ``n`` runs it with the same
    arguments and a shared ``parts_dir``; :func:`assemble_parts` (``tempsample assemble
    --parts-dir``) then builds the store once every slice is done.

    Raises:
        IngestError: bad input (as ``ingest_sources``), or a worker that died (the finished
            parts are kept; running it again resumes).
    """
    from tempsample_rs.ingest.combine import IngestReport, _tqdm, read_sources

    if not isinstance(workers, int) or workers < 1:
        raise InvalidArgumentError(f"workers must be an int >= 1, got {workers!r}")
    _check_slice(unit_slice)
    if not readers:
        raise InvalidArgumentError("ingest_parallel needs at least one source")
    names = [r.name for r in readers]
    if len(set(names)) != len(names):
        raise IngestError(
            f"two sources have the same dataset name: {names}; give each its own name "
            "(--dataset-name or NAME=DIR)"
        )
    if log is None:

        def log(msg: str) -> None:
            print(msg, file=sys.stderr)

    out = Path(out)
    _check_out(out, overwrite)
    schema = resolve_schema(readers, features)
    for r in readers:
        for feat, why in r.skipped.items():
            log(f"{r.name}: skipping feature {feat!r}: {why}")
    units = plan_units(readers, unit_bytes)
    why = dropped_reasons(readers, schema, features)
    plan = {
        "format": "tempsample-ingest-plan",
        "version": 1,
        "sources": [
            {"name": r.name, "format": r.format, "path": str(Path(r.path).resolve())}
            for r in readers
        ],
        "features": schema,
        "namespace": bool(namespace),
        "shard_bytes": shard_bytes,
        "allow_nan": bool(allow_nan),
        "units": [dataclasses.asdict(u) for u in units],
    }
    pdir = _PartsDir(Path(parts_dir) if parts_dir is not None else default_parts_dir(out), plan)
    results: Dict[int, Optional[Dict[str, Any]]] = {}
    jobs = []
    for k, u in enumerate(units):
        if unit_slice is not None and k % unit_slice[1] != unit_slice[0]:
            continue
        done = pdir.done(k)
        if done is not None:
            results[k] = None if done.get("empty") else done
            continue
        kwargs = {
            "features": list(schema),
            "namespace": namespace,
            "shard_bytes": shard_bytes,
            "allow_nan": allow_nan,
            "fsync": fsync,
            "dropped_why": why[u.source],
        }
        jobs.append((k, ingest_unit, (readers[u.source], u, pdir.part(k)), kwargs))
    if results:
        log(f"resuming: {len(results)} of {len(units)} parts are done in {pdir.root}")
    bar = _tqdm(progress)(
        total=len(results) + len(jobs), initial=len(results), desc="ingest parts", unit="part"
    )

    def on_done(k: int, result: Optional[Dict[str, Any]]) -> None:
        pdir.finish(k, result)
        results[k] = result
        bar.update(1)

    try:
        _run_pool(jobs, workers, on_done)
    finally:
        bar.close()
    if unit_slice is not None:
        log(
            f"slice {unit_slice[0]}/{unit_slice[1]}: {len(results)} of {len(units)} units are in "
            f"{pdir.root}; once every slice is done: tempsample assemble --parts-dir "
            f"{pdir.root} --out {out}"
        )
        return None
    assemble_parts(pdir.root, out, overwrite=overwrite, fsync=fsync, progress=progress)
    if not keep_parts:
        shutil.rmtree(pdir.root)
    from tempsample_rs.store import Store

    store = Store.open(out)
    meta = read_sources(store)
    assert meta is not None  # every part has sidecars
    return IngestReport(
        path=out,
        num_episodes=store.num_episodes,
        num_frames=store.num_frames,
        num_tasks=store.num_tasks,
        features=schema,
        sources=meta["sources"],
    )


def _check_slice(unit_slice: Optional[Tuple[int, int]]) -> None:
    if unit_slice is None:
        return
    i, n = unit_slice
    if not (isinstance(i, int) and isinstance(n, int) and n >= 1 and 0 <= i < n):
        raise InvalidArgumentError(f"unit_slice must be (i, n) with 0 <= i < n, got {unit_slice}")


def assemble_parts(
    parts_dir: PathLike,
    out: PathLike,
    *,
    overwrite: bool = False,
    fsync: bool = True,
    progress: bool = True,
) -> Any:
    """Assembles the finished parts of a parts directory (every slice of a job array done)
    into ``out``, in unit order; returns the :class:`~tempsample_rs.assemble.AssembleReport`.

    Raises:
        IngestError: no plan in ``parts_dir``, units not done yet (named), a source without
            episodes, or a committed store at ``out`` without ``overwrite``.
    """
    from tempsample_rs.assemble import assemble_stores

    root = Path(parts_dir)
    try:
        plan = json.loads((root / _PLAN_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise IngestError(
            f"{root}: no readable {_PLAN_FILE} (not a parts directory): {exc}"
        ) from None
    units = plan.get("units") if "units" in plan else plan.get("mcap")
    if plan.get("format") != "tempsample-ingest-plan" or not isinstance(units, list):
        raise IngestError(f"{root / _PLAN_FILE}: not a tempsample ingest plan")
    pdir = _PartsDir(root, plan)
    done = [pdir.done(k) for k in range(len(units))]
    missing = [k for k, d in enumerate(done) if d is None]
    if missing:
        raise IngestError(
            f"{root}: {len(missing)} of {len(units)} units are not done yet (units "
            f"{', '.join(map(str, missing[:8]))}{', ...' if len(missing) > 8 else ''}); run the "
            "slices that hold them (the same ingest command with its --slice) first"
        )
    for si, src in enumerate(plan.get("sources", [])):
        if all(done[k].get("empty") for k, u in enumerate(units) if u["source"] == si):
            raise IngestError(f"source {src['name']!r} ({src['path']}) holds no episodes")
    parts = [pdir.part(k) for k, d in enumerate(done) if not d.get("empty")]
    if not parts:
        raise IngestError(f"{root}: every unit is empty (no episodes to assemble)")
    _check_out(Path(out), overwrite)
    # A committed store at `out` was refused above unless overwrite; what is left there is an
    # earlier run's uncommitted leftovers, which may go.
    return assemble_stores(
        parts, out, features="all", overwrite=True, fsync=fsync, progress=progress
    )


def _check_out(out: Path, overwrite: bool) -> None:
    if (out / "manifest.json").exists() and not overwrite:
        raise IngestError(
            f"{out}: already holds a store (manifest.json); pass --overwrite to replace it"
        )


# -- MCAP ------------------------------------------------------------------------------------


def _mcap_unit(
    paths: List[str],
    part: str,
    raw: Dict[str, Any],
    task: Optional[str],
    strict: bool,
    shard_bytes: Optional[int],
) -> Dict[str, Any]:
    from tempsample_rs.ingest.mcap import ingest_mcap

    try:
        s = ingest_mcap(
            paths,
            part,
            raw,
            task=task,
            strict=strict,
            overwrite=True,
            progress=False,
            shard_bytes=shard_bytes,
        )
    except IngestError as exc:
        if strict or (Path(part) / "manifest.json").exists():
            raise
        # Not one file of the unit was readable: no part, every file skipped.
        return {"empty": True, "skipped": [[p, str(exc)] for p in paths], "tasks": {}}
    return {
        "episodes": s.episodes,
        "frames": s.frames,
        "tasks": s.tasks,
        "skipped": [list(x) for x in s.skipped],
    }


def ingest_mcap_parallel(
    inputs: Union[PathLike, Sequence[PathLike]],
    out: PathLike,
    mapping: Union[None, str, PathLike, Mapping[str, Any]] = None,
    *,
    workers: int = 2,
    unit_bytes: int = DEFAULT_UNIT_BYTES,
    parts_dir: Optional[PathLike] = None,
    keep_parts: bool = False,
    hz: Optional[float] = None,
    max_gap: Optional[float] = None,
    task: Optional[str] = None,
    strict: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    shard_bytes: Optional[int] = None,
    unit_slice: Optional[Tuple[int, int]] = None,
) -> Any:
    """:func:`~tempsample_rs.ingest.mcap.ingest_mcap` in parallel: runs of MCAP files (at
    least ``unit_bytes`` each) ingested into parts by ``workers`` processes, then assembled.

    The same store as ``ingest_mcap`` for every ``workers``, with one difference: files whose
    per-frame shapes differ from the first readable file *of their unit* are not skipped but
    make the assemble fail with a ``SchemaError`` naming the feature. ``unit_slice``: as in
    :func:`ingest_parallel` (returns ``None``; :func:`assemble_parts` finishes).
    """
    from tempsample_rs.ingest.combine import _tqdm
    from tempsample_rs.ingest.mcap import (
        IngestSummary,
        _parse_mapping,
        find_mcap_files,
        load_mapping,
    )

    if not isinstance(workers, int) or workers < 1:
        raise InvalidArgumentError(f"workers must be an int >= 1, got {workers!r}")
    _check_slice(unit_slice)
    t0 = time.perf_counter()
    raw = load_mapping(mapping)
    if hz is not None:
        raw["hz"] = hz
    if max_gap is not None:
        raw["max_gap"] = max_gap
    _parse_mapping(raw, "mapping")  # a bad mapping fails here, not in every worker
    paths = find_mcap_files([inputs] if isinstance(inputs, (str, os.PathLike)) else inputs)
    if not paths:
        raise IngestError(f"no .mcap files in {inputs}")
    out = Path(out)
    _check_out(out, overwrite)
    groups = _group([os.path.getsize(p) for p in paths], unit_bytes)
    plan = {
        "format": "tempsample-ingest-plan",
        "version": 1,
        "mcap": [[os.path.abspath(paths[i]) for i in g] for g in groups],
        "mapping": raw,
        "task": task,
        "strict": strict,
        "shard_bytes": shard_bytes,
    }
    pdir = _PartsDir(Path(parts_dir) if parts_dir is not None else default_parts_dir(out), plan)
    results: Dict[int, Dict[str, Any]] = {}
    jobs = []
    for k, g in enumerate(groups):
        if unit_slice is not None and k % unit_slice[1] != unit_slice[0]:
            continue
        done = pdir.done(k)
        if done is not None:
            results[k] = done
            continue
        args = ([paths[i] for i in g], str(pdir.part(k)), raw, task, strict, shard_bytes)
        jobs.append((k, _mcap_unit, args, {}))
    bar = _tqdm(progress)(
        total=len(results) + len(jobs), initial=len(results), desc="ingest parts", unit="part"
    )

    def on_done(k: int, result: Dict[str, Any]) -> None:
        pdir.finish(k, result)
        results[k] = result
        bar.update(1)

    try:
        _run_pool(jobs, workers, on_done)
    finally:
        bar.close()
    if unit_slice is not None:
        print(
            f"slice {unit_slice[0]}/{unit_slice[1]}: {len(results)} of {len(groups)} units are "
            f"in {pdir.root}; once every slice is done: tempsample assemble --parts-dir "
            f"{pdir.root} --out {out}",
            file=sys.stderr,
        )
        return None
    summary = IngestSummary(store=os.fspath(out), files=len(paths))
    for k in range(len(groups)):
        r = results[k]
        summary.skipped += [(p, why) for p, why in r.get("skipped", [])]
        if r.get("empty"):
            continue
        summary.episodes += int(r["episodes"])
        summary.frames += int(r["frames"])
        for t, n in r["tasks"].items():
            summary.tasks[t] = summary.tasks.get(t, 0) + int(n)
    if all(results[k].get("empty") for k in range(len(groups))):
        reasons = "; ".join(r for _, r in summary.skipped[:3])
        raise IngestError(f"none of the {len(paths)} MCAP files could be read: {reasons}")
    assemble_parts(pdir.root, out, overwrite=overwrite, progress=progress)
    if not keep_parts:
        shutil.rmtree(pdir.root)
    summary.seconds = time.perf_counter() - t0
    return summary
