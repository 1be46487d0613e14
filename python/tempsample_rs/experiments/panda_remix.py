"""ReMix task weights for the Panda behaviour-cloning experiment (``sampler = "remix"``).

The three stages of :mod:`tempsample_rs.experiments.remix`, on a store with
``observation.state`` / ``action`` (domains = tasks):

1. The episodes are split per task into a training part and a held-out validation part
   (``val_fraction`` of each task's episodes, at least one, never all; :func:`split_episodes`).
   A *reference* proxy policy is trained on the training part with the base mixture
   (proportional to task frames) and the checkpoint with the best validation loss is kept
   (:class:`~tempsample_rs.experiments.remix.BestCheckpoint`, validation every ``eval_every``
   steps on every frame of the held-out episodes).
2. A fresh proxy is trained by group DRO against the frozen reference on base-mixture batches
   (:func:`~tempsample_rs.experiments.remix.run_dro`, ``eta`` = 0.2, ``c`` = 0.05); the running
   mean of its task weights is the result.
3. The caller trains the ordinary L1 BC policy with ``TaskMixture.weights(weights)`` (the
   ``remix`` sampler of ``tempsample experiment panda``).

The proxies: the :class:`~tempsample_rs.policy.BCPolicy` trunk (same inputs, relative features,
MLP) with a categorical head, ``bins`` uniform bins per action dimension and chunk step over the
action range min-max normalised to [-1, 1] from ``store.stats`` (values outside are clipped into
the end bins). The per-sample loss is the categorical NLL summed over action dimensions and
averaged over the chunk's steps that are not ``action_is_pad``: one number per sample on the
same scale for every task, which ReMix's excess losses need. Observations are normalised as the
BC policy's (mean / std with its floors). Batches come from an :class:`~tempsample_rs.IndexSampler`
over the training episodes and are normalised per batch by a
:class:`~tempsample_rs.stats.Normalizer`.

:func:`learn_remix_weights` runs stages 1-2 and writes the weights file of
``tempsample remix`` (:func:`~tempsample_rs.experiments.remix.save_remix_weights`). Importing this
module imports torch.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from tempsample_rs.errors import InvalidArgumentError
from tempsample_rs.experiments import remix as remix_lib
from tempsample_rs.policy import AdamW, BCPolicy, PolicyConfig, _lr_at, normalization_stats

__all__ = [
    "RemixSettings",
    "BinnedBCPolicy",
    "split_episodes",
    "proxy_normalizer",
    "EpisodeStream",
    "per_sample_nll",
    "validation_loss",
    "train_reference",
    "run_proxy_dro",
    "learn_remix_weights",
]

OBS, ACT = "observation.state", "action"


@dataclasses.dataclass
class RemixSettings:
    """ReMix's own settings (the proxies share the BC policy's :class:`PolicyConfig`).

    Attributes:
        steps: optimiser steps of each proxy run (reference and DRO; the learning-rate schedule
            spans them). 0: the policy's ``steps``.
        bins: bins per action dimension of the proxies' categorical head.
        eta: step size of the exponentiated-gradient weight update (reference default 0.2).
        smoothing: ``c`` in ``alpha = (1 - c) alpha + c alpha0`` (reference default 0.05).
        val_fraction: share of each task's episodes held out to pick the reference checkpoint.
        eval_every: steps between validation losses of the reference.
    """

    steps: int = 0
    bins: int = 32
    eta: float = 0.2
    smoothing: float = 0.05
    val_fraction: float = 0.1
    eval_every: int = 250

    def validate(self) -> RemixSettings:
        if isinstance(self.bins, bool) or not isinstance(self.bins, int) or self.bins < 2:
            raise InvalidArgumentError(f"ReMix bins must be an int >= 2, got {self.bins!r}")
        if not (math.isfinite(self.eta) and self.eta >= 0):
            raise InvalidArgumentError(f"ReMix eta must be finite and >= 0, got {self.eta!r}")
        if not 0 <= self.smoothing <= 1:
            raise InvalidArgumentError(f"ReMix smoothing must be in [0, 1], got {self.smoothing}")
        if not 0 < self.val_fraction < 1:
            raise InvalidArgumentError(
                f"ReMix val_fraction must be in (0, 1), got {self.val_fraction!r}"
            )
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise InvalidArgumentError(f"ReMix steps must be an int >= 0, got {self.steps!r}")
        if self.eval_every < 1:
            raise InvalidArgumentError(f"ReMix eval_every must be >= 1, got {self.eval_every}")
        return self


class BinnedBCPolicy(BCPolicy):
    """The :class:`BCPolicy` trunk with a categorical head: ``forward`` returns logits
    ``[B, chunk, act_dim, bins]`` over actions min-max normalised to [-1, 1]."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        num_tasks: int,
        config: PolicyConfig,
        stats: Optional[Mapping[str, np.ndarray]],
        num_bins: int,
    ) -> None:
        super().__init__(obs_dim, act_dim, num_tasks, config, stats)
        self.num_bins = int(num_bins)
        last = self.net[-1]
        self.net[-1] = nn.Linear(last.in_features, self.chunk * self.act_dim * self.num_bins)

    def forward(self, obs_norm: torch.Tensor, task_index: torch.Tensor) -> torch.Tensor:
        out = self.net(self.net_input(obs_norm, task_index))
        return out.view(-1, self.chunk, self.act_dim, self.num_bins)


