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
    "STATE_VERSION",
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
    if state.get("version") != STATE_VERSION:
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


def _install_cursors(sampler: IndexSampler, state: Mapping[str, Any], position: int) -> None:
    cursors = state.get("cursors")
    if cursors is None or sampler.replacement:
        return
    if state.get("position") != position:
        raise ResumeStateError(
            f"state cursors are for sample {state.get('position')!r}, expected {position}"
        )
    try:
        sampler.set_cursors(position, cursors)
    except ValueError as exc:
        raise ResumeStateError(f"state cursors do not fit this sampler: {exc}") from exc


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
        locality: A :class:`~tempsample_rs.ShardLocal` (without replacement only): each
            task's frames are read ``window`` blocks (never crossing a shard) at a time, so a
            remote store's cache holds a bounded working set; the task shares are unchanged.
            Its ``shard_starts`` are filled from ``store.shard_frame_starts``. Part of the
            configuration: a state saved with other locality settings is refused. Warns
            (``UserWarning``) when the store's ``cache_bytes`` is below
            ``sampler.working_set_bytes(store)``. See ``docs/remote.md``.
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
    ``episode_index``, ``frame_index``, ``task_index`` (int64 ``[B]``) and ``step`` (0-d).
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
        self.features = None if features is None else list(features)
        self.gather_threads = gather_threads
        sizes = task_sizes(
            self.store.episode_lengths, self.store.episode_tasks, size_unit, self.store.num_tasks
        )
        self.mixture = resolve_mixture(mixture, sizes)
        steps_per_segment = max(1, math.ceil(self.total_steps / DEFAULT_SEGMENTS))
        if locality is not None:
            locality = locality.with_shard_starts(self.store.shard_frame_starts)
        self.locality = locality
        self.sampler = IndexSampler(
            self.store.episode_lengths,
            self.store.episode_tasks,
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
        return self.sampler.sample(start, count)

    def batch_arrays(
        self, step: int, out: Optional[Mapping[str, np.ndarray]] = None
    ) -> Dict[str, np.ndarray]:
        """Batch ``step`` of this rank as numpy arrays (random access; no iterator state).
        ``out``: arrays from an earlier batch to fill in place (see ``Store.gather``)."""
        threads = self._threads()
        if out is None and not self.store.is_remote:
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
        if get_worker_info() is None:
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
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resumes at ``state["step"]`` (on any world size and number of workers with the same
        global batch). Raises ResumeStateError for a state of another configuration."""
        state = _check_state(state, self._config, "dataset")
        step = state.get("step")
        if not isinstance(step, int) or not 0 <= step <= self.total_steps:
            raise ResumeStateError(f"state step {step!r} is not in [0, {self.total_steps}]")
        _install_cursors(self.sampler, state, step * self.global_batch_size)
        self._start_step = step
        self._next_step = step
        worker = state.get("worker")
        info = get_worker_info()
        self._worker_resume = dict(worker) if (worker and info is not None) else None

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
        num_epochs: Epochs the schedule spans (progress runs over all of them).
        size_unit: ``"frames"`` or ``"episodes"`` for tau/schedule mixtures.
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
            frame = int(order[bad[0]])
            raise InvalidArgumentError(
                f"frame {frame} of episode {int(ep[frame])} has task {int(tk[frame])}, but the "
                f"episode's first frame has task {int(per_frame[bad[0]])}; one task per episode"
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

    def __len__(self) -> int:
        return self.num_samples

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch's part of the stream (epochs continue the same global stream)."""
        if isinstance(epoch, bool) or not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise InvalidArgumentError(f"epoch must be an integer >= 0, got {epoch!r}")
        if epoch != self.epoch:
            self._start = 0
        self.epoch = int(epoch)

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
        self._yielded = self._start
        for idx in self.batches():
            for i in idx.tolist():
                self._yielded += 1
                yield i

    def state_dict(self, consumed: Optional[int] = None) -> Dict[str, Any]:
        """State resuming after ``consumed`` samples of the current epoch (default: the
        number this iterator has yielded, exact with ``num_workers=0``)."""
        done = self._yielded if consumed is None else int(consumed)
        return {
            "version": STATE_VERSION,
            "epoch": self.epoch,
            "consumed": done,
            "config": dict(self._config),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        state = _check_state(state, self._config, "sampler")
        consumed, epoch = state.get("consumed"), state.get("epoch")
        if not isinstance(consumed, int) or not 0 <= consumed <= self.num_samples:
            raise ResumeStateError(f"state consumed {consumed!r} not in [0, {self.num_samples}]")
        if not isinstance(epoch, int) or epoch < 0:
            raise ResumeStateError(f"state epoch {epoch!r} is not an integer >= 0")
        self.epoch, self._start, self._yielded = epoch, consumed, consumed


class TemperatureBatchSampler(TemperatureSampler):
    """The batch form of :class:`TemperatureSampler`: yields lists of ``batch_size`` indices,
    for ``DataLoader(dataset, batch_sampler=...)`` (feeds ``dataset.__getitems__``)."""

    def __len__(self) -> int:
        return self.steps_per_epoch - self._start // self.batch_size

    def __iter__(self) -> Iterator[List[int]]:  # type: ignore[override]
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
