"""Per-feature statistics of a store, and normalisation with them.

The writer computes, for every feature and every element of its shape, the frame count, mean,
(population) std, min and max, over the whole store and per task, and stores them as
``stats.json`` (``docs/store-format.md``). :attr:`Store.stats <tempsample_rs.Store.stats>`
returns them as::

    {"features": {"observation.state": {"count": 51234, "mean": [...], "std": [...],
                                        "min": [...], "max": [...]}, ...},
     "tasks": {"pick": {"observation.state": {...}, ...}, ...}}

``mean`` / ``std`` / ``min`` / ``max`` are nested lists in the feature's shape (a number for a
scalar feature); ``None`` marks an element whose values were not all finite (NaN / inf stored
with ``allow_nan=True``). Bool features are counted as 0 / 1, so their mean is the fraction
true. Per-task entries exist only for features of at most ``MAX_TASK_STATS_ELEMENTS`` (1024)
elements per frame: per-pixel statistics of images per task would make the file huge.

- :func:`compute_stats` computes the same dict from the data (for stores written before
  statistics existed, or to check them); chunk per episode, merged with Chan et al.'s formula.
- Quantiles (``q01``, ``q10``, ``q50``, ``q90``, ``q99``, the keys of LeRobot v3's
  ``stats.json``) are not in the writer's file: ``compute_stats(store, quantiles=True)``
  computes them exactly (features of at most ``MAX_TASK_STATS_ELEMENTS`` elements), and a
  LeRobot v3 import keeps the source's (:func:`tempsample_rs.ingest.combine.source_stats`).
- :func:`normalize_arrays` / :func:`unnormalize` apply or undo ``"mean_std"`` (``(x - mean) /
  max(std, eps)``), ``"min_max"`` (``2 (x - min) / max(max - min, eps) - 1``, to [-1, 1]),
  or LeRobot's ``"quantiles"`` (the same with ``q01`` / ``q99``) and ``"quantile10"``
  (``q10`` / ``q90``),
  vectorised over a whole batch (``[B, ...]`` or windows ``[B, T, ...]``: the statistics
  broadcast over the leading axes). Policies call :func:`unnormalize` on predicted actions.
- :class:`Normalizer` precomputes both for repeated use (``TemperatureSampledDataset``'s
  ``normalize=`` builds one).
"""

from __future__ import annotations

import hashlib
from typing import Any, Dict, Iterable, List, Mapping, Optional, Tuple, Union

import numpy as np

from tempsample_rs import _core
from tempsample_rs.errors import InvalidArgumentError, StoreCorruptError, UnknownFeatureError
from tempsample_rs.jsonfile import parse_json

__all__ = [
    "DEFAULT_EPS",
    "QUANTILE_KEYS",
    "MAX_TASK_STATS_ELEMENTS",
    "NORMALIZE_MODES",
    "Normalizer",
    "compute_stats",
    "image_moments_of",
    "image_stats_frames",
    "merge_moments",
    "moments_of",
    "normalize_arrays",
    "normalizer_for_store",
    "unnormalize",
]

#: Normalisation modes (``quantiles`` / ``quantile10``: LeRobot's QUANTILES / QUANTILE10).
NORMALIZE_MODES = ("mean_std", "min_max", "quantiles", "quantile10")
#: Quantile statistics, as LeRobot v3 names them, and the probabilities they stand for.
QUANTILE_KEYS = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
#: The statistics each mode maps to [-1, 1] (``mean_std`` uses mean and std).
_MODE_BOUNDS = {
    "min_max": ("min", "max"),
    "quantiles": ("q01", "q99"),
    "quantile10": ("q10", "q90"),
}
#: Floor of ``std`` (``mean_std``) and of ``max - min`` (``min_max``), so constant elements
#: map to 0 (``mean_std``) or -1 (``min_max``) instead of dividing by zero.
DEFAULT_EPS = 1e-8
#: Features with more elements per frame get overall statistics only, no per-task ones.
MAX_TASK_STATS_ELEMENTS: int = _core.STORE_MAX_TASK_STATS_ELEMENTS

