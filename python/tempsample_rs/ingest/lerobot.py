"""``tempsample ingest lerobot``: LeRobot dataset directories (v2.x and v3.0) into a store.

Reads the dataset with pyarrow only (no ``lerobot`` install):

- ``meta/info.json``: ``codebase_version``, ``fps``, ``features`` (dtype, shape, names),
  ``data_path`` template, ``chunks_size``, ``total_episodes`` / ``total_frames``.
- v2.x: ``meta/episodes.jsonl`` (``episode_index``, ``tasks``, ``length``),
  ``meta/tasks.jsonl`` (``task_index``, ``task``) and one parquet file per episode,
  ``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet``.
- v3.0: ``meta/episodes/chunk-*/file-*.parquet`` (``episode_index``, ``length``, ``tasks``,
  ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``, ``dataset_to_index``),
  ``meta/tasks.parquet`` (task strings with ``task_index``) and data files
  ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`` holding many episodes.

Episodes keep ``episode_index`` order (the store renumbers them 0, 1, ...; the source number is
kept in the ``source_episodes.npy`` sidecar). Each episode's task is the task string of its
first frame's ``task_index``; numeric features keep their info.json dtype and shape (scalar
columns become shape ``[1]``, as info.json declares them). ``video`` and ``image`` features are
listed and skipped until a decoder exists. Checks: ``frame_index`` runs 0..T-1 in every
episode, lengths agree with the episodes metadata (and ``index`` with
``dataset_from_index``/``dataset_to_index``), every row has its info.json shape, and the totals
agree with info.json. A failure raises :class:`~tempsample_rs.IngestError` naming the file, the
episode and the field.

Example::

    tempsample ingest lerobot data/aloha_sim_insertion --out stores/aloha
    tempsample ingest lerobot aloha=data/aloha pusht=data/pusht --out stores/mix
"""

from __future__ import annotations

import argparse
import copy
import math
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from tempsample_rs.errors import IngestError
from tempsample_rs.extras import require
from tempsample_rs.ingest.combine import SourceEpisode, add_common_arguments, run_cli
from tempsample_rs.ingest.guard import guard_episodes, guard_init
from tempsample_rs.jsonfile import open_regular, parse_json, read_json
from tempsample_rs.store import DTYPES

__all__ = ["LeRobotReader", "add_parser", "array_from_arrow", "open_reader", "run"]

#: Columns the store regenerates itself; never imported as features.
META_COLUMNS = ("index", "episode_index", "frame_index", "task_index")
_NUMERIC = frozenset(DTYPES)
_V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
_V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def _pa() -> Any:
    pa = require("pyarrow", "reading LeRobot datasets")
    require("pyarrow.compute", "reading LeRobot datasets")
    require("pyarrow.parquet", "reading LeRobot datasets")
    return pa


def _load_json(path: Path) -> Any:
    try:
        return read_json(path, IngestError)
    except FileNotFoundError:
        raise IngestError(f"{path}: file not found (is this a LeRobot dataset?)") from None


