"""Held-out behaviour-cloning loss per task for ``tempsample experiment panda``.

A validation store holds demos recorded from their own seed range (never trained on). Every frame
of it becomes one policy window (the observation history and the action chunk, padded at the
episode ends exactly as the training dataset pads them), normalised with the run's own
statistics; :meth:`HeldOutSet.losses` is then the training loss (L1 masked by
``action_is_pad``) of a model on each task's windows. Computed every few hundred steps it shows
forgetting of the high-resource tasks and over-fitting of the upsampled rare ones as curves.
Importing this module imports torch.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Sequence

import numpy as np
import torch

from tempsample_rs.errors import InvalidArgumentError
from tempsample_rs.policy import BCPolicy, PolicyConfig, dataset_normalizer

__all__ = ["HeldOutSet"]

OBS, ACT = "observation.state", "action"


class HeldOutSet:
    """Every frame of ``store``'s episodes of ``tasks`` as normalised policy windows.

    Args:
        store: the validation store (``observation.state`` / ``action``).
        tasks: task names to keep (each must be in the store).
        config: the policy's settings (history and chunk lengths).
        stats: the run's normalisation statistics (``policy.normalization_stats`` of the
            training store), so the loss is on the scale the model was trained on.
    """

    def __init__(
        self,
        store: Any,
        tasks: Sequence[str],
        config: PolicyConfig,
        stats: Mapping[str, np.ndarray],
    ) -> None:
        normalizer = dataset_normalizer(stats)
        deltas = {OBS: list(range(1 - config.obs_horizon, 1)), ACT: list(range(config.chunk))}
        names = list(store.task_names)
        self.windows: Dict[str, Dict[str, torch.Tensor]] = {}
        for task in tasks:
            if task not in names:
                raise InvalidArgumentError(
                    f"validation store {store.path} has no episodes of task {task!r}"
                )
            eps = np.flatnonzero(store.episode_tasks == names.index(task)).astype(np.int64)
            starts, lengths = store.episode_starts[eps], store.episode_lengths[eps]
            idx = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths)])
            ep = np.repeat(eps, lengths)
            raw = store.gather(
                idx.astype(np.int64), deltas=deltas, features=[OBS, ACT], episode_index=ep
            )
            arrays = normalizer.normalize(raw, inplace=True)
            self.windows[task] = {
                OBS: torch.from_numpy(np.ascontiguousarray(arrays[OBS])),
                ACT: torch.from_numpy(np.ascontiguousarray(arrays[ACT])),
                "pad": torch.from_numpy(np.asarray(arrays["action_is_pad"])),
            }

    @property
    def frames(self) -> Dict[str, int]:
        """Held-out windows per task."""
        return {t: int(w[OBS].shape[0]) for t, w in self.windows.items()}

    @torch.no_grad()
    def losses(self, model: BCPolicy, task_names: Sequence[str]) -> Dict[str, float]:
        """Mean masked L1 loss per task (the training loss's formula) of ``model``, whose one-hot
        order is ``task_names`` (the training store's task order)."""
        was = model.training
        model.eval()
        out: Dict[str, float] = {}
        position = {n: i for i, n in enumerate(task_names)}
        for task, w in self.windows.items():
            index = torch.full((w[OBS].shape[0],), position[task], dtype=torch.long)
            err = (model(w[OBS], index) - w[ACT]).abs()
            mask = (~w["pad"]).to(err.dtype).unsqueeze(-1)
            out[task] = float((err * mask).sum() / (mask.sum() * err.shape[-1]).clamp_min(1.0))
        model.train(was)
        return out