_STAT_KEYS = ("mean", "std", "min", "max")
Stats = Dict[str, Any]
ModeLike = Union[str, Mapping[str, Optional[str]]]

# -- moments: (count, mean, M2, min, max) over axis 0 ------------------------------------------

Moments = Tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def moments_of(rows: np.ndarray) -> Moments:
    """Exact two-pass moments of ``rows`` (``[T, ...]``), per element, in float64."""
    x = np.asarray(rows).astype(np.float64, copy=False)
    n = x.shape[0]
    # inf - inf is NaN here on purpose: an element that held a non-finite value gets null stats.
    with np.errstate(invalid="ignore"):
        mean = x.mean(axis=0)
        m2 = np.square(x - mean).sum(axis=0)
    return n, mean, m2, x.min(axis=0), x.max(axis=0)


def image_stats_frames(length: int) -> np.ndarray:
    """The frames of an episode of ``length`` frames whose pixels enter an image feature's
    statistics: LeRobot's ``compute_stats.sample_indices`` (the writer picks the same)."""
    k = max(min(length, 100), min(int(length**0.75), 10_000))
    return np.round(np.linspace(0, length - 1, k)).astype(np.int64)


def image_moments_of(frames: np.ndarray) -> Moments:
    """Per-channel moments of sampled frames ``[N, H, W, C]`` (uint8) in LeRobot's scale
    (``pixel / 255``), as the writer computes them: frames whose longer side is 300 or more
    are strided by ``int(longer side / 150)`` (LeRobot's ``auto_downsample_height_width``);
    ``count`` is ``N`` and ``M2`` is per pixel of a frame, so merged episodes weigh each frame
    equally. Result arrays have shape ``(C, 1, 1)``."""
    n, h, w, c = frames.shape
    if max(h, w) >= 300:
        step = w // 150 if w > h else h // 150
        frames = frames[:, ::step, ::step]
    x = frames.reshape(-1, c).astype(np.float64) / 255.0
    per_frame = x.shape[0] / n
    mean = x.mean(axis=0)
    m2 = np.square(x - mean).sum(axis=0) / per_frame
    shape = (c, 1, 1)
    return (
        n,
        mean.reshape(shape),
        m2.reshape(shape),
        x.min(axis=0).reshape(shape),
        x.max(axis=0).reshape(shape),
    )


def merge_moments(a: Moments, b: Moments) -> Moments:
    """Chan, Golub & LeVeque's pairwise combination of two sets of moments."""
    na, ma, m2a, lo_a, hi_a = a
    nb, mb, m2b, lo_b, hi_b = b
    if nb == 0:
        return a
    if na == 0:
        return b
    n = na + nb
    d = mb - ma
    with np.errstate(invalid="ignore"):
        mean = ma + d * (nb / n)
        m2 = m2a + m2b + d * d * (na * nb / n)
    # np.minimum propagates NaN, as the writer does.
    return n, mean, m2, np.minimum(lo_a, lo_b), np.maximum(hi_a, hi_b)


def _nested(values: np.ndarray) -> Any:
    """Nested lists (a float for a 0-d array) with ``None`` for non-finite values."""
    flat = [float(v) if np.isfinite(v) else None for v in np.asarray(values).reshape(-1)]
    arr = np.empty(len(flat), dtype=object)
    arr[:] = flat
    return arr.reshape(np.shape(values)).tolist()


def _entry(m: Moments) -> Dict[str, Any]:
    n, mean, m2, lo, hi = m
    with np.errstate(invalid="ignore"):
        std = np.sqrt(np.maximum(m2, 0.0) / max(n, 1))
    return {
        "count": int(n),
        "mean": _nested(mean),
        "std": _nested(std),
        "min": _nested(lo),
        "max": _nested(hi),
    }