def _load_jsonl(path: Path) -> List[Dict[str, Any]]:
    rows = []
    try:
        with open_regular(path, IngestError) as f:
            data = f.read()
    except FileNotFoundError:
        raise IngestError(f"{path}: file not found") from None
    except OSError as exc:
        raise IngestError(f"{path}: cannot read: {exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise IngestError(f"{path}: not UTF-8 text: {exc}") from None
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        row = parse_json(line, f"{path}:{i}", IngestError)
        if not isinstance(row, dict):
            raise IngestError(f"{path}:{i}: expected a JSON object, got {row!r}")
        rows.append(row)
    return rows


def _read_parquet(path: Path, columns: Optional[List[str]] = None) -> Any:
    pa = _pa()
    try:
        return pa.parquet.read_table(path, columns=columns)
    except FileNotFoundError:
        raise IngestError(f"{path}: file not found") from None
    except (OSError, pa.ArrowException) as exc:
        raise IngestError(f"{path}: cannot read parquet: {exc}") from None


def array_from_arrow(column: Any, shape: List[int], dtype: str, where: Any) -> np.ndarray:
    """Converts an arrow column of ``N`` rows to a numpy array ``[N, *shape]`` of ``dtype``.

    Rows may be scalars (``shape`` ``[]`` or ``[1]``), lists, fixed-size lists or nested lists
    (HF ``Array2D``/``Array3D`` storage). Every row must hold exactly ``shape`` values, no
    nulls, and values that ``dtype`` represents (ints are range-checked, bools must be 0/1).

    Args:
        column: ``pyarrow.Array`` or ``ChunkedArray``.
        shape: Per-row shape from info.json.
        dtype: numpy dtype name from info.json.
        where: ``where(row) -> str`` describing a row for error messages (file, episode, field).
    """
    pa = _pa()
    pc = pa.compute
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    dims = [int(d) for d in shape]
    values = arr
    level = 0
    while (
        pa.types.is_list(values.type)
        or pa.types.is_large_list(values.type)
        or pa.types.is_fixed_size_list(values.type)
    ):
        if values.null_count:
            bad = int(np.flatnonzero(values.is_null().to_numpy(zero_copy_only=False))[0])
            raise IngestError(f"{where(bad // max(math.prod(dims[:level]), 1))}: null value")
        lengths = pc.list_value_length(values).to_numpy(zero_copy_only=False)
        rest = dims[level:] if dims else [1]
        last = not (
            pa.types.is_list(values.type.value_type)
            or pa.types.is_large_list(values.type.value_type)
            or pa.types.is_fixed_size_list(values.type.value_type)
        )
        if not rest:
            raise IngestError(
                f"{where(0)}: rows are nested {level + 1} levels deep, expected shape {dims}"
            )
        want = math.prod(rest) if last else rest[0]
        wrong = np.flatnonzero(lengths != want)
        if wrong.size:
            i = int(wrong[0])
            row = i // max(math.prod(dims[:level]), 1)
            raise IngestError(
                f"{where(row)}: row holds {int(lengths[i])} values at depth {level}, expected "
                f"{want} (shape {dims} in meta/info.json)"
            )
        values = values.flatten()
        level += 1
    if level == 0 and math.prod(dims) != 1:
        raise IngestError(f"{where(0)}: column holds scalars, expected shape {dims}")
    if values.null_count:
        bad = int(np.flatnonzero(values.is_null().to_numpy(zero_copy_only=False))[0])
        raise IngestError(f"{where(bad // max(math.prod(dims), 1))}: null value")
    t = values.type
    if not (pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t)):
        raise IngestError(f"{where(0)}: values are {t}, expected numbers ({dtype})")
    src = values.to_numpy(zero_copy_only=False)
    target = np.dtype(dtype)
    if target.kind in "iub" and src.dtype.kind == "f":
        raise IngestError(f"{where(0)}: values are {t}, info.json declares {dtype}")
    if target.kind == "b" and src.dtype.kind != "b":
        not_bool = np.flatnonzero((src != 0) & (src != 1))
        if not_bool.size:
            i = int(not_bool[0])
            raise IngestError(
                f"{where(i // max(math.prod(dims), 1))}: value {src[i]} is not a bool (0/1)"
            )
    out = src.astype(target, copy=False)
    if target.kind in "iu" and src.dtype.kind in "iub" and out.dtype != src.dtype:
        lossy = np.flatnonzero(out.astype(src.dtype) != src)
        if lossy.size:
            i = int(lossy[0])
            raise IngestError(
                f"{where(i // max(math.prod(dims), 1))}: value {src[i]} does not fit {dtype}"
            )
    return np.ascontiguousarray(out).reshape((n, *dims))


