"""torch integration: a resumable, elastic IterableDataset and a drop-in Sampler.

``TemperatureSampledDataset`` yields whole batches gathered from a store; the stream of samples
is the engine's global stream, split over torch.distributed ranks (contiguous slices of each
global batch) and DataLoader workers (round-robin over batches), so what a rank receives does
not depend on ``num_workers`` and the union over ranks is the single-process stream.

``TemperatureSampler`` / ``TemperatureBatchSampler`` give the same deterministic, rank-aware,
resumable order over any map-style dataset (LeRobotDataset, your own) from per-frame
``episode_index`` and ``task_index`` arrays: a one-line replacement for
``WeightedRandomSampler`` without its 2^24-category limit.

Importing this module imports torch; ``import tempsample_rs`` alone does not.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch.utils.data import IterableDataset, Sampler, get_worker_info

from tempsample_rs._core import (
    BatchCore,
    IndexSampler,
    Schedule,
    ShardLocal,
    TaskMixture,
    rank_slice,
)
from tempsample_rs.errors import InvalidArgumentError, ResumeStateError
from tempsample_rs.mixtures import task_sizes
from tempsample_rs.stats import normalizer_for_store
from tempsample_rs.store import Store

__all__ = [
    "BATCH_FORMATS",
    "STATE_VERSION",
    "deltas_from_timestamps",
    "TemperatureSampledDataset",
    "TemperatureSampler",
    "TemperatureBatchSampler",
    "resolve_mixture",
    "save_state",
    "load_state",
    "transform_seed",
]

#: Version of the dicts returned by ``state_dict()``.
STATE_VERSION = 1

#: Schedule segments over training (DESIGN.md), unless training has fewer batches.
DEFAULT_SEGMENTS = 1000

MixtureLike = Union[TaskMixture, Schedule, str, float, int]

#: torch dtype of each numpy dtype name a batch holds.
_TORCH_DTYPES = {
    name: torch.from_numpy(np.empty(0, name)).dtype
    for name in ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8")
    + ("uint16", "uint32", "uint64", "bool")
}


def resolve_mixture(mixture: MixtureLike, sizes: np.ndarray) -> TaskMixture:
    """A TaskMixture as given, or temperature sampling over ``sizes`` for a tau / schedule."""
    if isinstance(mixture, TaskMixture):
        if mixture.num_tasks != len(sizes):
            raise InvalidArgumentError(
                f"the mixture has {mixture.num_tasks} tasks but the data has {len(sizes)}"
            )
        return mixture
    if isinstance(mixture, (Schedule, str, float, int)) and not isinstance(mixture, bool):
        return TaskMixture.temperature(sizes, mixture)
    raise InvalidArgumentError(
        "mixture must be a TaskMixture, a Schedule, a temperature or a spec like 'cosine:1:5', "
        f"got {type(mixture).__name__}"
    )


def transform_seed(seed: int, step: int, rank: int) -> int:
    """The seed of the ``torch.Generator`` a dataset's ``transform`` gets for batch ``step`` of
    rank ``rank``: a hash of the three (63 bits), the same on every machine and worker."""
    key = struct.pack("<QQQ", int(seed) % 2**64, int(step) % 2**64, int(rank) % 2**64)
    digest = hashlib.blake2b(key, digest_size=8, person=b"tempsample-xfm").digest()
    return int.from_bytes(digest, "little") >> 1


def _image_size(size: Any) -> Optional[tuple]:
    if size is None:
        return None
    try:
        h, w = size
    except (TypeError, ValueError):
        raise InvalidArgumentError(f"image_size must be (height, width), got {size!r}") from None
    for v in (h, w):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InvalidArgumentError(
                f"image_size must be two integers >= 1 (height, width), got {size!r}"
            )
    return (int(h), int(w))


def _rank_and_world(rank: Optional[int], world_size: Optional[int]) -> tuple[int, int]:
    dist = torch.distributed
    live = dist.is_available() and dist.is_initialized()
    if rank is None:
        rank = dist.get_rank() if live else 0
    if world_size is None:
        world_size = dist.get_world_size() if live else 1
    if world_size < 1 or not 0 <= rank < world_size:
        raise InvalidArgumentError(f"rank {rank} is not in [0, world_size = {world_size})")
    return int(rank), int(world_size)


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InvalidArgumentError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _digest(parts: Mapping[str, Any]) -> str:
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _check_state(state: Any, config: Dict[str, Any], kind: str) -> Dict[str, Any]:
    """Validates a state dict against this object's configuration; names what differs."""
    if not isinstance(state, Mapping):
        raise ResumeStateError(f"{kind} state must be a dict, got {type(state).__name__}")
    if state.get("version") != STATE_VERSION or isinstance(state.get("version"), bool):
        raise ResumeStateError(
            f"{kind} state has version {state.get('version')!r}; this library reads "
            f"version {STATE_VERSION}"
        )
    theirs = state.get("config")
    if not isinstance(theirs, Mapping):
        raise ResumeStateError(f"{kind} state has no 'config' section")
    differ = [
        f"{key}: saved {theirs.get(key)!r}, now {value!r}"
        for key, value in config.items()
        if theirs.get(key) != value
    ]
    # Keys present only when a feature is on (e.g. locality) must be named when absent now.
    differ += [
        f"{key}: saved {value!r}, now None" for key, value in theirs.items() if key not in config
    ]
    if differ:
        raise ResumeStateError(
            f"{kind} state was saved for a different configuration, so resuming would continue "
            "a different sample stream; differing fields: " + "; ".join(differ)
        )
    return dict(state)


def _cursors_for(sampler: IndexSampler, position: int) -> Optional[List[int]]:
    # With replacement every sample is computed on its own: nothing to carry over.
    return None if sampler.replacement else sampler.cursors(position)


#: Saved cursors are recomputed (a replay of the task draws before them) and compared when
#: they lie at most this many samples into the stream: well under a second. Further in, a
#: replay would cost what the saved cursors exist to avoid (~7 ns a sample), so the state's
#: ``check`` digest and a statistical test of every task's cursor guard them instead.
VERIFY_REPLAY_SAMPLES = 1 << 22
#: A cursor further than this many standard deviations from its expected draw count is
#: refused (a genuine state is that far off with probability < 1e-15 per task).
_CURSOR_SIGMAS = 8.0
#: The statistical test evaluates one probability vector per schedule segment; past this
#: many (segments x tasks) numbers it is skipped.
_MAX_EXPECTATION_CELLS = 1 << 22


def _seal(state: Dict[str, Any]) -> Dict[str, Any]:
    """Adds ``check``: a digest of every other field. It catches a state edited by hand or
    damaged on the way, not someone who recomputes it (it is no secret)."""
    state["check"] = _digest({k: v for k, v in state.items() if k != "check"})
    return state