def compute_stats(
    store: Any, features: Optional[Iterable[str]] = None, quantiles: bool = False
) -> Stats:
    """The statistics of ``store`` (same layout as :attr:`Store.stats`), computed from its data.

    Reads every frame once, one episode at a time (each episode is a chunk; chunks are merged
    with Chan et al.'s formula in float64). Use it for stores written before ``stats.json``
    existed or with ``stats=False``, or to cross-check the stored numbers. Image features:
    the frames LeRobot samples (:func:`image_stats_frames`) are decoded, as the writer does.

    ``quantiles=True`` adds ``q01``, ``q10``, ``q50``, ``q90``, ``q99`` (exact, numpy's linear
    interpolation) overall and per task, for features of at most ``MAX_TASK_STATS_ELEMENTS``
    elements; it holds those features' values in memory (frames x elements, their dtype).
    """
    specs = store.features
    names = list(specs) if features is None else list(features)
    for n in names:
        if n not in specs:
            raise UnknownFeatureError(f"unknown feature {n!r}; the store has: {', '.join(specs)}")
    shapes = {n: stats_shape(specs[n]) for n in names}
    images = [n for n in names if specs[n].get("dtype") == "image"]
    numeric = [n for n in names if n not in images]
    per_task_ok = {
        n: int(np.prod(shapes[n], dtype=np.int64)) <= MAX_TASK_STATS_ELEMENTS for n in names
    }

    def empty(n: str) -> Moments:
        z = np.zeros(shapes[n])
        return 0, z, z.copy(), np.full(shapes[n], np.inf), np.full(shapes[n], -np.inf)

    overall = {n: empty(n) for n in names}
    per_task: List[Dict[str, Moments]] = [
        {n: empty(n) for n in names if per_task_ok[n]} for _ in range(store.num_tasks)
    ]
    starts, lengths, tasks = store.episode_starts, store.episode_lengths, store.episode_tasks
    kept: Dict[str, List[np.ndarray]] = {n: [] for n in names if quantiles and per_task_ok[n]}
    for start, length, task in zip(starts.tolist(), lengths.tolist(), tasks.tolist()):
        batch = {}
        if numeric:
            ids = np.arange(start, start + length, dtype=np.int64)
            batch = store.gather(ids, features=numeric)
        if images:
            picks = start + image_stats_frames(length)
            batch.update(store.gather(picks, features=images))
        for n in names:
            m = image_moments_of(batch[n]) if n in images else moments_of(batch[n])
            overall[n] = merge_moments(overall[n], m)
            if per_task_ok[n]:
                per_task[task][n] = merge_moments(per_task[task][n], m)
            if n in kept:
                kept[n].append(batch[n])
    out = {
        "features": {n: _entry(overall[n]) for n in names},
        "tasks": {
            name: {n: _entry(m) for n, m in per_task[i].items()}
            for i, name in enumerate(store.task_names)
        },
    }
    frame_tasks = np.repeat(tasks, lengths)
    for n, parts in kept.items():
        values = np.concatenate(parts)
        out["features"][n].update(_quantiles(values))
        for i, name in enumerate(store.task_names):
            mine = values[frame_tasks == i]
            if len(mine):
                out["tasks"][name][n].update(_quantiles(mine))
    return out


def _quantiles(values: np.ndarray) -> Dict[str, Any]:
    """``q01`` .. ``q99`` of ``values`` (``[N, ...]``) per element; ``None`` where an element
    holds NaN (as the other statistics)."""
    x = values.astype(np.float64, copy=False)
    with np.errstate(invalid="ignore"):
        q = np.quantile(x, list(QUANTILE_KEYS.values()), axis=0)
    bad = ~np.isfinite(x).all(axis=0)
    return {key: _nested(np.where(bad, np.nan, q[k])) for k, key in enumerate(QUANTILE_KEYS)}


def stats_shape(spec: Mapping[str, Any]) -> Tuple[int, ...]:
    """Shape of a feature's statistics: its own shape, or ``(C, 1, 1)`` for an image feature
    (per-channel, LeRobot's layout, values scaled to [0, 1])."""
    shape = tuple(int(d) for d in spec["shape"])
    if spec.get("dtype") == "image":
        return (shape[-1], 1, 1)
    return shape