class LeRobotReader:
    """Reads one LeRobot dataset directory (v2.0, v2.1 or v3.0).

    Args:
        root: The dataset directory (holding ``meta/`` and ``data/``).
        name: Dataset name (task namespace); default: the directory name.
        task: Task string for episodes whose source names none (default: ``name``).
        max_episodes: Read only the first N episodes (skips the info.json total checks).

    Attributes are those of :class:`~tempsample_rs.ingest.combine.SourceReader`; ``metadata``
    holds ``fps``, ``codebase_version``, ``robot_type``, ``tasks`` and (after reading)
    ``multi_task_episodes``, the source episodes whose frames name more than one task. A
    store has one task per episode, so such an episode is labelled with its first frame's
    task; ``warnings`` (printed by ``tempsample ingest`` and kept in the report) says which
    episodes and how many frames that relabelled.

    Task numbers: the store numbers its tasks by first appearance in episode order (and
    namespaces their names), so its ``task_index`` is generally not LeRobot's (which
    ``modify_tasks`` also renumbers). Each episode reports its source ``task_index``;
    ``sources.json`` keeps the mapping, store task -> LeRobot ``task_index`` values
    (``source_task_index``).
    """

    format = "lerobot"

    @guard_init
    def __init__(
        self,
        root: Any,
        name: Optional[str] = None,
        *,
        task: Optional[str] = None,
        max_episodes: Optional[int] = None,
    ) -> None:
        _pa()
        self.path = Path(root)
        if not self.path.is_dir():
            raise IngestError(f"{self.path}: not a directory")
        self.name = name or self.path.resolve().name
        self._default_task = task or self.name
        self._max = max_episodes
        info_path = self.path / "meta" / "info.json"
        info = _load_json(info_path)
        if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
            raise IngestError(f"{info_path}: missing field 'features'")
        self._info_path = info_path
        self.info = info
        version = str(info.get("codebase_version", ""))
        if version.startswith("v2"):
            self.version = 2
        elif version.startswith("v3"):
            self.version = 3
        elif not version:
            self.version = 3 if (self.path / "meta" / "episodes").is_dir() else 2
        else:
            raise IngestError(
                f"{info_path}: codebase_version {version!r} is not supported (v2.x or v3.x; "
                "convert older datasets with lerobot's conversion scripts)"
            )
        self.features: Dict[str, Dict[str, Any]] = {}
        self.skipped: Dict[str, str] = {}
        for fname, spec in info["features"].items():
            if fname in META_COLUMNS:
                continue
            if not isinstance(spec, dict) or "dtype" not in spec or "shape" not in spec:
                raise IngestError(
                    f"{info_path}: field features.{fname}: expected {{'dtype', 'shape'}}, "
                    f"got {spec!r}"
                )
            dtype = str(spec["dtype"])
            if dtype in ("video", "image"):
                self.skipped[fname] = (
                    f"{dtype} feature {list(spec['shape'])}: no {dtype} decoder yet"
                )
                continue
            if dtype not in _NUMERIC:
                self.skipped[fname] = f"dtype {dtype!r} is not numeric"
                continue
            try:
                shape = [int(d) for d in spec["shape"]]
            except (TypeError, ValueError):
                raise IngestError(
                    f"{info_path}: field features.{fname}.shape: expected ints, "
                    f"got {spec['shape']!r}"
                ) from None
            if any(d <= 0 for d in shape):
                self.skipped[fname] = f"shape {shape} is not fixed"
                continue
            entry: Dict[str, Any] = {"dtype": dtype, "shape": shape}
            if spec.get("names") is not None:
                entry["names"] = spec["names"]
            self.features[fname] = entry
        if not self.features:
            raise IngestError(
                f"{info_path}: no numeric features to import "
                f"(skipped: {', '.join(self.skipped) or '-'})"
            )
        self.tasks = self._load_tasks()
        self._episodes = self._load_episodes()
        if self._max is not None:
            self._episodes = self._episodes[: max(int(self._max), 0)]
        else:
            self._check_totals()
        self.num_episodes: Optional[int] = len(self._episodes)
        self.metadata: Dict[str, Any] = {
            "fps": info.get("fps"),
            "codebase_version": version or None,
            "robot_type": info.get("robot_type"),
            "tasks": {str(k): v for k, v in sorted(self.tasks.items())},
            "multi_task_episodes": [],
        }
        stats = self._load_stats()
        if stats:
            self.metadata["stats"] = stats
        self._relabelled: List[Tuple[int, str, int, int, List[str]]] = []
        self.unit: Optional[Dict[str, Any]] = None  # set on a unit reader (unit_reader)

    @property
    def warnings(self) -> List[str]:
        """What the user must know about the episodes read so far (relabelled tasks)."""
        if not self._relabelled:
            return []
        frames = sum(r[2] for r in self._relabelled)
        shown = "; ".join(
            f"episode {e}: {k} of {n} frames had {', '.join(map(repr, other))}, labelled {task!r}"
            for e, task, k, n, other in self._relabelled[:5]
        )
        more = f"; and {len(self._relabelled) - 5} more" if len(self._relabelled) > 5 else ""
        return [
            f"{self.name}: {len(self._relabelled)} episode(s) change task within the episode "
            f"({frames} frames); a store has one task per episode, so each is labelled with "
            f"its first frame's task: {shown}{more}"
        ]

    # -- metadata --------------------------------------------------------------------------

    def _load_stats(self) -> Dict[str, Dict[str, Any]]:
        """The source's ``meta/stats.json`` for the imported features (LeRobot v3 adds the
        quantiles ``q01`` .. ``q99`` that its QUANTILES / QUANTILE10 normalisation uses),
        kept as it is: the store's own statistics have no quantiles. Entries whose shape is
        not the feature's are left out."""
        path = self.path / "meta" / "stats.json"
        if not path.is_file():
            return {}
        doc = _load_json(path)
        if not isinstance(doc, dict):
            raise IngestError(f"{path}: expected an object of feature -> statistics")
        keys = ("mean", "std", "min", "max", "q01", "q10", "q50", "q90", "q99")
        out: Dict[str, Dict[str, Any]] = {}
        for name, spec in self.features.items():
            entry = doc.get(name)
            if not isinstance(entry, dict):
                continue
            kept: Dict[str, Any] = {}
            for key in keys:
                if key not in entry:
                    continue
                try:
                    value = np.asarray(entry[key], dtype=np.float64)
                except (TypeError, ValueError):
                    continue
                if list(value.shape) == list(spec["shape"]):
                    kept[key] = value.tolist()
            count = entry.get("count")
            if isinstance(count, list) and len(count) == 1:
                count = count[0]
            if isinstance(count, int) and not isinstance(count, bool):
                kept["count"] = count
            if kept:
                out[name] = kept
        return out

    def _load_tasks(self) -> Dict[int, str]:
        meta = self.path / "meta"
        jsonl, parquet = meta / "tasks.jsonl", meta / "tasks.parquet"
        out: Dict[int, str] = {}
        if jsonl.exists():
            for i, row in enumerate(_load_jsonl(jsonl), 1):
                if "task_index" not in row or "task" not in row:
                    raise IngestError(f"{jsonl}:{i}: missing field 'task_index' or 'task'")
                out[int(row["task_index"])] = str(row["task"])
            return out
        if parquet.exists():
            table = _read_parquet(parquet)
            cols = table.column_names
            if "task_index" not in cols:
                raise IngestError(f"{parquet}: missing column 'task_index'")
            text_col = next(
                (c for c in ("task", "__index_level_0__") if c in cols),
                None,
            )
            if text_col is None:
                pandas_meta = table.schema.pandas_metadata or {}
                idx = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
                text_col = idx[0] if idx and idx[0] in cols else None
            if text_col is None:
                raise IngestError(f"{parquet}: no task string column ('task' or the index)")
            for ti, text in zip(
                table.column("task_index").to_pylist(), table.column(text_col).to_pylist()
            ):
                out[int(ti)] = str(text)
            return out
        return out  # no tasks file: episodes fall back to their 'tasks' or the default task

    def _load_episodes(self) -> List[Dict[str, Any]]:
        meta = self.path / "meta"
        if self.version == 2:
            path = meta / "episodes.jsonl"
            rows = _load_jsonl(path)
            for i, row in enumerate(rows, 1):
                for field in ("episode_index", "length"):
                    if field not in row:
                        raise IngestError(f"{path}:{i}: missing field {field!r}")
                row["_meta"] = f"{path}:{i}"
        else:
            files = sorted((meta / "episodes").glob("**/*.parquet"))
            if not files:
                raise IngestError(f"{meta / 'episodes'}: no episodes parquet files")
            rows = []
            wanted = [
                "episode_index",
                "length",
                "tasks",
                "data/chunk_index",
                "data/file_index",
                "dataset_from_index",
                "dataset_to_index",
            ]
            for f in files:
                schema_names = _pa().parquet.read_schema(f).names
                for need in ("episode_index", "length", "data/chunk_index", "data/file_index"):
                    if need not in schema_names:
                        raise IngestError(f"{f}: missing column {need!r}")
                table = _read_parquet(f, [c for c in wanted if c in schema_names])
                for j, row in enumerate(table.to_pylist()):
                    row["_meta"] = f"{f} row {j}"
                    rows.append(row)
        rows.sort(key=lambda r: int(r["episode_index"]))
        seen = set()
        for r in rows:
            e = int(r["episode_index"])
            if e in seen:
                raise IngestError(f"{r['_meta']}: episode {e} listed twice (field episode_index)")
            seen.add(e)
            if int(r["length"]) <= 0:
                raise IngestError(f"{r['_meta']}: episode {e}: field length = {r['length']}")
        return rows

    def _check_totals(self) -> None:
        info = self.info
        n_ep, n_fr = len(self._episodes), sum(int(r["length"]) for r in self._episodes)
        for field, have in (("total_episodes", n_ep), ("total_frames", n_fr)):
            if field in info and int(info[field]) != have:
                raise IngestError(
                    f"{self._info_path}: field {field} = {info[field]}, but the episodes "
                    f"metadata lists {have}"
                )

    # -- data ------------------------------------------------------------------------------

    def _data_path(self, row: Dict[str, Any]) -> Path:
        template = self.info.get("data_path") or (
            _V2_DATA_PATH if self.version == 2 else _V3_DATA_PATH
        )
        e = int(row["episode_index"])
        chunks = int(self.info.get("chunks_size") or 1000)
        keys = {
            "episode_index": e,
            "episode_chunk": e // chunks,
            "chunk_index": int(row.get("data/chunk_index", e // chunks) or 0),
            "file_index": int(row.get("data/file_index", 0) or 0),
        }
        try:
            return self.path / template.format(**keys)
        except (KeyError, IndexError, ValueError) as exc:
            raise IngestError(
                f"{self._info_path}: field data_path {template!r} cannot be filled: {exc}"
            ) from None

    def _read_file(self, path: Path) -> Tuple[Dict[str, np.ndarray], Dict[str, np.ndarray]]:
        """(features, meta columns) of a whole data file, as numpy arrays."""
        pa = _pa()
        try:
            names = pa.parquet.read_schema(path).names
        except FileNotFoundError:
            raise IngestError(f"{path}: data file not found") from None
        except (OSError, pa.ArrowException) as exc:
            raise IngestError(f"{path}: cannot read parquet: {exc}") from None
        for fname in self.features:
            if fname not in names:
                raise IngestError(f"{path}: missing column {fname!r} (declared in info.json)")
        if "frame_index" not in names:
            raise IngestError(f"{path}: missing column 'frame_index'")
        if self.version == 3 and "episode_index" not in names:
            raise IngestError(f"{path}: missing column 'episode_index'")
        meta_cols = [c for c in META_COLUMNS if c in names]
        table = _read_parquet(path, [*self.features, *meta_cols])
        meta: Dict[str, np.ndarray] = {}
        for c in meta_cols:
            meta[c] = array_from_arrow(
                table.column(c), [], "int64", lambda r, c=c: f"{path}: row {r}: field {c!r}"
            )
        ep_col = meta.get("episode_index")

        def where_for(fname: str) -> Any:
            def where(row: int) -> str:
                ep = (
                    f"episode {int(ep_col[row])}, "
                    if ep_col is not None and row < len(ep_col)
                    else ""
                )
                return f"{path}: {ep}row {row}: field {fname!r}"

            return where

        data = {
            fname: array_from_arrow(
                table.column(fname), spec["shape"], spec["dtype"], where_for(fname)
            )
            for fname, spec in self.features.items()
        }
        return data, meta

    @guard_episodes
    def episodes(self) -> Iterator[SourceEpisode]:
        """Yields the episodes in ``episode_index`` order (see the module docstring)."""
        cached: Optional[Tuple[Path, Dict[str, np.ndarray], Dict[str, np.ndarray]]] = None
        multi = self.metadata["multi_task_episodes"]
        multi.clear()
        self._relabelled = []
        for row in self._episodes:
            e = int(row["episode_index"])
            length = int(row["length"])
            path = self._data_path(row)
            self.reading = path
            if cached is None or cached[0] != path:
                cached = (path, *self._read_file(path))
            _, data, meta = cached
            if self.version == 3:
                rows = np.flatnonzero(meta["episode_index"] == e)
                if rows.size == 0:
                    raise IngestError(
                        f"{path}: episode {e}: no rows with this episode_index "
                        f"(listed in {row['_meta']})"
                    )
                lo, hi = int(rows[0]), int(rows[-1]) + 1
                if hi - lo != rows.size:
                    raise IngestError(
                        f"{path}: episode {e}: rows are not contiguous (field episode_index)"
                    )
            else:
                lo, hi = 0, len(meta["frame_index"])
                if "episode_index" in meta:
                    bad = np.flatnonzero(meta["episode_index"] != e)
                    if bad.size:
                        raise IngestError(
                            f"{path}: episode {e}: row {int(bad[0])} has field episode_index = "
                            f"{int(meta['episode_index'][bad[0]])}"
                        )
            if hi - lo != length:
                raise IngestError(
                    f"{path}: episode {e}: {hi - lo} rows, but field length = {length} in "
                    f"{row['_meta']}"
                )
            frame_index = meta["frame_index"][lo:hi]
            bad = np.flatnonzero(frame_index != np.arange(length))
            if bad.size:
                i = int(bad[0])
                raise IngestError(
                    f"{path}: episode {e}: field frame_index is {int(frame_index[i])} at row "
                    f"{lo + i}, expected {i} (frame_index must run 0..{length - 1})"
                )
            if "index" in meta:
                index = meta["index"][lo:hi]
                start = row.get("dataset_from_index")
                start = int(index[0]) if start is None else int(start)
                bad = np.flatnonzero(index != np.arange(start, start + length))
                if bad.size:
                    i = int(bad[0])
                    raise IngestError(
                        f"{path}: episode {e}: field index is {int(index[i])} at row {lo + i}, "
                        f"expected {start + i} (dataset_from_index {start})"
                    )
                stop = row.get("dataset_to_index")
                if stop is not None and int(stop) - start != length:
                    raise IngestError(
                        f"{row['_meta']}: episode {e}: dataset_to_index - dataset_from_index = "
                        f"{int(stop) - start}, but field length = {length}"
                    )
            task = self._task(row, meta, lo, hi, path, e)
            source_task = int(meta["task_index"][lo]) if "task_index" in meta else None
            if "task_index" in meta and (meta["task_index"][lo:hi] != meta["task_index"][lo]).any():
                multi.append(e)
                others = meta["task_index"][lo:hi]
                changed = others != others[0]
                other = [
                    self.tasks.get(int(t), f"task_index {int(t)}")
                    for t in np.unique(others[changed])
                ]
                self._relabelled.append((e, task, int(changed.sum()), length, other))
            yield SourceEpisode(
                task=task,
                instruction=task,
                data={k: v[lo:hi] for k, v in data.items()},
                source_index=e,
                source_task_index=source_task,
            )

    def _task(
        self, row: Dict[str, Any], meta: Dict[str, np.ndarray], lo: int, hi: int, path: Path, e: int
    ) -> str:
        if "task_index" in meta:
            ti = int(meta["task_index"][lo])
            if ti in self.tasks:
                return self.tasks[ti]
            if self.tasks:
                raise IngestError(
                    f"{path}: episode {e}: field task_index = {ti} is not in the tasks file "
                    f"(known: {sorted(self.tasks)})"
                )
        listed = row.get("tasks")
        if isinstance(listed, (list, tuple)) and listed:
            return str(listed[0])
        if isinstance(listed, str) and listed:
            return listed
        return self._default_task

    # -- units of a parallel ingest (tempsample_rs.ingest.parts) ---------------------------

    def _runs(self) -> List[Tuple[Path, List[int]]]:
        """Runs of consecutive episodes (positions in ``_episodes``) that share a data file."""
        runs: List[Tuple[Path, List[int]]] = []
        for i, row in enumerate(self._episodes):
            path = self._data_path(row)
            if runs and runs[-1][0] == path:
                runs[-1][1].append(i)
            else:
                runs.append((path, [i]))
        return runs

    def units(self) -> List[Tuple[str, int]]:
        """The data files (v2: one per episode; v3: many episodes each) in episode order,
        with their sizes in bytes."""
        out = []
        for path, _ in self._runs():
            try:
                out.append((str(path.relative_to(self.path)), path.stat().st_size))
            except OSError as exc:
                raise IngestError(f"{path}: data file not readable: {exc.strerror}") from None
        return out

    def unit_reader(self, items: Sequence[int], index: int, count: int) -> LeRobotReader:
        """A copy reading only the data files ``items`` (positions in :meth:`units`), which
        form unit ``index`` of ``count``; episodes keep their ``episode_index``."""
        runs = self._runs()
        out = copy.copy(self)
        out._episodes = [self._episodes[e] for i in items for e in runs[i][1]]
        out.num_episodes = len(out._episodes)
        out.metadata = copy.deepcopy(self.metadata)
        out.unit = {
            "index": int(index),
            "count": int(count),
            "keys": [str(runs[i][0].relative_to(self.path)) for i in items],
            "numbering": "source",
            "additive": ["multi_task_episodes"],
        }
        return out

    def __repr__(self) -> str:
        return (
            f"LeRobotReader({str(self.path)!r}, name={self.name!r}, v{self.version}, "
            f"episodes={self.num_episodes})"
        )


def open_reader(path: str, name: Optional[str], args: argparse.Namespace) -> LeRobotReader:
    """The reader ``tempsample ingest`` uses for one ``lerobot`` source."""
    return LeRobotReader(
        path,
        name,
        task=getattr(args, "task", None),
        max_episodes=getattr(args, "max_episodes", None),
    )


def run(args: argparse.Namespace) -> int:
    """``tempsample ingest lerobot``: returns the exit status."""
    return run_cli(args, "lerobot", open_reader)


def add_parser(subparsers: Any) -> None:
    """Registers ``ingest lerobot``."""
    p = subparsers.add_parser(
        "lerobot",
        help="LeRobot dataset directories (v2.x, v3.0)",
        description="Import LeRobot dataset directories (codebase v2.0/v2.1: one parquet file "
        "per episode; v3.0: multi-episode files with meta/episodes parquet) into one store. "
        "Numeric features are imported; video and image features are listed and skipped. "
        "Task names become '<dataset>/<task>'.",
    )
    add_common_arguments(p, "LeRobot")
    p.set_defaults(func=run)