def _seal_status(state: Mapping[str, Any]) -> Optional[bool]:
    """True: ``check`` matches; False: the state has none (written before states had it);
    None: it does not match."""
    check = state.get("check")
    if check is None:
        return False
    if isinstance(check, str) and check == _digest(
        {k: v for k, v in state.items() if k != "check"}
    ):
        return True
    return None


def _check_seal(state: Mapping[str, Any], kind: str) -> bool:
    """:func:`_seal_status`, raising for a mismatch."""
    status = _seal_status(state)
    if status is None:
        raise ResumeStateError(
            f"{kind} state fails its check digest: a field was changed after state_dict() "
            "wrote it (resuming from it would continue a different sample stream); use an "
            "unedited state, or state_dict(step=...) to resume at another step"
        )
    return status


def _int_field(
    state: Mapping[str, Any], key: str, kind: str, lo: int, hi: Optional[int] = None
) -> int:
    """``state[key]`` as an int in ``[lo, hi]``; bools, floats and strings are refused."""
    value = state.get(key)
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok or value < lo or (hi is not None and value > hi):
        where = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        got = "missing" if key not in state else f"{value!r} ({type(value).__name__})"
        raise ResumeStateError(f"{kind} state field {key!r} must be an integer {where}, got {got}")
    return int(value)


def _task_label(names: Optional[Sequence[str]], t: int) -> str:
    return f"task {t} ({names[t]!r})" if names is not None and t < len(names) else f"task {t}"


def _expected_draws(sampler: IndexSampler, position: int) -> Optional[tuple]:
    """Mean and variance of every task's draw count before ``position`` (task draws are
    independent categorical draws with the segment's probabilities), or None if too big."""
    seg, total = sampler.segment_size, sampler.total_samples
    inside = min(position, total)
    segments = -(-inside // seg) + (1 if position > total else 0)
    if segments * sampler.num_tasks > _MAX_EXPECTATION_CELLS:
        return None
    firsts = list(range(0, inside, seg))
    counts = [min(first + seg, inside) - first for first in firsts]
    if position > total:  # past the end the last segment's probabilities hold
        firsts.append(total)
        counts.append(position - total)
    if not firsts:
        return np.zeros(sampler.num_tasks), np.zeros(sampler.num_tasks)
    p = np.stack([sampler.probabilities_at(g) for g in firsts])
    n = np.asarray(counts, dtype=np.float64)
    return n @ p, n @ (p * (1 - p))


def _install_cursors(
    sampler: IndexSampler,
    state: Mapping[str, Any],
    position: int,
    kind: str,
    sealed: bool,
    names: Optional[Sequence[str]] = None,
) -> None:
    """Installs the state's cursors for ``position`` after checking them against what the
    sampler computes: recomputed exactly up to ``VERIFY_REPLAY_SAMPLES``; further in, a
    sealed state's are tested against their expected counts and an unsealed state's are
    not trusted (the sampler replays instead). A mismatch names the task."""
    cursors = state.get("cursors")
    if sampler.replacement:
        return  # with replacement no sample depends on cursors
    if cursors is None:
        return
    if state.get("position") != position or isinstance(state.get("position"), bool):
        raise ResumeStateError(
            f"{kind} state cursors are for sample {state.get('position')!r}, but its step "
            f"starts at sample {position}"
        )
    if not isinstance(cursors, (list, tuple)) or len(cursors) != sampler.num_tasks:
        got = len(cursors) if isinstance(cursors, (list, tuple)) else type(cursors).__name__
        raise ResumeStateError(
            f"{kind} state cursors must be a list of {sampler.num_tasks} integers (one per "
            f"task), got {got}"
        )
    for t, c in enumerate(cursors):
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0:
            raise ResumeStateError(
                f"{kind} state cursors: {_task_label(names, t)} has {c!r}; cursors are "
                "integers >= 0 (draws of the task before the resume point)"
            )
    if sum(int(c) for c in cursors) != position:
        raise ResumeStateError(
            f"{kind} state cursors sum to {sum(int(c) for c in cursors)}, but {position} "
            "samples precede the resume point (each sample draws one task)"
        )
    if position <= VERIFY_REPLAY_SAMPLES:
        truth = sampler.cursors(position)
        for t, (c, want) in enumerate(zip(cursors, truth)):
            if int(c) != want:
                raise ResumeStateError(
                    f"{kind} state cursors: {_task_label(names, t)} has {int(c)} draws "
                    f"before sample {position}, but the sampler computes {want}; the state "
                    "was edited or belongs to another stream"
                )
        return
    if not sealed:
        return  # not verifiable without a replay: let the sampler replay (slow, exact)
    expected = _expected_draws(sampler, position)
    if expected is not None:
        mean, var = expected
        for t, c in enumerate(cursors):
            spread = _CURSOR_SIGMAS * math.sqrt(var[t]) + 1.0
            if abs(int(c) - mean[t]) > spread:
                raise ResumeStateError(
                    f"{kind} state cursors: {_task_label(names, t)} has {int(c)} draws "
                    f"before sample {position}, but about {mean[t]:.0f} +- "
                    f"{math.sqrt(var[t]):.0f} are expected; the state was edited or "
                    "belongs to another stream"
                )
    try:
        sampler.set_cursors(position, [int(c) for c in cursors])
    except (ValueError, TypeError, OverflowError) as exc:
        raise ResumeStateError(f"{kind} state cursors do not fit this sampler: {exc}") from exc


#: ``batch_format`` values of :class:`TemperatureSampledDataset`.
BATCH_FORMATS = ("tempsample", "lerobot")
#: LeRobot's ``tolerance_s``: a delta timestamp must be this close to a whole frame.
TIMESTAMP_TOLERANCE_S = 1e-4


def deltas_from_timestamps(
    delta_timestamps: Mapping[str, Sequence[float]], fps: float
) -> Dict[str, List[int]]:
    """LeRobot's ``delta_timestamps`` (seconds) as frame deltas at ``fps``:
    ``{"action": [0.0, 0.1]}`` at 10 fps is ``{"action": [0, 1]}``. A time that is not a whole
    number of frames (within ``TIMESTAMP_TOLERANCE_S``) raises InvalidArgumentError."""
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (0 < fps < math.inf):
        raise InvalidArgumentError(f"fps must be a finite number > 0, got {fps!r}")
    if not isinstance(delta_timestamps, Mapping):
        raise InvalidArgumentError(
            "delta_timestamps must be a dict feature -> list of seconds, got "
            f"{type(delta_timestamps).__name__}"
        )
    out: Dict[str, List[int]] = {}
    for name, times in delta_timestamps.items():
        frames = []
        for t in list(times):
            if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)):
                raise InvalidArgumentError(f"delta_timestamps[{name!r}]: {t!r} is not a number")
            d = float(t) * fps
            if not math.isfinite(d) or abs(d - round(d)) / fps > TIMESTAMP_TOLERANCE_S:
                raise InvalidArgumentError(
                    f"delta_timestamps[{name!r}]: {t!r} s is not a whole number of frames at "
                    f"{fps} fps (nearest: {round(d) / fps if math.isfinite(d) else t!r} s)"
                )
            frames.append(int(round(d)))
        out[name] = frames
    return out