def validate_stats(doc: Any, features: Mapping[str, Mapping[str, Any]], where: str) -> Stats:
    """Checks a parsed ``stats.json`` against the feature schema; returns ``{features, tasks}``.

    Raises:
        StoreCorruptError: a missing key or an array whose shape is not the feature's, naming
            the field.
    """

    def bad(field: str, why: str) -> StoreCorruptError:
        return StoreCorruptError(f"{where}: {field}: {why}")

    if not isinstance(doc, Mapping):
        raise bad("<root>", f"expected an object, got {type(doc).__name__}")
    if doc.get("format") != "tempsample-stats" or doc.get("version") != 1:
        raise bad(
            "format/version",
            f"is {doc.get('format')!r} v{doc.get('version')!r}, expected 'tempsample-stats' v1",
        )

    def check_group(group: Any, field: str) -> Dict[str, Any]:
        if not isinstance(group, Mapping):
            raise bad(field, f"expected an object, got {type(group).__name__}")
        for name, entry in group.items():
            if name not in features:
                raise bad(f"{field}[{name!r}]", "is not a feature of the store")
            shape = stats_shape(features[name])
            if not isinstance(entry, Mapping) or not isinstance(entry.get("count"), int):
                raise bad(f"{field}[{name!r}]", "needs an integer 'count' and mean/std/min/max")
            for key in _STAT_KEYS:
                try:
                    got = np.shape(np.asarray(entry[key], dtype=np.float64))
                except (KeyError, TypeError, ValueError):
                    raise bad(f"{field}[{name!r}].{key}", "is missing or not numbers") from None
                if got != shape:
                    raise bad(
                        f"{field}[{name!r}].{key}",
                        f"has shape {list(got)}, the feature's statistics have shape {list(shape)}",
                    )
            for key in QUANTILE_KEYS:  # optional (compute_stats(quantiles=True), LeRobot)
                if key not in entry:
                    continue
                try:
                    got = np.shape(np.asarray(entry[key], dtype=np.float64))
                except (TypeError, ValueError):
                    raise bad(f"{field}[{name!r}].{key}", "is not numbers") from None
                if got != shape:
                    raise bad(
                        f"{field}[{name!r}].{key}",
                        f"has shape {list(got)}, the feature has shape {list(shape)}",
                    )
        # Schema order (the file's JSON objects are sorted by key).
        return {n: group[n] for n in features if n in group}

    feats = check_group(doc.get("features"), "features")
    tasks_doc = doc.get("tasks")
    if not isinstance(tasks_doc, Mapping):
        raise bad("tasks", "expected an object of task name -> features")
    tasks = {t: check_group(g, f"tasks[{t!r}]") for t, g in tasks_doc.items()}
    return {"features": feats, "tasks": tasks}


# -- normalisation -----------------------------------------------------------------------------


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