def split_episodes(store: Any, val_fraction: float, seed: int) -> Tuple[np.ndarray, np.ndarray]:
    """``(train, val)`` global episode ids: per task ``round(val_fraction * n)`` episodes held
    out (at least 1, at most ``n - 1``; a task with one episode keeps it for training)."""
    rng = np.random.default_rng([seed, 0x5EED])
    val = []
    for t in range(store.num_tasks):
        eps = np.flatnonzero(store.episode_tasks == t)
        if len(eps) < 2:
            continue
        k = min(len(eps) - 1, max(1, int(round(val_fraction * len(eps)))))
        val += rng.choice(eps, k, replace=False).tolist()
    val_ids = np.sort(np.asarray(val, dtype=np.int64))
    train = np.setdiff1d(np.arange(store.num_episodes, dtype=np.int64), val_ids)
    return train, val_ids


def proxy_normalizer(store: Any, stats: Mapping[str, np.ndarray]) -> Any:
    """Observations mean / std (the BC policy's floored ``stats``), actions min-max to
    [-1, 1], both from the store's statistics (computed if the store has none)."""
    from tempsample_rs.stats import Normalizer, compute_stats

    st = store.stats if store.has_stats else compute_stats(store, features=[OBS, ACT])
    act = {
        k: np.asarray(st["features"][ACT][k], dtype=np.float64)
        for k in ("mean", "std", "min", "max")
    }
    m, s = np.asarray(stats["obs_mean"], np.float64), np.asarray(stats["obs_std"], np.float64)
    features = {OBS: {"mean": m, "std": s, "min": m, "max": m}, ACT: act}
    schema = {n: {"dtype": "float32", "shape": list(features[n]["mean"].shape)} for n in features}
    return Normalizer({"features": features}, {OBS: "mean_std", ACT: "min_max"}, features=schema)


class EpisodeStream:
    """Base-mixture (proportional) batches over a subset of a store's episodes.

    An :class:`~tempsample_rs.IndexSampler` over the subset's episode table; drawn frames are
    mapped to the store's global indices, gathered with the policy's windows and normalised in
    place. ``batch(step)`` -> (dict of tensors with ``task_index``, task ids as numpy).
    """

    def __init__(
        self,
        store: Any,
        episodes: np.ndarray,
        normalizer: Any,
        config: PolicyConfig,
        steps: int,
        seed: int,
    ) -> None:
        from tempsample_rs._core import IndexSampler, TaskMixture
        from tempsample_rs.mixtures import task_sizes

        self.store, self.normalizer = store, normalizer
        self.episodes = np.asarray(episodes, dtype=np.int64)
        self.batch_size = config.batch_size
        lengths = store.episode_lengths[self.episodes]
        tasks = store.episode_tasks[self.episodes]
        self.sizes = task_sizes(lengths, tasks, "frames", store.num_tasks)
        if np.any(self.sizes == 0):
            raise InvalidArgumentError("every task needs training frames for ReMix")
        self.sampler = IndexSampler(
            lengths,
            tasks,
            TaskMixture.proportional(self.sizes),
            steps * self.batch_size,
            seed=seed,
            num_tasks=store.num_tasks,
        )
        self.deltas = {OBS: list(range(1 - config.obs_horizon, 1)), ACT: list(range(config.chunk))}

    def batch(self, step: int) -> Tuple[Dict[str, torch.Tensor], np.ndarray]:
        s = self.sampler.sample(step * self.batch_size, self.batch_size)
        ep = self.episodes[s["episode_index"]]
        idx = self.store.episode_starts[ep] + s["frame_index"]
        return _tensors(self.store, idx, ep, s["task_index"], self.deltas, self.normalizer), s[
            "task_index"
        ]