def _store_fps(store: Store, fps: Optional[float]) -> float:
    if fps is not None:
        return fps
    from tempsample_rs.ingest.combine import read_sources

    meta = read_sources(store)
    found = {s.get("metadata", {}).get("fps") for s in (meta or {}).get("sources", [])}
    if len(found) == 1 and None not in found:
        return float(found.pop())
    raise InvalidArgumentError(
        "delta_timestamps needs the store's frame rate: pass fps= (the store's sources.json "
        + ("records none" if not found or found == {None} else f"records several: {found}")
        + ")"
    )


def _merge_deltas(
    deltas: Optional[Dict[str, List[int]]], more: Dict[str, List[int]]
) -> Dict[str, List[int]]:
    both = sorted(set(deltas or {}) & set(more))
    if both:
        raise InvalidArgumentError(
            f"{', '.join(both)} in both deltas and delta_timestamps; give each feature once"
        )
    return {**(deltas or {}), **more}


class TemperatureSampledDataset(IterableDataset):
    """Batches of a store, temperature-sampled, for ``DataLoader(ds, batch_size=None)``.

    Args:
        store: A :class:`~tempsample_rs.Store` or a path to one.
        mixture: A ``TaskMixture`` over the store's tasks, or a temperature / ``Schedule`` /
            spec string such as ``"cosine:1:5"`` (temperature sampling over task sizes).
        batch_size: Samples per batch on each rank; the global batch is
            ``batch_size * world_size``.
        total_steps: Length of training in batches; schedule progress is step / total_steps.
        seed: Seed of the sample stream.
        deltas: Per-feature relative frame offsets, e.g. ``{"observation.state": [-1, 0],
            "action": range(16)}``: windows ``[B, T, ...]`` with ``<feature>_is_pad`` masks.
        features: Features to load (default all).
        replacement: Draw frames within a task with replacement (default: a fresh permutation
            of the task's frames per task epoch).
        rank, world_size: Default to torch.distributed's when it is initialised, else 0 and 1.
        size_unit: Task sizes for a tau/schedule mixture: ``"frames"`` or ``"episodes"``.
        gather_threads: Copy threads per gather (default 1 inside DataLoader workers, else
            the store's default).
        normalize: ``None`` (default), ``"mean_std"`` (``(x - mean) / max(std, 1e-8)``) or
            ``"min_max"`` (to [-1, 1]) for every float feature loaded, a dict feature -> mode
            (integer features named there come back as float32), or a
            :class:`~tempsample_rs.stats.Normalizer`. Uses the store's ``stats.json``
            (overall statistics), vectorised per batch; padded window rows are normalised
            too. Part of the configuration: a state saved with another mode is refused.
            :func:`tempsample_rs.stats.unnormalize` undoes it (e.g. for predicted actions).
        prefetch_batches: Remote stores (``Store.open(url, ...)``): while a batch is gathered,
            download in the background the shards of this worker's next ``prefetch_batches``
            batches (default 4; ``0`` turns it off). Only timing changes: the batches, their
            order and ``state_dict`` are the same. Ignored for local stores.
        batch_format: ``"tempsample"`` (default) or ``"lerobot"``: LeRobot's batch
            conventions, i.e. a ``task`` entry (the list of the samples' task strings: the
            task's instruction, else its name) and features of shape ``[1]`` as ``[B]``
            (windows ``[B, T]``) instead of ``[B, 1]``.
        drop_n_last_frames: Never sample the last ``n`` frames of an episode (LeRobot's
            ``EpisodeAwareSampler``: an action chunk starting there would be mostly padding).
            Episodes of at most ``n`` frames are not sampled; task sizes for a tau/schedule
            mixture count the frames that can be sampled.
        delta_timestamps: Windows in seconds, LeRobot's form (``{"action": [0.0, 0.1, ...]}``),
            converted to frame deltas with ``fps``; each time must be a whole number of
            frames within 1e-4 s (LeRobot's ``tolerance_s``). Merged with ``deltas`` (a
            feature may be in only one of them).
        fps: Frames per second of the store, for ``delta_timestamps``; default: the ``fps``
            that the sources recorded in ``sources.json`` (LeRobot imports), if they agree.
        locality: A :class:`~tempsample_rs.ShardLocal` (without replacement only): each
            task's frames are read ``window`` blocks (never crossing a shard) at a time, so a
            remote store's cache holds a bounded working set; the task shares are unchanged.
            Its ``shard_starts`` are filled from ``store.shard_frame_starts``. Part of the
            configuration: a state saved with other locality settings is refused. Warns
            (``UserWarning``) when the store's ``cache_bytes`` is below
            ``sampler.working_set_bytes(store)``. See ``docs/remote.md``. Not with
            ``drop_n_last_frames`` (its blocks are laid out over the store's frames).
        image_layout: Image features (``"dtype": "image"``, stored ``[H, W, C]``) come out as
            uint8 ``[B, C, H, W]`` (``[B, T, C, H, W]`` with deltas), torchvision's layout,
            with the default ``"chw"``; ``"hwc"`` keeps the stored layout.
        image_size: ``(h, w)`` to resize image features to after decoding, in the Rust core
            (GIL released, on the gather threads): antialiased bilinear, the triangle filter
            widened by the scale factor when shrinking, as Pillow's ``BILINEAR`` (equal to
            Pillow where it filters the width first, else within 1 per pixel; torchvision's
            ``antialias=True`` bilinear agrees within 1). ``None`` keeps the stored size.
        transform: ``transform(batch, generator) -> batch``, called on every batch (a dict of
            tensors, images decoded) where the batch is made: inside the DataLoader worker,
            or in the main process with ``num_workers=0``. ``generator`` is a
            ``torch.Generator`` seeded from (seed, step, rank), and torch's global RNG is
            seeded the same way for the call (restored after it), so augmentations drawing
            from either (e.g. torchvision ``transforms.v2``) repeat exactly: for any number of
            workers and after a resume. Not part of the resume configuration.

    Each batch is a dict of tensors: the features (and windows), ``*_is_pad``, ``index``,
    ``episode_index``, ``frame_index``, ``task_index`` (int64 ``[B]``) and ``step`` (0-d);
    with ``batch_format="lerobot"`` also ``task`` (a list of strings).
    ``len(ds)`` is the number of batches this rank yields from the current start step.
    """

    def __init__(
        self,
        store: Union[Store, str, os.PathLike],
        mixture: MixtureLike,
        batch_size: int,
        total_steps: int,
        seed: int = 0,
        deltas: Optional[Mapping[str, Sequence[int]]] = None,
        features: Optional[Sequence[str]] = None,
        replacement: bool = False,
        rank: Optional[int] = None,
        world_size: Optional[int] = None,
        size_unit: str = "frames",
        gather_threads: Optional[int] = None,
        normalize: Any = None,
        prefetch_batches: Optional[int] = None,
        batch_format: str = "tempsample",
        drop_n_last_frames: int = 0,
        delta_timestamps: Optional[Mapping[str, Sequence[float]]] = None,
        fps: Optional[float] = None,
        locality: Optional[ShardLocal] = None,
        image_layout: str = "chw",
        image_size: Optional[Sequence[int]] = None,
        transform: Optional[Callable[..., Mapping[str, torch.Tensor]]] = None,
    ) -> None:
        super().__init__()
        if locality is not None and not isinstance(locality, ShardLocal):
            raise InvalidArgumentError(
                f"locality must be a tempsample_rs.ShardLocal or None, got {locality!r}"
            )
        if batch_format not in BATCH_FORMATS:
            raise InvalidArgumentError(
                f"batch_format must be one of {', '.join(map(repr, BATCH_FORMATS))}, "
                f"got {batch_format!r}"
            )
        self.batch_format = batch_format
        if (
            isinstance(drop_n_last_frames, bool)
            or not isinstance(drop_n_last_frames, (int, np.integer))
            or drop_n_last_frames < 0
        ):
            raise InvalidArgumentError(
                f"drop_n_last_frames must be an integer >= 0, got {drop_n_last_frames!r}"
            )
        self.drop_n_last_frames = int(drop_n_last_frames)
        if locality is not None and self.drop_n_last_frames:
            raise InvalidArgumentError(
                "locality= and drop_n_last_frames= cannot be combined: locality blocks are "
                "laid out over the store's frames, drop_n_last_frames samples fewer"
            )
        if prefetch_batches is not None and (
            isinstance(prefetch_batches, bool)
            or not isinstance(prefetch_batches, (int, np.integer))
            or prefetch_batches < 0
        ):
            raise InvalidArgumentError(
                f"prefetch_batches must be an integer >= 0 or None, got {prefetch_batches!r}"
            )
        self.prefetch_batches = 4 if prefetch_batches is None else int(prefetch_batches)
        self.store = store if isinstance(store, Store) else Store.open(store)
        self.batch_size = _positive_int(batch_size, "batch_size")
        self.total_steps = _positive_int(total_steps, "total_steps")
        self.rank, self.world_size = _rank_and_world(rank, world_size)
        self.global_batch_size = self.batch_size * self.world_size
        self.deltas = None if deltas is None else {k: list(v) for k, v in deltas.items()}
        if delta_timestamps is not None:
            self.deltas = _merge_deltas(
                self.deltas, deltas_from_timestamps(delta_timestamps, _store_fps(self.store, fps))
            )
        self.features = None if features is None else list(features)
        self.gather_threads = gather_threads
        lengths, tasks = self.store.episode_lengths, self.store.episode_tasks
        # Episodes the sampler sees (all, or those longer than drop_n_last_frames, shortened).
        self._episodes: Optional[np.ndarray] = None
        if self.drop_n_last_frames:
            kept = lengths > self.drop_n_last_frames
            if not kept.any():
                raise InvalidArgumentError(
                    f"drop_n_last_frames={self.drop_n_last_frames} leaves no frame to sample: "
                    f"the longest episode has {int(lengths.max())} frames"
                )
            self._episodes = np.flatnonzero(kept).astype(np.int64)
            lengths, tasks = lengths[kept] - self.drop_n_last_frames, tasks[kept]
        sizes = task_sizes(lengths, tasks, size_unit, self.store.num_tasks)
        self.mixture = resolve_mixture(mixture, sizes)
        steps_per_segment = max(1, math.ceil(self.total_steps / DEFAULT_SEGMENTS))
        if locality is not None:
            locality = locality.with_shard_starts(self.store.shard_frame_starts)
        self.locality = locality
        self.sampler = IndexSampler(
            lengths,
            tasks,
            self.mixture,
            self.total_steps * self.global_batch_size,
            seed=seed,
            replacement=replacement,
            segment_size=steps_per_segment * self.global_batch_size,
            num_tasks=self.store.num_tasks,
            locality=locality,
        )
        self.seed = seed
        manifest = self.store.manifest
        # Everything the global stream depends on; the world size is deliberately absent so
        # that a checkpoint resumes on another number of ranks (elastic).
        self._config = {
            "store": _digest({"shards": manifest["shards"], "episodes": manifest["episodes"]}),
            "sampler": self.sampler.fingerprint,
            "mixture": self.mixture.describe()[:200],
            "seed": int(seed),
            "replacement": bool(replacement),
            "total_steps": self.total_steps,
            "global_batch_size": self.global_batch_size,
        }
        if self.drop_n_last_frames:  # absent otherwise: states saved before it stay valid
            self._config["drop_n_last_frames"] = self.drop_n_last_frames
        if locality is not None:
            # Only when on, so configurations without locality keep their fingerprints.
            self._config["locality"] = (
                f"ShardLocal(window={locality.window}, block_frames={locality.block_frames})"
            )
            self._warn_if_cache_too_small()
        self._normalizer = normalizer_for_store(self.store, normalize, self.features)
        if image_layout not in ("chw", "hwc"):
            raise InvalidArgumentError(f"image_layout must be 'chw' or 'hwc', got {image_layout!r}")
        self.image_layout = image_layout
        self.image_size = _image_size(image_size)
        if transform is not None and not callable(transform):
            raise InvalidArgumentError(
                f"transform must be a callable (batch, generator) -> batch, got {transform!r}"
            )
        self.transform = transform
        self._config["normalize"] = (
            None if self._normalizer is None else self._normalizer.describe()
        )
        self._start_step = 0
        self._next_step = 0
        self._worker_resume: Optional[Dict[str, int]] = None
        self._core: Optional[BatchCore] = None
        self._layout: List[Any] = []

    def _warn_if_cache_too_small(self) -> None:
        cache = self.store.cache_bytes
        if cache is None:
            return
        need = self.sampler.working_set_bytes(self.store)
        if cache < need:
            warnings.warn(
                f"cache_bytes = {cache} is below the {need} bytes the locality windows need "
                f"(sampler.working_set_bytes: window={self.sampler.locality.window} blocks of "
                f"each of {self.store.num_tasks} tasks, plus the next window): shards will be "
                "evicted before their window is done and downloaded again; raise cache_bytes "
                "or lower ShardLocal.window",
                UserWarning,
                stacklevel=3,
            )

    # -- stream --------------------------------------------------------------------------

    @property
    def fingerprint(self) -> str:
        """A digest of everything the sample stream depends on."""
        return _digest(self._config)

    def __len__(self) -> int:
        return max(0, self.total_steps - self._start_step)

    def _steps(self) -> range:
        info = get_worker_info()
        if info is None:
            return range(self._start_step, self.total_steps)
        resume = self._worker_resume
        if resume and resume["id"] == info.id and resume["num_workers"] == info.num_workers:
            return range(resume["next_step"], self.total_steps, info.num_workers)
        return range(self._start_step + info.id, self.total_steps, info.num_workers)

    def sample_indices(self, step: int) -> Dict[str, np.ndarray]:
        """This rank's part of global batch ``step``: task/episode/frame/global index arrays."""
        start, count = rank_slice(step, self.global_batch_size, self.world_size, self.rank)
        drawn = self.sampler.sample(start, count)
        if self._episodes is not None:  # the sampler's episodes -> the store's
            episode = self._episodes[drawn["episode_index"]]
            drawn["episode_index"] = episode
            drawn["index"] = self.store.episode_starts[episode] + drawn["frame_index"]
        return drawn

    def batch_arrays(
        self, step: int, out: Optional[Mapping[str, np.ndarray]] = None
    ) -> Dict[str, np.ndarray]:
        """Batch ``step`` of this rank as numpy arrays (random access; no iterator state).
        ``out``: arrays from an earlier batch to fill in place (see ``Store.gather``)."""
        threads = self._threads()
        # drop_n_last_frames: the sampler's frame ids index the shortened episodes, so the
        # ids are mapped to the store's (sample_indices) before the gather.
        if out is None and not self.store.is_remote and self._episodes is None:
            # One core call: sample the rank's slice and gather it into one fresh buffer.
            batch = dict(self._batch_core().batch(step, threads))
        else:
            drawn = self.sample_indices(step)
            batch = self.store.gather(
                drawn["index"],
                deltas=self.deltas,
                features=self.features,
                episode_index=drawn["episode_index"],
                threads=threads,
                out=out,
            )
        if self._normalizer is not None:
            batch = self._normalizer.normalize(batch, inplace=True)
        return batch

    def _threads(self) -> Optional[int]:
        if self.gather_threads is None and get_worker_info() is not None:
            return 1  # workers already run in parallel; don't oversubscribe the cores
        return self.gather_threads

    def _batch_core(self) -> BatchCore:
        """The core object that samples and gathers a batch in one call (built on first use,
        so that each DataLoader worker builds its own after fork or unpickling)."""
        if self._core is None:
            names = self.store._select(self.features)
            windows = self.store._windows(self.deltas, names, self.features is not None)
            requests = [(n, windows[n].tolist() if n in windows else None) for n in names]
            specs = self.store.features
            images = [n for n in names if specs[n].get("dtype") == "image"]
            self._core = BatchCore(
                self.store._core,
                self.sampler,
                self.batch_size,
                self.world_size,
                self.rank,
                requests,
                images,
                self.image_layout,
                self.image_size,
            )
            self._layout = [
                (key, np.dtype(dtype), tuple(shape), off, n, _TORCH_DTYPES[dtype])
                for key, dtype, shape, off, n in self._core.layout
            ]
        return self._core

    def _fill(self, step: int, raw: np.ndarray) -> None:
        """Samples and gathers batch ``step`` into the batch buffer ``raw``."""
        core, threads = self._batch_core(), self._threads()
        remote = self.store._remote
        if remote is None:
            core.fill(step, raw, threads)
            return
        core.fill(step, raw, threads, gather=False)
        key, dtype, shape, off, n, _ = next(s for s in self._layout if s[0] == "index")
        index = raw[off : off + n].view(dtype)
        with remote.acquire(self.store._shards_of(index)):
            core.gather_into(raw, threads)

    def _batch_tensors(self, step: int) -> Dict[str, torch.Tensor]:
        """The batch as tensors. In a DataLoader worker they are views of one storage, so the
        worker ships one shared-memory segment per batch instead of one per array. In the main
        process that layout only costs time (40-80 us a batch of 256 windows: the storage and
        the views), so the batch's arrays (views of one core buffer) are wrapped as they are."""
        if get_worker_info() is None or self._episodes is not None:
            return {k: torch.from_numpy(v) for k, v in self.batch_arrays(step).items()}
        core = self._batch_core()
        storage = torch.empty(core.nbytes, dtype=torch.uint8)
        raw = storage.numpy()
        self._fill(step, raw)
        batch: Dict[str, torch.Tensor] = {}
        if self._normalizer is None:
            for key, _, shape, off, n, torch_dtype in self._layout:
                batch[key] = storage[off : off + n].view(torch_dtype).view(shape)
            return batch
        arrays = {
            key: raw[off : off + n].view(dtype).reshape(shape)
            for key, dtype, shape, off, n, _ in self._layout
        }
        views = dict(arrays)
        arrays = self._normalizer.normalize(arrays, inplace=True)
        for key, _, shape, off, n, torch_dtype in self._layout:
            if arrays.get(key) is views[key]:
                batch[key] = storage[off : off + n].view(torch_dtype).view(shape)
        for key, value in arrays.items():
            if key not in batch:  # replaced after the gather (e.g. normalised): its own storage
                batch[key] = torch.from_numpy(value)
        return batch

    def _lerobot_conventions(self, batch: Dict[str, Any]) -> None:
        """In place: ``task`` strings, and shape-[1] features without their last axis."""
        texts = self._task_texts()
        batch["task"] = [texts[t] for t in batch["task_index"].tolist()]
        for name, spec in self.store.features.items():
            if name in batch and list(spec["shape"]) == [1]:
                batch[name] = batch[name].squeeze(-1)

    def _task_texts(self) -> List[str]:
        texts = getattr(self, "_texts", None)
        if texts is None:
            instructions = self.store.task_instructions
            texts = [i if i else n for n, i in zip(self.store.task_names, instructions)]
            self._texts = texts
        return texts

    def _transformed(self, batch: Dict[str, torch.Tensor], step: int) -> Dict[str, torch.Tensor]:
        seed = transform_seed(self.seed, step, self.rank)
        generator = torch.Generator().manual_seed(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            out = self.transform(batch, generator)  # type: ignore[misc]
        if not isinstance(out, Mapping):
            raise InvalidArgumentError(
                f"transform must return the batch (a dict of tensors), got {type(out).__name__}"
            )
        return dict(out)

    def __getstate__(self) -> Dict[str, Any]:
        # The core batch object holds raw store handles; a spawned worker builds its own.
        state = dict(self.__dict__)
        state["_core"] = None
        return state

    def _prefetch_shards(self, step: int) -> List[int]:
        """Shards batch ``step`` of this rank reads (windows stay inside their episode, so
        inside its shard)."""
        drawn = self.sample_indices(step)
        return np.unique(self.store.episode_shards[drawn["episode_index"]]).tolist()

    def __iter__(self) -> Iterator[Dict[str, torch.Tensor]]:
        steps = self._steps()
        ahead = self.prefetch_batches if self.store.is_remote else 0
        queued = 0  # steps[:queued] have been handed to the prefetcher
        for k, step in enumerate(steps):
            # Before gathering batch k, queue this worker's batches k+1 .. k+ahead (pure
            # calls of the sampler: the stream is not touched).
            queued = max(queued, k + 1)
            while ahead and queued < min(len(steps), k + 1 + ahead):
                self.store.prefetch_shards(self._prefetch_shards(steps[queued]))
                queued += 1
            batch = self._batch_tensors(step)
            if self.transform is not None:
                batch = self._transformed(batch, step)
            if self.batch_format == "lerobot":
                self._lerobot_conventions(batch)
            batch["step"] = torch.tensor(step, dtype=torch.int64)
            # Set before yielding: once the consumer holds batch `step`, it has step + 1.
            self._next_step = step + 1
            info = get_worker_info()
            if info is not None:
                self._worker_resume = {
                    "id": info.id,
                    "num_workers": info.num_workers,
                    "next_step": step + info.num_workers,
                }
            yield batch

    def sampling_report(
        self, start_step: int = 0, end_step: Optional[int] = None
    ) -> Dict[str, Any]:
        """Target vs realised task shares, samples, epochs and frame coverage over global
        batches ``[start_step, end_step)`` (default: the whole run). See
        :func:`tempsample_rs.reporting.sampling_report`."""
        from tempsample_rs.reporting import sampling_report

        end_step = self.total_steps if end_step is None else end_step
        g = self.global_batch_size
        return sampling_report(self.sampler, start_step * g, end_step * g, self.store.task_names)

    # -- resume ----------------------------------------------------------------------------

    def state_dict(self, step: Optional[int] = None) -> Dict[str, Any]:
        """A small JSON-able state that resumes at batch ``step``.

        ``step`` defaults to the number of batches this process's iterator has handed out
        (exact for ``num_workers=0`` and inside workers, which is where torchdata's
        ``StatefulDataLoader`` calls it). With a plain DataLoader and workers, pass the number
        of batches the training loop has received (``int(batch["step"]) + 1``).
        """
        if step is None:
            step = max(self._next_step, self._start_step)
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise InvalidArgumentError(f"step must be an integer >= 0, got {step!r}")
        step = int(step)
        position = step * self.global_batch_size
        state: Dict[str, Any] = {
            "version": STATE_VERSION,
            "step": step,
            "position": position,
            "cursors": _cursors_for(self.sampler, position),
            "config": dict(self._config),
        }
        info = get_worker_info()
        if info is not None and self._worker_resume is not None:
            state["worker"] = dict(self._worker_resume)
        return _seal(state)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resumes at ``state["step"]`` (on any world size and number of workers with the same
        global batch).

        Every field is checked before anything changes: the configuration (another store,
        seed, schedule, ... is refused, naming the field), the types and ranges of ``step``
        and of the ``worker`` section that a DataLoader worker adds (its id, worker count and
        next step, consistent with ``step``), the ``check`` digest, and the per-task cursors
        against what the sampler computes (see ``VERIFY_REPLAY_SAMPLES``). Anything wrong
        raises ResumeStateError naming the field (or task)."""
        state = _check_state(state, self._config, "dataset")
        step = _int_field(state, "step", "dataset", 0, self.total_steps)
        worker = self._check_worker_section(state, step)
        # Cursors first (a mismatch found by recomputing names the task), then the digest.
        _install_cursors(
            self.sampler,
            state,
            step * self.global_batch_size,
            "dataset",
            bool(_seal_status(state)),
            self.store.task_names,
        )
        _check_seal(state, "dataset")
        info = get_worker_info()
        if worker is not None and info is not None:
            if (worker["id"], worker["num_workers"]) != (info.id, info.num_workers):
                raise ResumeStateError(
                    f"dataset state is of DataLoader worker {worker['id']} of "
                    f"{worker['num_workers']}, but was loaded into worker {info.id} of "
                    f"{info.num_workers}"
                )
        self._start_step = step
        self._next_step = step
        self._worker_resume = worker if info is not None else None

    def _check_worker_section(self, state: Mapping[str, Any], step: int) -> Optional[Dict]:
        """The ``worker`` section of a state, validated: types, ranges, and consistency with
        the state's ``step`` (the worker saved ``step`` = its last batch + 1 and
        ``next_step`` = its last batch + its worker count)."""
        worker = state.get("worker")
        if worker is None:
            return None
        keys = {"id", "num_workers", "next_step"}
        if not isinstance(worker, Mapping) or set(worker) != keys:
            got = sorted(worker) if isinstance(worker, Mapping) else type(worker).__name__
            raise ResumeStateError(
                f"dataset state field 'worker' must be a dict with keys {sorted(keys)}, got {got}"
            )
        num = _int_field(worker, "num_workers", "dataset state worker", 1, 1 << 16)
        wid = _int_field(worker, "id", "dataset state worker", 0, num - 1)
        nxt = _int_field(worker, "next_step", "dataset state worker", 0, self.total_steps + num)
        if nxt != step + num - 1:
            raise ResumeStateError(
                f"dataset state of worker {wid} has next_step {nxt}, but its step is {step}: "
                f"a worker of {num} that handed out batch {step - 1} runs batch "
                f"{step + num - 1} next (an edited next_step would replay or skip batches)"
            )
        return {"id": wid, "num_workers": num, "next_step": nxt}

    def check_loader_state(self, loader_state: Mapping[str, Any]) -> None:
        """Checks a whole ``StatefulDataLoader.state_dict()`` over this dataset before
        ``loader.load_state_dict``: each worker's section (as ``load_state_dict`` does) and
        their consistency: one configuration, worker ids ``0..N-1``, and next batches that
        are N consecutive steps in round-robin order after the worker that delivered last
        (so no batch is replayed or skipped). Raises
        ResumeStateError naming the worker and field."""
        if not isinstance(loader_state, Mapping):
            raise ResumeStateError(
                f"loader state must be a dict, got {type(loader_state).__name__}"
            )
        snapshot = loader_state.get("_snapshot")
        if snapshot is None:  # num_workers=0: the dataset's own state
            inner = loader_state.get("dataset_state")
            if inner is not None:
                self._check_full(inner, None)
            return
        workers = snapshot.get("_worker_snapshots") if isinstance(snapshot, Mapping) else None
        if not isinstance(workers, Mapping) or not workers:
            raise ResumeStateError("loader state has no '_snapshot._worker_snapshots' section")
        nexts: Dict[int, int] = {}
        for key, wstate in workers.items():
            if not isinstance(wstate, Mapping) or "dataset_state" not in wstate:
                raise ResumeStateError(f"loader state worker {key!r} has no dataset_state")
            wid = wstate.get("worker_id")
            if isinstance(wid, bool) or not isinstance(wid, int) or key != f"worker_{wid}":
                raise ResumeStateError(f"loader state worker {key!r} has worker_id {wid!r}")
            nexts[wid] = self._check_full(wstate["dataset_state"], (wid, len(workers)))
        if sorted(nexts) != list(range(len(workers))):
            raise ResumeStateError(f"loader state workers are {sorted(nexts)}, not 0..N-1")
        # The loader takes batches round-robin, in order: the worker after the one that
        # delivered last runs the next step, the others the steps after it, in turn.
        num = len(workers)
        last = snapshot.get("_last_yielded_worker_id")
        if isinstance(last, bool) or not isinstance(last, int) or not 0 <= last < num:
            raise ResumeStateError(
                f"loader state '_last_yielded_worker_id' is {last!r}, not a worker 0..{num - 1}"
            )
        first = nexts[(last + 1) % num]
        want = {(last + 1 + k) % num: first + k for k in range(num)}
        if nexts != want:
            raise ResumeStateError(
                "loader state workers resume at steps "
                + ", ".join(f"worker {w}: {n}" for w, n in sorted(nexts.items()))
                + f"; after worker {last} delivered last, {num} workers resume at {num} "
                "consecutive steps in turn ("
                + ", ".join(f"worker {w}: {n}" for w, n in sorted(want.items()))
                + "), otherwise batches are replayed or skipped"
            )

    def _check_full(self, state: Any, worker: Optional[tuple]) -> int:
        """Validates one saved dataset state (no side effects); returns the step the worker
        (or the process) runs next."""
        state = _check_state(state, self._config, "dataset")
        step = _int_field(state, "step", "dataset", 0, self.total_steps)
        section = self._check_worker_section(state, step)
        _check_seal(state, "dataset")
        if worker is None:
            return step
        wid, num = worker
        if section is None:  # the worker had not handed out a batch yet
            return step + wid
        if (section["id"], section["num_workers"]) != (wid, num):
            raise ResumeStateError(
                f"dataset state of loader worker {wid} of {num} says it is worker "
                f"{section['id']} of {section['num_workers']}"
            )
        return section["next_step"]

    def __repr__(self) -> str:
        return (
            f"TemperatureSampledDataset(store={str(self.store.path)!r}, mixture={self.mixture!r}, "
            f"batch_size={self.batch_size}, total_steps={self.total_steps}, rank={self.rank}, "
            f"world_size={self.world_size}, start_step={self._start_step})"
        )


class TemperatureSampler(Sampler[int]):
    """Temperature-sampled frame indices for a map-style dataset.

    Args:
        episode_index: Episode of each frame of the dataset (length ``len(dataset)``); frames
            of an episode need not be contiguous.
        task_index: Task of each frame (constant within an episode).
        mixture: A ``TaskMixture`` or a temperature / ``Schedule`` / spec like ``"cosine:1:5"``.
        num_samples: Indices this rank yields per epoch (as ``WeightedRandomSampler``).
        seed, replacement: As for the dataset.
        rank, world_size: Default to torch.distributed's when initialised, else 0 and 1.
        batch_size: The DataLoader's per-rank batch size; ranks take contiguous slices of each
            global batch of ``batch_size * world_size`` samples.
        num_epochs: Epochs the schedule spans (progress runs over all of them). An epoch
            past them raises ``InvalidArgumentError``.
        size_unit: ``"frames"`` or ``"episodes"`` for tau/schedule mixtures.

    Epochs: until :meth:`set_epoch` is called, each new iterator after the first starts the
    next epoch (so a loop that never calls ``set_epoch``, like LeRobot's, still moves along
    the schedule instead of repeating epoch 0); once it is called, the epoch is what it set.
    ``state_dict`` records the epoch either way, so resuming is exact.

    HF Accelerate: ``accelerator.prepare(loader)`` shards the loader's batches over its
    processes again, so build the sampler for one process, ``rank=0, world_size=1``, with the
    per-process ``batch_size``: process r then receives global batches r, r + W, ... of the
    single-process stream (together: the whole stream, once). A sampler built with its own
    rank and world size under ``prepare`` would give each process half of its share.
    """

    def __init__(
        self,
        episode_index: Any,
        task_index: Any,
        mixture: MixtureLike,
        num_samples: int,
        seed: int = 0,
        replacement: bool = False,
        rank: Optional[int] = None,
        world_size: Optional[int] = None,
        batch_size: int = 1,
        num_epochs: int = 1,
        size_unit: str = "frames",
    ) -> None:
        ep = np.asarray(episode_index)
        tk = np.asarray(task_index)
        if ep.ndim != 1 or tk.shape != ep.shape or ep.size == 0:
            raise InvalidArgumentError(
                f"episode_index {ep.shape} and task_index {tk.shape} must be non-empty, 1-D and "
                "of equal length (one entry per frame)"
            )
        for name, arr in (("episode_index", ep), ("task_index", tk)):
            if arr.dtype.kind not in "iu":
                raise InvalidArgumentError(f"{name} must be integers, got dtype {arr.dtype}")
        if tk.min() < 0:
            raise InvalidArgumentError(f"task_index holds {tk.min()}; task ids are >= 0")
        order = np.argsort(ep, kind="stable")
        contiguous = bool(np.all(order == np.arange(len(ep))))
        ep_sorted = ep[order]
        tk_sorted = tk[order]
        starts = np.flatnonzero(np.concatenate([[True], ep_sorted[1:] != ep_sorted[:-1]]))
        lengths = np.diff(np.concatenate([starts, [len(ep)]]))
        episode_tasks = tk_sorted[starts]
        per_frame = np.repeat(episode_tasks, lengths)
        bad = np.flatnonzero(per_frame != tk_sorted)
        if bad.size:
            row = int(order[bad[0]])
            group = int(np.searchsorted(starts, bad[0], side="right")) - 1
            within = int(bad[0] - starts[group])  # the episode's rows in dataset order
            raise InvalidArgumentError(
                f"dataset row {row} (frame {within} of episode {int(ep[row])}) has task "
                f"{int(tk[row])}, but the episode's first frame has task "
                f"{int(per_frame[bad[0]])}; one task per episode"
            )
        # The engine numbers frames episode by episode; map back to dataset indices.
        self._order = None if contiguous else order.astype(np.int64)
        self.num_samples = _positive_int(num_samples, "num_samples")
        self.batch_size = _positive_int(batch_size, "batch_size")
        self.num_epochs = _positive_int(num_epochs, "num_epochs")
        self.rank, self.world_size = _rank_and_world(rank, world_size)
        self.global_batch_size = self.batch_size * self.world_size
        self.steps_per_epoch = math.ceil(self.num_samples / self.batch_size)
        num_tasks = int(tk.max()) + 1
        sizes = task_sizes(lengths, episode_tasks, size_unit, num_tasks)
        self.mixture = resolve_mixture(mixture, sizes)
        total_steps = self.steps_per_epoch * self.num_epochs
        self.sampler = IndexSampler(
            lengths,
            episode_tasks,
            self.mixture,
            total_steps * self.global_batch_size,
            seed=seed,
            replacement=replacement,
            segment_size=max(1, math.ceil(total_steps / DEFAULT_SEGMENTS)) * self.global_batch_size,
            num_tasks=num_tasks,
        )
        self._config = {
            "sampler": self.sampler.fingerprint,
            "order": _digest({"order": None if contiguous else order[:1000].tolist()}),
            "seed": int(seed),
            "num_samples": self.num_samples,
            "global_batch_size": self.global_batch_size,
            "num_epochs": self.num_epochs,
        }
        self.epoch = 0
        self._start = 0  # samples of this epoch already consumed (resume point)
        self._yielded = 0
        # Until set_epoch() is called, each new iterator after the first starts the next
        # epoch (training loops like LeRobot's never call set_epoch).
        self._auto_epoch = True
        self._iterated = False

    def __len__(self) -> int:
        return self.num_samples

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch's part of the stream (epochs continue the same global stream).
        Once called, epochs no longer advance by themselves on each new iterator."""
        if isinstance(epoch, bool) or not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise InvalidArgumentError(f"epoch must be an integer >= 0, got {epoch!r}")
        self._check_epoch(int(epoch))
        if epoch != self.epoch:
            self._start = 0
        self.epoch = int(epoch)
        self._auto_epoch = False

    def _check_epoch(self, epoch: int) -> None:
        if epoch >= self.num_epochs:
            raise InvalidArgumentError(
                f"epoch {epoch} is past the {self.num_epochs} epoch(s) the sampler was built "
                f"for (num_epochs={self.num_epochs}: the schedule spans them); build it with a "
                "larger num_epochs"
            )

    def _next_start(self) -> int:
        """Where the next iterator starts in its epoch (0 when it will start a new one)."""
        advance = self._auto_epoch and (self._iterated or self._start >= self.num_samples)
        return 0 if advance else self._start

    def _begin_iteration(self) -> None:
        """Called as an iterator starts: without set_epoch, a new iterator after one that has
        run (or after a state saved at the end of an epoch) starts the next epoch."""
        if self._auto_epoch and (self._iterated or self._start >= self.num_samples):
            self._check_epoch(self.epoch + 1)
            self.epoch += 1
            self._start = 0
        self._iterated = True

    def batches(self) -> Iterator[np.ndarray]:
        """Index arrays, one per step, of this rank for the rest of the current epoch."""
        first_step, skip = divmod(self._start, self.batch_size)
        base = self.epoch * self.steps_per_epoch
        for j in range(first_step, self.steps_per_epoch):
            start, count = rank_slice(base + j, self.global_batch_size, self.world_size, self.rank)
            count = min(count, self.num_samples - j * self.batch_size)
            idx = self.sampler.sample(start, count)["index"]
            if self._order is not None:
                idx = self._order[idx]
            if skip:
                idx, skip = idx[skip:], 0
            yield idx

    def __iter__(self) -> Iterator[int]:
        self._begin_iteration()
        self._yielded = self._start
        for idx in self.batches():
            for i in idx.tolist():
                self._yielded += 1
                yield i

    def _position(self, epoch: int, consumed: int) -> int:
        """First sample of the global batch that holds this rank's next index."""
        return (epoch * self.steps_per_epoch + consumed // self.batch_size) * (
            self.global_batch_size
        )

    def state_dict(self, consumed: Optional[int] = None) -> Dict[str, Any]:
        """State resuming after ``consumed`` samples of the current epoch (default: the
        number this iterator has yielded, exact with ``num_workers=0``). It carries the
        per-task cursors of the resume point, so resuming needs no replay of the draws
        before it (milliseconds at any step)."""
        if consumed is not None and (
            isinstance(consumed, bool)
            or not isinstance(consumed, (int, np.integer))
            or not 0 <= consumed <= self.num_samples
        ):
            raise InvalidArgumentError(
                f"consumed must be an integer in [0, {self.num_samples}], got {consumed!r}"
            )
        done = self._yielded if consumed is None else int(consumed)
        position = self._position(self.epoch, done)
        return _seal(
            {
                "version": STATE_VERSION,
                "epoch": self.epoch,
                "consumed": done,
                "position": position,
                "cursors": _cursors_for(self.sampler, position),
                "config": dict(self._config),
            }
        )

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resumes after ``state["consumed"]`` samples of epoch ``state["epoch"]``. Every
        field is checked first (types, ``epoch`` < ``num_epochs``, ``consumed`` <=
        ``num_samples``, the ``check`` digest, the cursors against what the sampler
        computes); anything wrong raises ResumeStateError naming the field or task."""
        state = _check_state(state, self._config, "sampler")
        epoch = _int_field(state, "epoch", "sampler", 0, self.num_epochs - 1)
        consumed = _int_field(state, "consumed", "sampler", 0, self.num_samples)
        if "cursors" in state:
            _install_cursors(
                self.sampler,
                state,
                self._position(epoch, consumed),
                "sampler",
                bool(_seal_status(state)),
            )
        _check_seal(state, "sampler")
        self.epoch, self._start, self._yielded = epoch, consumed, consumed
        self._iterated = False  # the next iterator continues the loaded epoch


class TemperatureBatchSampler(TemperatureSampler):
    """The batch form of :class:`TemperatureSampler`: yields lists of ``batch_size`` indices,
    for ``DataLoader(dataset, batch_sampler=...)`` (feeds ``dataset.__getitems__``)."""

    def __len__(self) -> int:
        return self.steps_per_epoch - self._next_start() // self.batch_size

    def __iter__(self) -> Iterator[List[int]]:  # type: ignore[override]
        self._begin_iteration()
        self._yielded = self._start
        for idx in self.batches():
            self._yielded += len(idx)
            yield idx.tolist()


def save_state(path: Union[str, os.PathLike], state: Mapping[str, Any]) -> None:
    """Writes a state dict as JSON atomically (temp file, fsync, rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_state(path: Union[str, os.PathLike]) -> Dict[str, Any]:
    """Reads a state written by :func:`save_state`."""
    with open(path) as f:
        return json.load(f)