class Normalizer:
    """Precomputed ``y = (x - offset) / scale`` per feature, from statistics and modes.

    Args:
        stats: ``{"features": {name: {"mean", "std", "min", "max", ...}}}`` (``store.stats``,
            :func:`compute_stats`, or your own numbers in that layout).
        mode: ``"mean_std"`` or ``"min_max"`` for every float feature and every image feature
            of ``features`` (integer and bool features are left as they are), or a dict
            ``feature -> mode`` (``None`` skips one) naming exactly the features to normalise
            (integer ones come back as float32).

    Image features (``"dtype": "image"``) have per-channel statistics of ``pixel / 255``
    (LeRobot's convention), so a uint8 frame ``x`` becomes ``(x / 255 - mean) / std``
    (``mean_std``) in float32; :meth:`unnormalize` returns pixel values (0..255 as floats).
    The channel axis is found from the array: the last axis for ``[..., H, W, C]`` (what
    :meth:`Store.gather <tempsample_rs.Store.gather>` returns), else the third from last for
    channels-first ``[..., C, H, W]``.
        features: The feature schema (``store.features``), to resolve a string mode and check
            dtypes; default: every feature in ``stats``, treated as float.
        eps: Floor of ``std`` / ``max - min``.
    """

    def __init__(
        self,
        stats: Mapping[str, Any],
        mode: ModeLike,
        features: Optional[Mapping[str, Mapping[str, Any]]] = None,
        eps: float = DEFAULT_EPS,
    ) -> None:
        if not isinstance(stats, Mapping) or not isinstance(stats.get("features"), Mapping):
            raise InvalidArgumentError(
                "stats must be a dict with a 'features' entry (store.stats or compute_stats)"
            )
        if not (isinstance(eps, (int, float)) and np.isfinite(eps) and eps > 0):
            raise InvalidArgumentError(f"eps must be a finite number > 0, got {eps!r}")
        per_feature: Mapping[str, Mapping[str, Any]] = stats["features"]
        schema: Mapping[str, Mapping[str, Any]] = (
            features
            if features is not None
            else {
                n: {"dtype": "float64", "shape": np.shape(np.asarray(s["mean"], dtype=float))}
                for n, s in per_feature.items()
            }
        )
        modes: Dict[str, str] = {}
        if isinstance(mode, str):
            _check_mode(mode, "normalize")
            modes = {n: mode for n, spec in schema.items() if _kind(spec) in ("f", "image")}
        elif isinstance(mode, Mapping):
            for name, m in mode.items():
                if name not in schema:
                    raise UnknownFeatureError(
                        f"normalize[{name!r}]: unknown feature; the store has: {', '.join(schema)}"
                    )
                if m is None:
                    continue
                _check_mode(m, f"normalize[{name!r}]")
                if _kind(schema[name]) == "b":
                    raise InvalidArgumentError(
                        f"normalize[{name!r}]: feature is bool; only numeric features normalise"
                    )
                modes[name] = m
        else:
            raise InvalidArgumentError(
                "normalize must be None, 'mean_std', 'min_max' or a dict feature -> mode, "
                f"got {mode!r}"
            )
        self.modes = modes
        self.eps = float(eps)
        self._offset: Dict[str, np.ndarray] = {}
        self._scale: Dict[str, np.ndarray] = {}
        #: Image features: their channel count (statistics are per channel, in pixel units).
        self._channels: Dict[str, int] = {}
        for name, m in modes.items():
            entry = per_feature.get(name)
            if entry is None:
                raise InvalidArgumentError(
                    f"normalize: feature {name!r} has no statistics "
                    f"(stats hold: {', '.join(per_feature) or 'nothing'})"
                )
            used = ("mean", "std") if m == "mean_std" else _MODE_BOUNDS[m]
            missing = [k for k in used if k not in entry]
            if missing:
                raise InvalidArgumentError(
                    f"normalize: mode {m!r} needs {', '.join(missing)} of feature {name!r}, "
                    "which the statistics lack; quantiles are not in a store's stats.json: "
                    "use Normalizer(compute_stats(store, quantiles=True), mode), or the "
                    "source's (tempsample_rs.ingest.combine.source_stats) for a LeRobot v3 "
                    "import"
                )
            arrays = {
                k: np.asarray(entry[k] if entry[k] is not None else np.nan, dtype=np.float64)
                for k in used
            }
            shape = stats_shape(schema[name])
            for k, a in arrays.items():
                if a.shape != shape:
                    raise InvalidArgumentError(
                        f"normalize: stats of {name!r} ({k}) have shape {list(a.shape)}, "
                        f"the feature has shape {list(shape)}"
                    )
            for k in used:
                if not np.isfinite(arrays[k]).all():
                    raise InvalidArgumentError(
                        f"normalize: {k} of feature {name!r} is not finite everywhere (NaN or "
                        "inf values were stored with allow_nan=True); cannot normalise it"
                    )
            if _kind(schema[name]) == "image":
                # Statistics of pixel / 255: in pixel units the same map is offset and scale
                # times 255, so frames normalise straight from uint8.
                arrays = {k: a * 255.0 for k, a in arrays.items()}
                self._channels[name] = int(shape[0])
            if m == "mean_std":
                offset, scale = arrays["mean"], np.maximum(arrays["std"], self.eps)
            else:
                lo, hi = (arrays[k] for k in _MODE_BOUNDS[m])
                r = np.maximum(hi - lo, self.eps)
                offset, scale = lo + r / 2, r / 2
            self._offset[name], self._scale[name] = offset, scale
        self._typed: Dict[Tuple[str, str], Tuple[np.ndarray, np.ndarray]] = {}

    def describe(self) -> Dict[str, Any]:
        """JSON-able identity: modes, eps and a digest of the numbers used."""
        h = hashlib.sha256()
        for name in sorted(self.modes):
            h.update(name.encode())
            h.update(self._offset[name].tobytes())
            h.update(self._scale[name].tobytes())
        return {
            "modes": dict(sorted(self.modes.items())),
            "eps": self.eps,
            "stats": h.hexdigest()[:16],
        }

    def _params(
        self, name: str, dtype: np.dtype, shape: Tuple[int, ...]
    ) -> Tuple[np.ndarray, np.ndarray]:
        key = (name, dtype.str, shape)
        got = self._typed.get(key)
        if got is None:
            got = (
                self._offset[name].reshape(shape).astype(dtype),
                self._scale[name].reshape(shape).astype(dtype),
            )
            self._typed[key] = got
        return got

    def _param_shape(self, name: str, x: Any) -> Tuple[int, ...]:
        """The shape the statistics broadcast with against ``x``."""
        shape = self._offset[name].shape
        c = self._channels.get(name)
        if c is not None:
            if x.ndim >= 3 and x.shape[-1] == c:
                return (c,)  # [..., H, W, C]
            if x.ndim >= 3 and x.shape[-3] == c:
                return (c, 1, 1)  # [..., C, H, W]
            raise InvalidArgumentError(
                f"{name}: image array of shape {list(x.shape)} has no axis of {c} channels "
                "last ([..., H, W, C]) or third from last ([..., C, H, W])"
            )
        if tuple(x.shape[x.ndim - len(shape) :]) != shape or x.ndim < len(shape):
            raise InvalidArgumentError(
                f"{name}: array of shape {list(x.shape)} does not end in the feature shape "
                f"{list(shape)}"
            )
        return tuple(shape)

    @staticmethod
    def _work_dtype(dtype: np.dtype) -> np.dtype:
        # float32/float64 stay as they are; float16 and integers compute in float32.
        return dtype if dtype in (np.float32, np.float64) else np.dtype(np.float32)

    def normalize(self, arrays: Mapping[str, Any], inplace: bool = False) -> Dict[str, Any]:
        """A new dict with each normalised feature replaced; other entries are passed through.

        With ``inplace=True`` float32 / float64 arrays are overwritten instead of copied
        (what the dataset does with freshly gathered batches).
        """
        out = dict(arrays)
        for name in self.modes:
            if name in out:
                out[name] = self._apply(name, out[name], inverse=False, inplace=inplace)
        return out

    def unnormalize(self, arrays: Mapping[str, Any], inplace: bool = False) -> Dict[str, Any]:
        """Undoes :meth:`normalize` (e.g. on a policy's predicted actions)."""
        out = dict(arrays)
        for name in self.modes:
            if name in out:
                out[name] = self._apply(name, out[name], inverse=True, inplace=inplace)
        return out

    def _apply(self, name: str, x: Any, inverse: bool, inplace: bool) -> Any:
        shape = self._param_shape(name, x)
        if _is_torch(x):
            import torch

            dt = x.dtype if x.is_floating_point() else torch.float32
            t_off = torch.as_tensor(self._offset[name].reshape(shape), dtype=dt, device=x.device)
            t_sc = torch.as_tensor(self._scale[name].reshape(shape), dtype=dt, device=x.device)
            t = x.to(dt)
            return t * t_sc + t_off if inverse else (t - t_off) / t_sc
        arr = np.asarray(x)
        if arr.dtype.kind == "b":
            raise InvalidArgumentError(f"{name}: bool arrays are not normalised")
        work = self._work_dtype(arr.dtype)
        off, sc = self._params(name, work, shape)
        if inplace and arr.dtype == work and arr.flags.writeable:
            y = arr
        else:
            y = arr.astype(work, copy=True)
        if inverse:
            np.multiply(y, sc, out=y)
            np.add(y, off, out=y)
        else:
            np.subtract(y, off, out=y)
            np.divide(y, sc, out=y)
        if arr.dtype == np.float16:
            return y.astype(np.float16)
        return y


