"""The sharded trajectory store: write episodes once, gather rows and windows fast.

A store is a directory holding ``manifest.json``, a binary episode table and safetensors shards
(``docs/store-format.md``). :class:`StoreWriter` writes one; :meth:`Store.open` maps it and
:meth:`Store.gather` copies frames (optionally windows of frames around each id, LeRobot's
``delta_timestamps`` in frame units) into numpy arrays, with the GIL released.

Example::

    features = {"observation.state": {"dtype": "float32", "shape": [7]},
                "action": {"dtype": "float32", "shape": [7]}}
    with StoreWriter("data/store", features) as w:
        w.add_episode("pick", {"observation.state": obs, "action": act}, instruction="pick it")
    store = Store.open("data/store")
    batch = store.gather([0, 5, 9], deltas={"action": range(16)})
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from tempsample_rs import _core
from tempsample_rs.errors import (
    GatherIndexError,
    InvalidArgumentError,
    SchemaError,
    UnknownFeatureError,
)

__all__ = [
    "DEFAULT_SHARD_BYTES",
    "DTYPES",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "READ_VERSIONS",
    "Store",
    "StoreWriter",
    "verify",
]

#: Value of the manifest's ``format`` field.
FORMAT_NAME: str = _core.STORE_FORMAT_NAME
#: Store layout version written and read by this library.
FORMAT_VERSION: int = _core.STORE_FORMAT_VERSION
#: Store layout versions this library opens (1: no statistics; 2: optional ``stats.json``).
READ_VERSIONS: Tuple[int, ...] = tuple(_core.STORE_READ_VERSIONS)
#: Default target size of one shard file.
DEFAULT_SHARD_BYTES: int = 256 << 20

PathLike = Union[str, "os.PathLike[str]"]

#: Feature dtypes a store holds (numpy names).
DTYPES = (
    "float16",
    "float32",
    "float64",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "uint64",
    "bool",
)
_META = ("index", "episode_index", "frame_index", "task_index")
_INT64_MAX = np.iinfo(np.int64).max


def _normalize_features(features: Any) -> Dict[str, Dict[str, Any]]:
    if not isinstance(features, Mapping) or not features:
        raise SchemaError(
            "features must be a non-empty dict of name -> {'dtype': ..., 'shape': [...]}, "
            f"got {features!r}"
        )
    out: Dict[str, Dict[str, Any]] = {}
    for name, spec in features.items():
        if not isinstance(name, str):
            raise SchemaError(f"feature names must be strings, got {name!r}")
        if not isinstance(spec, Mapping):
            raise SchemaError(
                f"feature {name!r}: expected {{'dtype': ..., 'shape': [...]}}, got {spec!r}"
            )
        entry = dict(spec)
        dtype = entry.get("dtype")
        if isinstance(dtype, (type, np.dtype)):
            dtype = np.dtype(dtype).name
        entry["dtype"] = dtype
        shape = entry.get("shape")
        if isinstance(shape, (tuple, list)):
            entry["shape"] = [int(d) if isinstance(d, (int, np.integer)) else d for d in shape]
        out[name] = entry
    return out


def _index_array(values: Any, what: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim != 1:
        raise InvalidArgumentError(f"{what} must be a 1-D array of ints, got shape {arr.shape}")
    if arr.dtype.kind not in "iu":
        raise InvalidArgumentError(f"{what} must hold integers, got dtype {arr.dtype}")
    if arr.dtype.kind == "u" and arr.dtype.itemsize == 8 and int(arr.max()) > _INT64_MAX:
        pos = int(arr.argmax())
        raise GatherIndexError(f"{what}[{pos}] = {int(arr[pos])} is out of range")
    return np.ascontiguousarray(arr, dtype=np.int64)


class StoreWriter:
    """Writes a new store directory, one episode at a time.

    Use it as a context manager: the store is committed on a clean exit; on an exception
    everything written so far is removed and no store exists at ``path``. Memory use is
    bounded by one shard buffer (``shard_bytes`` plus one episode).

    Args:
        path: Directory to create. Must not exist, be empty, or (with ``overwrite=True``) hold a
            store or an uncommitted writer's leftovers. A second writer on the same path fails
            with :class:`~tempsample_rs.errors.StoreExistsError`.
        features: Feature schema in LeRobot ``info.json`` form:
            ``{"observation.state": {"dtype": "float32", "shape": [7]}, ...}``. dtypes:
            float16/32/64, int8..64, uint8..64, bool. An optional ``names`` entry is kept.
        shard_bytes: Target shard file size. Episodes are never split across shards.
        allow_nan: Store NaN/inf in float features instead of raising ``SchemaError``.
        overwrite: Replace an existing store at ``path`` (only store files are removed).
        allow_empty: Allow committing a store with zero episodes (it opens with
            ``num_frames == 0``); by default such a commit raises ``StoreError``.
        fsync: fsync every file and directory (turn off only for scratch data).
        stats: Compute per-feature statistics (mean, std, min, max, count per element,
            overall and per task) while writing and store them as ``stats.json``
            (:attr:`Store.stats`). Costs two passes over each episode's values in float64.
    """

    def __init__(
        self,
        path: PathLike,
        features: Mapping[str, Mapping[str, Any]],
        *,
        shard_bytes: int = DEFAULT_SHARD_BYTES,
        allow_nan: bool = False,
        overwrite: bool = False,
        allow_empty: bool = False,
        fsync: bool = True,
        stats: bool = True,
    ) -> None:
        self._done = True  # until the core writer exists, __del__ has nothing to warn about
        self._features = _normalize_features(features)
        if not isinstance(shard_bytes, (int, np.integer)) or shard_bytes <= 0:
            raise InvalidArgumentError(f"shard_bytes must be an int > 0, got {shard_bytes!r}")
        self._core = _core.StoreWriterCore(
            os.fspath(path),
            json.dumps(self._features),
            int(shard_bytes),
            bool(allow_nan),
            bool(overwrite),
            bool(allow_empty),
            bool(fsync),
            bool(stats),
        )
        self._dtypes = {
            n: np.dtype(s["dtype"]).newbyteorder("<") for n, s in self._features.items()
        }
        self._done = False

    @property
    def path(self) -> Path:
        """The store directory."""
        return Path(self._core.path)

    @property
    def num_episodes(self) -> int:
        """Episodes added so far."""
        return int(self._core.num_episodes)

    @property
    def num_frames(self) -> int:
        """Frames added so far."""
        return int(self._core.num_frames)

    def add_episode(
        self,
        task: str,
        data: Mapping[str, Any],
        instruction: Optional[str] = None,
    ) -> int:
        """Appends one episode and returns its ``episode_index``.

        Args:
            task: Task name; tasks get indices in order of first appearance.
            data: One array ``[T, *shape]`` per declared feature, all with the same ``T > 0``.
                numpy arrays must have the declared dtype; other sequences are converted to it.
            instruction: Language instruction of the task (stored once per task).

        Raises:
            SchemaError: missing/extra features, wrong dtype or shape, empty episode, different
                ``T`` across features, or NaN/inf without ``allow_nan`` (the message names the
                feature, the episode and the expected vs actual value). Nothing is written.
        """
        if not isinstance(task, str):
            raise InvalidArgumentError(f"task must be a task name (str), got {task!r}")
        if instruction is not None and not isinstance(instruction, str):
            raise InvalidArgumentError(f"instruction must be a str or None, got {instruction!r}")
        if not isinstance(data, Mapping):
            raise InvalidArgumentError(
                f"data must be a dict of feature name -> array, got {type(data)}"
            )
        episode = self.num_episodes
        items: List[Tuple[str, str, List[int], np.ndarray]] = []
        for name, value in data.items():
            if not isinstance(name, str):
                raise SchemaError(f"episode {episode}: feature names must be strings, got {name!r}")
            want = self._dtypes.get(name)
            if isinstance(value, np.ndarray) or want is None:
                arr = np.asarray(value)
            else:
                try:
                    arr = np.asarray(value, dtype=want)
                except (TypeError, ValueError) as exc:
                    raise SchemaError(
                        f"episode {episode} (task {task!r}): feature {name!r}: cannot convert to "
                        f"{want.name}: {exc}"
                    ) from None
            if arr.dtype.name not in DTYPES:
                raise SchemaError(
                    f"episode {episode} (task {task!r}): feature {name!r}: dtype is {arr.dtype}, "
                    f"expected {want.name if want is not None else 'one of ' + ', '.join(DTYPES)}"
                )
            if arr.dtype.byteorder == ">":
                arr = arr.astype(arr.dtype.newbyteorder("<"))
            arr = np.ascontiguousarray(arr)
            items.append((name, arr.dtype.name, list(arr.shape), arr.reshape(-1).view(np.uint8)))
        return int(self._core.add_episode(task, instruction, items))

    def commit(self) -> Path:
        """Writes the episode table and the manifest; returns the store path."""
        path = Path(self._core.commit())
        self._done = True
        return path

    def close(self) -> Path:
        """Same as :meth:`commit`."""
        return self.commit()

    def abort(self) -> None:
        """Removes everything written; no store is left at the path."""
        self._done = True
        self._core.abort()

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self._done:
            return
        if exc_type is None:
            try:
                self.commit()
            except BaseException:
                self.abort()
                raise
        else:
            self.abort()

    def __del__(self) -> None:
        if not getattr(self, "_done", True):
            warnings.warn(
                f"StoreWriter({str(self.path)!r}) was garbage-collected without commit(); "
                "its partial files are removed",
                ResourceWarning,
                stacklevel=2,
            )

    def __repr__(self) -> str:
        return f"StoreWriter({str(self.path)!r}, episodes={self.num_episodes})"


class Store:
    """A read-only, memory-mapped store. Create with :meth:`Store.open`.

    Safe to share between threads; survives ``fork`` (the torch DataLoader's default) and
    pickles by path for ``spawn`` workers.
    """

    def __init__(
        self, core: Any, advice: str = "random", remote: Optional[Any] = None, **reopen: Any
    ) -> None:
        if not isinstance(core, _core.StoreCore):
            raise InvalidArgumentError("use Store.open(path) to open a store")
        self._core = core
        self._advice = advice
        self._remote = remote  # a tempsample_rs.remote.RemoteCache for a URL
        self._reopen = reopen  # the options that reopen this store (pickling)
        if remote is not None:
            remote.bind(core)
        manifest = json.loads(core.manifest_json)
        self._feature_specs: Dict[str, Dict[str, Any]] = {
            name: {"dtype": spec["dtype"], "shape": list(spec["shape"])}
            for name, spec in manifest["features"].items()
        }
        self._dtypes = {
            name: np.dtype(spec["dtype"]).newbyteorder("<")
            for name, spec in self._feature_specs.items()
        }
        self._shapes = {name: tuple(spec["shape"]) for name, spec in self._feature_specs.items()}
        self._task_names = [t["name"] for t in manifest["tasks"]]
        self._task_instructions = [t.get("instruction") for t in manifest["tasks"]]
        lengths, tasks, starts, shards = core.episode_table()
        for a in (lengths, tasks, starts, shards):
            a.setflags(write=False)
        self._lengths, self._tasks, self._starts, self._shards = lengths, tasks, starts, shards
        self._stats_text: Optional[str] = None

    @classmethod
    def open(
        cls,
        path: PathLike,
        *,
        advice: str = "random",
        lazy_shards: bool = False,
        cache_dir: Optional[PathLike] = None,
        cache_bytes: Optional[int] = None,
        retries: int = 4,
        retry_backoff: float = 0.25,
        timeout: float = 30.0,
        prefetch_threads: int = 4,
        offline: Optional[bool] = None,
    ) -> Store:
        """Opens and checks a store (manifest, episode table, shard sizes and headers).

        Args:
            path: The store directory, or the URL of a remote store: ``http(s)://``,
                ``file://``, or any fsspec URL (``s3://``, ``gs://``, ...; needs ``fsspec`` and
                the protocol's package). See ``docs/remote.md``.
            advice: ``madvise`` hint for the shard maps: ``"random"`` (default; a cold random
                gather faults in only the touched pages), ``"normal"`` (kernel read-around) or
                ``"sequential"``.
            lazy_shards: Local stores: do not open shards at open; each is opened, checked and
                mapped when a gather first needs it (a missing shard then raises
                :class:`~tempsample_rs.errors.ShardNotPresentError`). Remote stores are lazy.
            cache_dir: Remote stores: the local cache directory (default
                ``$TEMPSAMPLE_CACHE_DIR`` or ``~/.cache/tempsample_rs/stores``); processes
                sharing it share downloads.
            cache_bytes: Remote stores: the most shard bytes kept in the cache (default no
                bound); least-recently-used shards are deleted beyond it.
            retries: Remote stores: retries per download (dropped connection, HTTP 5xx, wrong
                size or checksum); HTTP 404/401/403 are not retried.
            retry_backoff: Remote stores: seconds before the first retry, doubling after
                each (capped at 10 s).
            timeout: Remote stores: seconds an HTTP request may stall.
            prefetch_threads: Remote stores: background download threads (``0``: downloads
                only in the gathering thread, no prefetch).
            offline: Remote stores: open the copy this cache last fetched for the URL
                without any network access; shards not cached raise ``RemoteStoreError``
                (default: ``$TEMPSAMPLE_OFFLINE`` set to ``1``). Online, an unreachable
                remote falls back to that copy with a warning.

        Raises:
            StoreNotFoundError: no directory or a missing file.
            StoreFormatError: malformed manifest or unsupported format version.
            StoreCorruptError: sizes, headers or the episode table disagree with the manifest,
                or the directory holds an uncommitted writer's files.
            RemoteStoreError: a remote file could not be fetched or failed its checks.
        """
        from tempsample_rs.remote import is_url

        if is_url(path):
            from tempsample_rs.remote import open_cache

            url = str(path)
            cache = open_cache(
                url,
                cache_dir,
                cache_bytes,
                retries=retries,
                timeout=timeout,
                backoff=retry_backoff,
                prefetch_threads=prefetch_threads,
                offline=offline,
            )
            core = _core.StoreCore.open(os.fspath(cache.root), advice, True)
            reopen = {
                "url": url,
                "cache_dir": os.fspath(cache.root.parent),
                "cache_bytes": cache_bytes,
                "retries": retries,
                "retry_backoff": retry_backoff,
                "timeout": timeout,
                "prefetch_threads": prefetch_threads,
                "offline": offline,
            }
            return cls(core, advice, cache, **reopen)
        if cache_dir is not None or cache_bytes is not None:
            raise InvalidArgumentError(
                f"cache_dir and cache_bytes are for remote stores (a URL), not the local path "
                f"{os.fspath(path)!r}"
            )
        core = _core.StoreCore.open(os.fspath(path), advice, bool(lazy_shards))
        return cls(core, advice)

    # -- metadata ---------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The store directory (for a remote store: its directory in the local cache)."""
        return Path(self._core.path)

    @property
    def url(self) -> Optional[str]:
        """The URL of a remote store; ``None`` for a local one."""
        return None if self._remote is None else str(self._remote.url)

    @property
    def is_remote(self) -> bool:
        """Whether shards come from a URL through the local cache."""
        return self._remote is not None

    def cache_stats(self) -> Optional[Dict[str, Any]]:
        """A remote store's cache counters (this process): ``hits``, ``misses``,
        ``hit_rate``, ``downloads``, ``bytes_downloaded``, ``prefetched``, ``evictions``,
        ``failed_attempts``, and what the shared cache holds now (``resident_bytes``,
        ``resident_shards``). ``None`` for a local store."""
        return None if self._remote is None else self._remote.stats().as_dict()

    def prefetch(self, index: Any) -> int:
        """Remote stores: starts downloading, in the background, the shards holding the
        global ids ``index`` (those not cached yet); returns how many shards were queued.
        Timing only: gathers are the same with or without it. Local stores: returns 0."""
        if self._remote is None:
            return 0
        return int(self._remote.prefetch(self._shards_of(_index_array(index, "index"))))

    def prefetch_shards(self, shards: Iterable[int]) -> int:
        """Like :meth:`prefetch`, by shard number."""
        if self._remote is None:
            return 0
        return int(self._remote.prefetch(shards))

    def _shards_of(self, idx: np.ndarray) -> List[int]:
        """Shards holding the valid ids of ``idx`` (invalid ones are the gather's to report)."""
        n = self.num_frames
        idx = idx[(idx >= 0) & (idx < n)]
        if idx.size == 0:
            return []
        episodes = np.searchsorted(self._starts, idx, side="right") - 1
        return np.unique(self._shards[episodes]).tolist()

    @property
    def manifest(self) -> Dict[str, Any]:
        """The parsed ``manifest.json`` (a fresh dict on every access)."""
        return json.loads(self._core.manifest_json)

    @property
    def num_frames(self) -> int:
        """Total frames; global frame ids are ``0 .. num_frames - 1``."""
        return int(self._core.num_frames)

    @property
    def num_episodes(self) -> int:
        """Number of episodes."""
        return int(self._core.num_episodes)

    @property
    def num_tasks(self) -> int:
        """Number of distinct tasks."""
        return int(self._core.num_tasks)

    @property
    def task_names(self) -> List[str]:
        """Task names by ``task_index``."""
        return list(self._task_names)

    @property
    def task_instructions(self) -> List[Optional[str]]:
        """Language instruction of each task (``None`` where none was given)."""
        return list(self._task_instructions)

    @property
    def episode_lengths(self) -> np.ndarray:
        """Frames per episode (int64, read-only)."""
        return self._lengths

    @property
    def episode_tasks(self) -> np.ndarray:
        """``task_index`` of each episode (int64, read-only)."""
        return self._tasks

    @property
    def episode_starts(self) -> np.ndarray:
        """Global index of each episode's first frame (int64, read-only)."""
        return self._starts

    @property
    def episode_shards(self) -> np.ndarray:
        """Shard number of each episode (int64, read-only)."""
        return self._shards

    @property
    def shard_frame_starts(self) -> np.ndarray:
        """Global frame id at which each shard begins (int64, read-only): the writer fills
        shards in episode order, so shard s holds ids ``starts[s] .. starts[s + 1] - 1``.
        What ``ShardLocal(shard_starts=...)`` takes."""
        counts = [int(s["num_frames"]) for s in self.manifest["shards"]]
        starts = np.zeros(len(counts), dtype=np.int64)
        if counts:
            np.cumsum(counts[:-1], out=starts[1:])
        starts.setflags(write=False)
        return starts

    @property
    def shard_bytes(self) -> List[int]:
        """Size in bytes of each shard file (from the manifest)."""
        return [int(s["num_bytes"]) for s in self.manifest["shards"]]

    @property
    def cache_bytes(self) -> Optional[int]:
        """A remote store's cache bound in bytes (``None``: unbounded, or a local store)."""
        return None if self._remote is None else self._remote.cache_bytes

    @property
    def features(self) -> Dict[str, Dict[str, Any]]:
        """Feature schema: name -> ``{"dtype": str, "shape": [..]}``."""
        return {
            n: {"dtype": s["dtype"], "shape": list(s["shape"])}
            for n, s in self._feature_specs.items()
        }

    @property
    def has_stats(self) -> bool:
        """Whether the store holds ``stats.json`` (format version 2, written with stats)."""
        return "stats" in json.loads(self._core.manifest_json)

    @property
    def stats(self) -> Optional[Dict[str, Any]]:
        """Per-feature statistics, or ``None`` for a store without them.

        ``{"features": {name: {"count": int, "mean": ..., "std": ..., "min": ..., "max": ...}},
        "tasks": {task_name: {name: {...}}}}``: nested lists in the feature's shape (a number
        for a scalar feature), ``None`` where a value was NaN/inf; ``std`` is the population
        std. Per-task entries only for features of at most 1024 elements per frame. A fresh
        dict on every access. For stores without statistics use
        :func:`tempsample_rs.stats.compute_stats`. See :mod:`tempsample_rs.stats`.

        Raises:
            StoreCorruptError: ``stats.json`` does not match its checksum or the schema.
        """
        from tempsample_rs.stats import stats_from_json

        if self._stats_text is None:
            text = self._core.stats_json()
            if text is None:
                return None
            self._stats_text = text
        return stats_from_json(self._stats_text, self._feature_specs, f"{self.path / 'stats.json'}")

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        where = self.url if self._remote is not None else str(self.path)
        return (
            f"Store({where!r}, num_frames={self.num_frames}, "
            f"num_episodes={self.num_episodes}, num_tasks={self.num_tasks})"
        )

    def __reduce__(self) -> Tuple[Any, Tuple[Any, ...]]:
        if self._remote is not None:
            return (_reopen_remote, (self._advice, dict(self._reopen)))
        return (_reopen, (str(self.path), self._advice, bool(self._core.lazy)))

    def verify(self) -> List[str]:
        """Runs every check, including full xxh3-64 checksums; returns the problems found
        (empty list: the store is intact). A remote store downloads every shard through the
        cache (each is checked on arrival)."""
        if self._remote is not None:
            return self._remote.verify()
        return list(self._core.verify())

    # -- gather -----------------------------------------------------------------------------

    def gather(
        self,
        index: Any,
        deltas: Optional[Mapping[str, Iterable[int]]] = None,
        features: Optional[Union[str, Sequence[str]]] = None,
        out: Optional[Mapping[str, np.ndarray]] = None,
        *,
        episode_index: Any = None,
        threads: Optional[int] = None,
    ) -> Dict[str, np.ndarray]:
        """Copies the frames of global ids ``index`` (and windows around them) into arrays.

        Args:
            index: Global frame ids (any integer array or sequence), shape ``[B]``.
            deltas: Per-feature frame offsets, e.g. ``{"observation.state": [-1, 0],
                "action": range(16)}``. Such a feature comes back as ``[B, T, *shape]`` with a
                ``<feature>_is_pad`` bool ``[B, T]`` mask; frames outside the episode repeat
                its first/last frame and are marked ``True``.
            features: Features to return (default: all).
            out: Arrays from a previous call (same ``B``, deltas and features) to fill in place;
                each must have exactly the shape and dtype this call would allocate.
            episode_index: Each id's episode (e.g. from the sampler); checked, and it skips
                the binary search.
            threads: Copy threads (default ``TEMPSAMPLE_NUM_THREADS`` or the CPU count); small
                gathers always run on the calling thread.

        Returns:
            Each selected feature, ``<feature>_is_pad`` for those with deltas, and int64 ``[B]``
            ``index``, ``episode_index``, ``frame_index`` (within the episode), ``task_index``.

        Raises:
            GatherIndexError: an id outside ``[0, num_frames)`` (the message names it).
            UnknownFeatureError: a feature the store does not have.
            InvalidArgumentError: non-integer deltas, a bad ``out`` array or ``episode_index``.
        """
        idx = _index_array(index, "index")
        ep = None if episode_index is None else _index_array(episode_index, "episode_index")
        names = self._select(features)
        windows = self._windows(deltas, names, features is not None)
        if threads is not None and (not isinstance(threads, (int, np.integer)) or threads < 1):
            raise InvalidArgumentError(f"threads must be an int >= 1, got {threads!r}")
        reuse = dict(out) if out is not None else {}
        b = len(idx)

        result: Dict[str, np.ndarray] = {}
        pads: Dict[str, np.ndarray] = {}
        requests = []
        for name in names:
            d = windows.get(name)
            shape = (b, *self._shapes[name]) if d is None else (b, len(d), *self._shapes[name])
            typed = self._buffer(reuse, name, shape, self._dtypes[name])
            pad = None
            if d is not None:
                pad = self._buffer(reuse, f"{name}_is_pad", (b, len(d)), np.dtype(np.bool_))
                pads[f"{name}_is_pad"] = pad
            result[name] = typed
            requests.append((name, d, typed.view(np.uint8), pad))
        meta = [self._buffer(reuse, key, (b,), np.dtype(np.int64)) for key in _META]
        if reuse:
            raise InvalidArgumentError(
                f"out has arrays this gather does not produce: {sorted(reuse)}"
            )
        nthreads = None if threads is None else int(threads)
        if self._remote is None:
            self._core.gather_into(idx, ep, requests, meta, nthreads)
        else:
            with self._remote.acquire(self._shards_of(idx)):
                self._core.gather_into(idx, ep, requests, meta, nthreads)
        result.update(pads)
        result.update(zip(_META, meta))
        return result

    def _select(self, features: Optional[Union[str, Sequence[str]]]) -> List[str]:
        if features is None:
            return list(self._feature_specs)
        names = [features] if isinstance(features, str) else list(features)
        for n in names:
            if n not in self._feature_specs:
                raise UnknownFeatureError(
                    f"unknown feature {n!r}; the store has: {', '.join(self._feature_specs)}"
                )
        if len(set(names)) != len(names):
            raise InvalidArgumentError(f"features lists a name twice: {names}")
        return names

    def _windows(
        self, deltas: Optional[Mapping[str, Iterable[int]]], names: List[str], explicit: bool
    ) -> Dict[str, np.ndarray]:
        if deltas is None:
            return {}
        if not isinstance(deltas, Mapping):
            raise InvalidArgumentError(f"deltas must be a dict of feature -> ints, got {deltas!r}")
        out = {}
        for name, values in deltas.items():
            if name not in self._feature_specs:
                raise UnknownFeatureError(
                    f"deltas: unknown feature {name!r}; "
                    f"the store has: {', '.join(self._feature_specs)}"
                )
            if explicit and name not in names:
                raise InvalidArgumentError(
                    f"deltas given for {name!r}, which is not in features={names}"
                )
            arr = np.asarray(values if isinstance(values, np.ndarray) else list(values))
            if arr.ndim != 1 or arr.size == 0:
                raise InvalidArgumentError(
                    f"deltas[{name!r}] must be a non-empty 1-D sequence of ints, got {values!r}"
                )
            if arr.dtype.kind not in "iu":
                raise InvalidArgumentError(
                    f"deltas[{name!r}] must be ints (frame offsets), "
                    f"got dtype {arr.dtype}: {values!r}"
                )
            if arr.dtype.kind == "u" and int(arr.max()) > _INT64_MAX:
                raise InvalidArgumentError(f"deltas[{name!r}] holds an offset beyond int64")
            out[name] = np.ascontiguousarray(arr, dtype=np.int64)
        return out

    @staticmethod
    def _buffer(
        reuse: Dict[str, np.ndarray], key: str, shape: Tuple[int, ...], dtype: np.dtype
    ) -> np.ndarray:
        given = reuse.pop(key, None)
        if given is None:
            return np.empty(shape, dtype=dtype)
        if not isinstance(given, np.ndarray):
            raise InvalidArgumentError(f"out[{key!r}] must be a numpy array, got {type(given)}")
        if given.shape != shape or given.dtype != dtype:
            raise InvalidArgumentError(
                f"out[{key!r}] is {given.dtype}{list(given.shape)}, "
                f"this gather needs {dtype}{list(shape)}"
            )
        if not given.flags.c_contiguous or not given.flags.writeable:
            raise InvalidArgumentError(f"out[{key!r}] must be C-contiguous and writeable")
        return given


def _reopen(path: str, advice: str, lazy_shards: bool = False) -> Store:
    return Store.open(path, advice=advice, lazy_shards=lazy_shards)


def _reopen_remote(advice: str, options: Dict[str, Any]) -> Store:
    options = dict(options)
    return Store.open(options.pop("url"), advice=advice, **options)


def verify(path: PathLike) -> List[str]:
    """Checks the store at ``path`` completely (structure and every checksum).

    Unlike :meth:`Store.verify` this also works on a directory that does not open, e.g. one a
    killed writer left behind. Returns the problems found; an empty list means intact.
    """
    return list(_core.verify_store(os.fspath(path)))