def _tensors(
    store: Any,
    idx: np.ndarray,
    ep: np.ndarray,
    tasks: np.ndarray,
    deltas: Mapping[str, Sequence[int]],
    normalizer: Any,
) -> Dict[str, torch.Tensor]:
    raw = store.gather(idx, deltas=deltas, features=[OBS, ACT], episode_index=ep)
    arrays = normalizer.normalize(raw, inplace=True)
    out = {k: torch.from_numpy(np.ascontiguousarray(arrays[k])) for k in (OBS, ACT)}
    out["action_is_pad"] = torch.from_numpy(np.asarray(arrays["action_is_pad"]))
    out["task_index"] = torch.from_numpy(np.asarray(tasks, dtype=np.int64))
    return out


def per_sample_nll(model: BinnedBCPolicy, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Per-sample loss ``[B]``: categorical NLL of the binned actions, summed over action
    dimensions, averaged over the chunk steps that are not padding."""
    logits = model(batch[OBS], batch["task_index"])
    b, c, d, k = logits.shape
    nll = remix_lib.binned_action_nll(
        logits.reshape(b * c, d, k), batch[ACT].reshape(b * c, d), reduction="sum"
    ).view(b, c)
    valid = (~batch["action_is_pad"]).to(nll.dtype)
    return (nll * valid).sum(1) / valid.sum(1).clamp_min(1.0)


def _validation_batches(
    store: Any, episodes: np.ndarray, normalizer: Any, config: PolicyConfig, size: int = 2048
) -> list:
    deltas = {OBS: list(range(1 - config.obs_horizon, 1)), ACT: list(range(config.chunk))}
    starts, lengths = store.episode_starts[episodes], store.episode_lengths[episodes]
    idx = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths)]).astype(np.int64)
    ep = np.repeat(episodes, lengths).astype(np.int64)
    tasks = store.episode_tasks[ep].astype(np.int64)
    return [
        _tensors(
            store, idx[i : i + size], ep[i : i + size], tasks[i : i + size], deltas, normalizer
        )
        for i in range(0, len(idx), size)
    ]


@torch.no_grad()
def validation_loss(model: BinnedBCPolicy, batches: Sequence[Mapping[str, torch.Tensor]]) -> float:
    """Mean :func:`per_sample_nll` over every held-out frame (base-mixture frequencies)."""
    was = model.training
    model.eval()
    total = sum(float(per_sample_nll(model, b).sum()) for b in batches)
    model.train(was)
    return total / max(1, sum(len(b["task_index"]) for b in batches))


def _proxy(store: Any, config: PolicyConfig, stats: Any, bins: int, seed: int) -> BinnedBCPolicy:
    torch.manual_seed(seed)
    obs_dim = int(np.prod(store.features[OBS]["shape"]))
    act_dim = int(np.prod(store.features[ACT]["shape"]))
    return BinnedBCPolicy(obs_dim, act_dim, store.num_tasks, config, stats, bins)


def train_reference(
    store: Any,
    config: PolicyConfig,
    settings: RemixSettings,
    seed: int,
    train_eps: np.ndarray,
    val_batches: Sequence[Mapping[str, torch.Tensor]],
    normalizer: Any,
    stats: Any,
    log: Optional[Callable[[str], None]] = None,
) -> Tuple[BinnedBCPolicy, remix_lib.BestCheckpoint, Dict[str, Any]]:
    """Stage 1: the reference proxy on the base mixture; returns the model restored to its
    best-validation state, the :class:`BestCheckpoint` and the validation curve."""
    model = _proxy(store, config, stats, settings.bins, seed)
    opt = AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    stream = EpisodeStream(store, train_eps, normalizer, config, config.steps, seed)
    best = remix_lib.BestCheckpoint()
    curve: Dict[str, list] = {"steps": [], "val_loss": []}
    model.train()
    for step in range(config.steps):
        opt.lr = _lr_at(step, config)
        batch, _ = stream.batch(step)
        loss = per_sample_nll(model, batch).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (step + 1) % settings.eval_every == 0 or step + 1 == config.steps:
            vl = validation_loss(model, val_batches)
            best.update(model, vl, step + 1)
            curve["steps"].append(step + 1)
            curve["val_loss"].append(vl)
            if log is not None:
                log(f"remix reference seed {seed}: step {step + 1} validation NLL {vl:.4f}")
    best.restore(model)
    return model, best, curve


def run_proxy_dro(
    store: Any,
    reference: BinnedBCPolicy,
    config: PolicyConfig,
    settings: RemixSettings,
    seed: int,
    train_eps: np.ndarray,
    normalizer: Any,
    stats: Any,
) -> Tuple[remix_lib.RemixResult, np.ndarray]:
    """Stage 2: group DRO of a fresh proxy against ``reference``; returns the
    :class:`RemixResult` and ``alpha0`` (the base mixture over the training frames)."""
    # Another init and another sample stream than the reference's.
    proxy = _proxy(store, config, stats, settings.bins, seed + 1_000_003)
    opt = AdamW(proxy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    stream = EpisodeStream(store, train_eps, normalizer, config, config.steps, seed + 1)
    alpha0 = stream.sizes / stream.sizes.sum()

    def batches():
        for step in range(config.steps):
            opt.lr = _lr_at(step, config)
            yield stream.batch(step)

    result = remix_lib.run_dro(
        proxy,
        reference,
        opt,
        batches(),
        per_sample_nll,
        alpha0=alpha0,
        eta=settings.eta,
        smoothing=settings.smoothing,
        record_every=settings.eval_every,
    )
    return result, alpha0


def learn_remix_weights(
    store: Any,
    config: PolicyConfig,
    settings: RemixSettings,
    seed: int,
    out: os.PathLike[str] | str,
    log: Optional[Callable[[str], None]] = None,
    extra_config: Optional[Mapping[str, Any]] = None,
) -> Dict[str, Any]:
    """Stages 1-2 on ``store``; writes the weights file ``out`` and returns its document."""
    settings = settings.validate()
    if settings.steps:
        config = dataclasses.replace(config, steps=settings.steps)
    config = config.validate()
    t0 = time.perf_counter()
    stats = normalization_stats(store)
    normalizer = proxy_normalizer(store, stats)
    train_eps, val_eps = split_episodes(store, settings.val_fraction, seed)
    if len(val_eps) == 0:
        raise InvalidArgumentError("ReMix needs a validation split: no task has 2 episodes")
    val_batches = _validation_batches(store, val_eps, normalizer, config)
    reference, best, curve = train_reference(
        store, config, settings, seed, train_eps, val_batches, normalizer, stats, log
    )
    t_ref = time.perf_counter() - t0
    dro, alpha0 = run_proxy_dro(
        store, reference, config, settings, seed, train_eps, normalizer, stats
    )
    wall = time.perf_counter() - t0
    if log is not None:
        log(
            f"remix seed {seed}: weights {np.round(dro.average_alpha, 4).tolist()} (reference "
            f"best at step {best.best_step}; {t_ref:.0f} s reference, {wall - t_ref:.0f} s DRO)"
        )
    return remix_lib.save_remix_weights(
        out,
        dro.average_alpha,
        store.task_names,
        config={
            "experiment": "panda",
            "seed": seed,
            "store": str(store.path),
            "policy": dataclasses.asdict(config),
            **dataclasses.asdict(settings),
            **dict(extra_config or {}),
        },
        extra={
            "final_alpha": dro.final_alpha.tolist(),
            "base_alpha": alpha0.tolist(),
            "reference_best_step": best.best_step,
            "reference_best_val_loss": best.best_loss,
            "reference_val_curve": curve,
            "split": {"train_episodes": int(len(train_eps)), "val_episodes": int(len(val_eps))},
            "alpha_history": {"steps": dro.history_steps, "alpha": dro.history_alpha.tolist()},
            "reference_seconds": t_ref,
            "dro_seconds": wall - t_ref,
            "wall_s": wall,
        },
    )