def _kind(spec: Mapping[str, Any]) -> str:
    """numpy's dtype kind of a feature (``"image"`` for image features)."""
    if spec.get("dtype") == "image":
        return "image"
    return str(np.dtype(spec["dtype"]).kind)


def _check_mode(mode: Any, what: str) -> None:
    if mode not in NORMALIZE_MODES:
        raise InvalidArgumentError(
            f"{what}: mode must be one of {', '.join(map(repr, NORMALIZE_MODES))}, got {mode!r}"
        )


def normalize_arrays(
    stats: Mapping[str, Any],
    arrays: Mapping[str, Any],
    mode: ModeLike,
    *,
    eps: float = DEFAULT_EPS,
    features: Optional[Mapping[str, Mapping[str, Any]]] = None,
) -> Dict[str, Any]:
    """Normalises the features of ``arrays`` (numpy arrays or torch tensors) with ``stats``.

    A string ``mode`` applies to every entry of ``arrays`` that has statistics and a float
    dtype; a dict names the features and their modes. Entries without statistics
    (``*_is_pad``, ``index``, ...) are passed through. See :class:`Normalizer`.
    """
    return _for_arrays(stats, arrays, mode, eps, features).normalize(arrays)


def unnormalize(
    stats: Mapping[str, Any],
    arrays: Mapping[str, Any],
    mode: ModeLike,
    *,
    eps: float = DEFAULT_EPS,
    features: Optional[Mapping[str, Mapping[str, Any]]] = None,
) -> Dict[str, Any]:
    """Inverse of :func:`normalize_arrays` (same ``stats``, ``mode`` and ``eps``)."""
    return _for_arrays(stats, arrays, mode, eps, features).unnormalize(arrays)


def _for_arrays(
    stats: Mapping[str, Any],
    arrays: Mapping[str, Any],
    mode: ModeLike,
    eps: float,
    features: Optional[Mapping[str, Mapping[str, Any]]],
) -> Normalizer:
    if features is None:
        per = stats.get("features", {}) if isinstance(stats, Mapping) else {}
        features = {}
        for name, x in arrays.items():
            if name in per:
                kind = "float32" if _is_torch(x) and x.is_floating_point() else None
                dtype = kind or (np.asarray(x).dtype.name if not _is_torch(x) else "int64")
                shape = list(np.shape(np.asarray(per[name]["mean"], dtype=float)))
                features[name] = {"dtype": dtype, "shape": shape}
    return Normalizer(stats, mode, features=features, eps=eps)


def normalizer_for_store(
    store: Any, normalize: Any, features: Optional[Iterable[str]] = None
) -> Optional[Normalizer]:
    """The :class:`Normalizer` of ``TemperatureSampledDataset(normalize=...)``.

    ``normalize``: ``None``; ``"mean_std"`` / ``"min_max"`` for every float feature among
    ``features`` (default: all of the store's); a dict feature -> mode; or a ready
    :class:`Normalizer` (e.g. built from :func:`compute_stats` for a store without stats).
    """
    if normalize is None or isinstance(normalize, Normalizer):
        return normalize
    if not isinstance(normalize, (str, Mapping)):
        raise InvalidArgumentError(
            "normalize must be None, 'mean_std', 'min_max', a dict feature -> mode or a "
            f"Normalizer, got {normalize!r}"
        )
    specs = store.features
    loaded = list(specs) if features is None else list(features)
    if isinstance(normalize, Mapping):
        for name in normalize:
            if name in specs and name not in loaded:
                raise InvalidArgumentError(
                    f"normalize names {name!r}, which is not among the loaded features {loaded}"
                )
    if isinstance(normalize, str) and normalize not in NORMALIZE_MODES:
        _check_mode(normalize, "normalize")
    stats = store.stats
    if stats is None:
        raise InvalidArgumentError(
            f"normalize={normalize!r}: the store {store.path} has no statistics (a version-1 "
            "store or written with stats=False); pass normalize=Normalizer(compute_stats(store), "
            "mode) from tempsample_rs.stats instead"
        )
    schema = {n: specs[n] for n in loaded}
    return Normalizer(stats, normalize, features=schema if isinstance(normalize, str) else specs)


def stats_from_json(text: str, features: Mapping[str, Mapping[str, Any]], where: str) -> Stats:
    """Parses and validates ``stats.json`` text."""
    doc = parse_json(text, where, StoreCorruptError)
    return validate_stats(doc, features, where)
