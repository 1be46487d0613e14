"""A small state-based behaviour-cloning policy trained through :class:`TemperatureSampledDataset`.

The policy is an MLP: input = the last ``obs_horizon`` observations (flattened, normalised with the
store's per-dimension mean / std) and a one-hot of the task; output = a chunk of ``chunk`` future
actions (normalised the same way).

Normalisation happens in the data path, not in the model: :func:`train_policy` builds the
dataset with ``TemperatureSampledDataset(..., normalize=Normalizer(...))`` from the statistics
the store's writer computed (``store.stats``; :func:`normalization_stats`), so batches arrive
normalised (vectorised per batch, no per-sample Python and no extra pass over the data). The
model keeps the same statistics as buffers (they travel in the checkpoint) so that
:meth:`BCPolicy.predict` normalises raw observations and un-normalises predicted actions exactly
as training did. Derived ``relative`` features are computed inside the model from the normalised
inputs (:func:`relative_features`). The loss is L1 (or MSE) over the chunk, masked by
``action_is_pad`` so windows that run past an episode's end do not teach "repeat the last action".
At run time :class:`ChunkedPolicy` executes the first ``execute`` actions of a chunk and then
re-plans from the newest observations (action chunking, as in ACT / Diffusion Policy).

Training is CPU friendly (one thread is enough for the default 3 x 512 MLP) and checkpointable: a
checkpoint holds the model, the optimiser and the dataset's sample-stream state together, so
``train_policy(..., resume=True)`` continues bit for bit where the interrupted run stopped.

Importing this module imports torch; ``tempsample_rs.sim`` (mujoco) is imported only by the
evaluation helpers.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from tempsample_rs.errors import InvalidArgumentError, ResumeStateError, TempsampleError
from tempsample_rs.store import Store

__all__ = [
    "CHECKPOINT_FORMAT",
    "PolicyConfig",
    "BCPolicy",
    "ChunkedPolicy",
    "AdamW",
    "TrainResult",
    "OBS_STD_FLOOR",
    "ACT_STD_FLOOR",
    "normalization_stats",
    "dataset_normalizer",
    "relative_features",
    "augment_obs",
    "train_policy",
    "save_checkpoint",
    "load_checkpoint",
    "load_policy",
    "evaluate_policy",
]

#: Value of a checkpoint's ``format`` key. Version 2: inputs normalised by the dataset from
#: ``store.stats``, relative features derived from the normalised inputs. Version-1 checkpoints
#: (normalisation inside the model, relative features with their own statistics) are refused.
CHECKPOINT_FORMAT = "tempsample_rs.policy/2"
_OLD_FORMATS = ("tempsample_rs.policy/1",)
#: Floors of the observation and action stds used for normalisation: a dimension that is
#: (nearly) constant in the data (a fixture that never moves in these demos) is not blown up to
#: huge values by a small change at evaluation time. The dataset's normaliser and the model's
#: buffers use the same floored numbers.
OBS_STD_FLOOR = 1e-2
ACT_STD_FLOOR = 1e-3

PathLike = Union[str, "os.PathLike[str]"]


@dataclasses.dataclass
class PolicyConfig:
    """Model and training hyper-parameters.

    Attributes:
        obs_horizon: observations fed to the policy (the current one and ``obs_horizon - 1``
            before it; at an episode start the first observation is repeated, as in training).
        chunk: actions predicted per forward pass.
        execute: actions of a chunk executed before re-planning (1 .. chunk).
        hidden, layers: MLP width and number of hidden layers.
        lr, weight_decay: AdamW; the learning rate warms up linearly over ``warmup_steps`` and
            then follows ``lr_schedule``: ``"cosine"`` (to ``lr * final_lr_fraction`` at the
            last step) or ``"constant"`` (``lr`` to the end, as in the temperature-sampling
            paper).
        batch_size, steps: samples per step and training length in steps.
        loss: ``"l1"`` or ``"mse"``.
        obs_noise: std of Gaussian noise added to the normalised observations in training
            (before the relative features are derived from them; a cheap guard against
            compounding errors; 0 disables).
        relative: extra input features ``obs[a:a+w] - obs[b:b+w]`` as ``[a, b, w]`` triples
            (e.g. cube minus gripper position), normalised as :func:`relative_features`
            documents. An MLP on absolute positions has to learn such
            differences to centimetre precision before it can grasp or place; given directly,
            the phase switches of the experts (close when the cube is between the fingers,
            lower when it is over the goal) become thresholds on single inputs.
    """

    obs_horizon: int = 2
    chunk: int = 16
    execute: int = 8
    hidden: int = 512
    layers: int = 3
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    final_lr_fraction: float = 0.1
    lr_schedule: str = "cosine"
    batch_size: int = 256
    steps: int = 3000
    loss: str = "l1"
    obs_noise: float = 0.0
    relative: List[List[int]] = dataclasses.field(default_factory=list)

    def validate(self) -> PolicyConfig:
        for name in ("obs_horizon", "chunk", "execute", "hidden", "layers", "batch_size", "steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InvalidArgumentError(f"PolicyConfig.{name} must be an int >= 1, got {v!r}")
        if self.execute > self.chunk:
            raise InvalidArgumentError(
                f"PolicyConfig.execute = {self.execute} exceeds chunk = {self.chunk}"
            )
        if self.loss not in ("l1", "mse"):
            raise InvalidArgumentError(
                f"PolicyConfig.loss must be 'l1' or 'mse', got {self.loss!r}"
            )
        for triple in self.relative:
            if len(triple) != 3 or any(not isinstance(x, int) or x < 0 for x in triple):
                raise InvalidArgumentError(
                    f"PolicyConfig.relative holds [a, b, width] int triples >= 0, got {triple!r}"
                )
        if self.lr_schedule not in ("cosine", "constant"):
            raise InvalidArgumentError(
                f"PolicyConfig.lr_schedule must be 'cosine' or 'constant', got {self.lr_schedule!r}"
            )
        if not self.lr > 0 or self.warmup_steps < 0 or self.obs_noise < 0:
            raise InvalidArgumentError("PolicyConfig: lr must be > 0, warmup and noise >= 0")
        return self


def augment_obs(obs: Any, relative: Sequence[Sequence[int]]) -> Any:
    """``obs [..., D]`` with the raw ``relative`` differences appended (numpy or torch)."""
    if not relative:
        return obs
    parts = [obs] + [obs[..., a : a + w] - obs[..., b : b + w] for a, b, w in relative]
    return torch.cat(parts, -1) if isinstance(obs, torch.Tensor) else np.concatenate(parts, -1)


def _relative_index(relative: Sequence[Sequence[int]]) -> tuple:
    ia = [a + k for a, _, w in relative for k in range(w)]
    ib = [b + k for _, b, w in relative for k in range(w)]
    return np.asarray(ia, dtype=np.int64), np.asarray(ib, dtype=np.int64)


def relative_features(obs_norm: Any, obs_std: Any, relative: Sequence[Sequence[int]]) -> Any:
    """The normalised ``relative`` differences from *normalised* observations (numpy or torch).

    With ``z = (x - mean) / std`` (``std`` floored as the dataset's normaliser floors it), the
    feature of a triple ``[a, b, w]`` is, element by element,
    ``((x_a - x_b) - (mean_a - mean_b)) / sqrt(std_a**2 + std_b**2)``: the raw difference minus
    its exact mean (the mean of a difference is the difference of the means), divided by the
    std it would have if ``x_a`` and ``x_b`` were uncorrelated (the stored statistics hold no
    covariances; no extra pass over the data). Computed as
    ``(z_a * std_a - z_b * std_b) / sqrt(std_a**2 + std_b**2)``, which is the same thing without
    the cancellation of large means. Returns ``[..., sum of w]``.
    """
    ia, ib = _relative_index(relative)
    if isinstance(obs_norm, torch.Tensor):
        std = torch.as_tensor(obs_std, dtype=obs_norm.dtype, device=obs_norm.device)
        ta = torch.as_tensor(ia, device=obs_norm.device)
        tb = torch.as_tensor(ib, device=obs_norm.device)
        sa, sb = std[ta], std[tb]
        za, zb = obs_norm.index_select(-1, ta), obs_norm.index_select(-1, tb)
        return (za * sa - zb * sb) / torch.sqrt(sa * sa + sb * sb)
    std = np.asarray(obs_std)
    sa, sb = std[ia], std[ib]
    z = np.asarray(obs_norm)
    return (z[..., ia] * sa - z[..., ib] * sb) / np.sqrt(sa * sa + sb * sb)


class BCPolicy(nn.Module):
    """MLP from (normalised observation history, task one-hot) to a normalised action chunk.

    Args:
        obs_dim, act_dim, num_tasks: sizes of one observation, one action and the task set.
        config: the :class:`PolicyConfig` (``obs_horizon``, ``chunk``, ``hidden``, ``layers``,
            ``relative``).
        stats: ``{"obs_mean", "obs_std", "act_mean", "act_std"}`` arrays (from
            :func:`normalization_stats`, stds already floored); kept as buffers, so they travel
            in the state dict. :meth:`forward` takes inputs the dataset has normalised with
            them; :meth:`predict` takes raw observations.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        num_tasks: int,
        config: PolicyConfig,
        stats: Optional[Mapping[str, np.ndarray]] = None,
    ) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.num_tasks = int(obs_dim), int(act_dim), int(num_tasks)
        self.obs_horizon, self.chunk = config.obs_horizon, config.chunk
        self.relative = [list(map(int, t)) for t in config.relative]
        for a, b, w in self.relative:
            if max(a, b) + w > self.obs_dim:
                raise InvalidArgumentError(
                    f"relative feature [{a}, {b}, {w}] reaches past obs_dim = {self.obs_dim}"
                )
        in_dim = self.obs_dim + sum(w for _, _, w in self.relative)
        width = self.obs_horizon * in_dim + self.num_tasks
        blocks: List[nn.Module] = []
        for _ in range(config.layers):
            blocks += [nn.Linear(width, config.hidden), nn.LayerNorm(config.hidden), nn.GELU()]
            width = config.hidden
        blocks.append(nn.Linear(width, self.chunk * self.act_dim))
        self.net = nn.Sequential(*blocks)
        stats = stats or {}
        for key, dim in (("obs", obs_dim), ("act", act_dim)):
            mean = np.asarray(stats.get(f"{key}_mean", np.zeros(dim)), dtype=np.float32)
            std = np.asarray(stats.get(f"{key}_std", np.ones(dim)), dtype=np.float32)
            if mean.shape != (dim,) or std.shape != (dim,):
                raise InvalidArgumentError(
                    f"stats {key}_mean / {key}_std have shapes {mean.shape} / {std.shape}; the "
                    f"policy needs ({dim},)"
                )
            self.register_buffer(f"{key}_mean", torch.as_tensor(mean))
            self.register_buffer(f"{key}_std", torch.as_tensor(std))

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw ``[..., obs_dim]`` -> normalised, exactly as the dataset's normaliser does."""
        return (obs - self.obs_mean) / self.obs_std

    def inputs(self, obs_norm: torch.Tensor) -> torch.Tensor:
        """Normalised ``[..., obs_dim]`` -> with the :func:`relative_features` appended."""
        if not self.relative:
            return obs_norm
        return torch.cat([obs_norm, relative_features(obs_norm, self.obs_std, self.relative)], -1)

    def forward(self, obs_norm: torch.Tensor, task_index: torch.Tensor) -> torch.Tensor:
        """``obs_norm`` [B, H, obs_dim] (normalised), ``task_index`` [B] -> actions
        [B, chunk, act_dim] (normalised)."""
        return self.net(self.net_input(obs_norm, task_index)).view(-1, self.chunk, self.act_dim)

    def net_input(self, obs_norm: torch.Tensor, task_index: torch.Tensor) -> torch.Tensor:
        """The MLP's input [B, H * inputs + num_tasks]: flattened history and task one-hot."""
        onehot = nn.functional.one_hot(task_index.long(), self.num_tasks).to(obs_norm.dtype)
        return torch.cat([self.inputs(obs_norm).flatten(1), onehot], dim=1)

    @torch.inference_mode()
    def predict(self, obs: torch.Tensor, task_index: torch.Tensor) -> torch.Tensor:
        """Raw observations [B, H, obs_dim] -> raw (de-normalised) actions [B, chunk, act_dim]."""
        return self(self.normalize_obs(obs), task_index) * self.act_std + self.act_mean


def normalization_stats(
    store: Store,
    obs_key: str = "observation.state",
    act_key: str = "action",
) -> Dict[str, np.ndarray]:
    """Per-dimension mean / std (floored) of observations and actions, from ``store.stats``.

    The statistics are the ones the store's writer computed (over every frame); a store written
    without them (format version 1, or ``stats=False``) gets them computed here with
    :func:`tempsample_rs.stats.compute_stats` (one pass over the two features) and a warning.
    Stds are floored at :data:`OBS_STD_FLOOR` / :data:`ACT_STD_FLOOR`. Returns float32 arrays
    ``obs_mean``, ``obs_std``, ``act_mean``, ``act_std``.
    """
    stats = store.stats
    if stats is None or not all(k in stats["features"] for k in (obs_key, act_key)):
        import warnings

        from tempsample_rs.stats import compute_stats

        warnings.warn(
            f"store {store.path} has no statistics for {obs_key!r} / {act_key!r} (written "
            "without stats.json); computing them with one pass over the data",
            stacklevel=2,
        )
        stats = compute_stats(store, features=[obs_key, act_key])
    out: Dict[str, np.ndarray] = {}
    for key, prefix, floor in ((obs_key, "obs", OBS_STD_FLOOR), (act_key, "act", ACT_STD_FLOOR)):
        entry = stats["features"][key]
        try:
            mean = np.asarray(entry["mean"], dtype=np.float64).reshape(-1)
            std = np.asarray(entry["std"], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            mean = std = np.array([np.nan])
        if not (np.isfinite(mean).all() and np.isfinite(std).all()):
            raise InvalidArgumentError(
                f"store {store.path}: statistics of {key!r} are not finite (NaN / inf values); "
                "cannot normalise it"
            )
        out[f"{prefix}_mean"] = mean.astype(np.float32)
        out[f"{prefix}_std"] = np.maximum(std, floor).astype(np.float32)
    return out


def dataset_normalizer(
    stats: Mapping[str, np.ndarray],
    obs_key: str = "observation.state",
    act_key: str = "action",
) -> Any:
    """The :class:`~tempsample_rs.stats.Normalizer` ``train_policy`` hands to the dataset
    (``normalize=``): ``"mean_std"`` on ``obs_key`` and ``act_key`` with exactly the (floored)
    numbers of ``stats`` (:func:`normalization_stats`), the ones the model keeps as buffers."""
    from tempsample_rs.stats import Normalizer

    features: Dict[str, Any] = {}
    schema: Dict[str, Any] = {}
    for key, prefix in ((obs_key, "obs"), (act_key, "act")):
        mean = np.asarray(stats[f"{prefix}_mean"], dtype=np.float64)
        std = np.asarray(stats[f"{prefix}_std"], dtype=np.float64)
        # min / max are not used by mean_std; the Normalizer checks their shapes only.
        features[key] = {"mean": mean, "std": std, "min": mean, "max": mean}
        schema[key] = {"dtype": "float32", "shape": list(mean.shape)}
    return Normalizer(
        {"features": features}, {obs_key: "mean_std", act_key: "mean_std"}, features=schema
    )


class AdamW:
    """AdamW (decoupled weight decay), the textbook update, in a dozen lines.

    ``torch.optim`` is avoided on purpose: constructing any ``torch.optim`` optimiser imports
    ``torch._dynamo``, which costs 10-15 s per process on a busy 2-core machine, paid again by
    every evaluation or training process of the demo and the experiment.
    """

    def __init__(
        self,
        params: Any,
        lr: float,
        weight_decay: float = 0.0,
        betas: tuple = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = [p for p in params if p.requires_grad]
        self.lr, self.weight_decay, self.betas, self.eps = lr, weight_decay, betas, eps
        self.t = 0
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1**self.t, 1 - b2**self.t
        for p, m, v in zip(self.params, self.m, self.v):
            if p.grad is None:
                continue
            p.mul_(1 - self.lr * self.weight_decay)
            m.mul_(b1).add_(p.grad, alpha=1 - b1)
            v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
            p.addcdiv_(m, (v / c2).sqrt_().add_(self.eps), value=-self.lr / c1)

    def state_dict(self) -> Dict[str, Any]:
        return {"t": self.t, "m": [x.clone() for x in self.m], "v": [x.clone() for x in self.v]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if len(state["m"]) != len(self.params):
            raise ResumeStateError("optimizer state does not match the model's parameters")
        self.t = int(state["t"])
        for dst, src in zip(self.m + self.v, list(state["m"]) + list(state["v"])):
            dst.copy_(src)


def _lr_at(step: int, config: PolicyConfig) -> float:
    # A pure function of the step, so a resumed run needs no scheduler state.
    if config.warmup_steps and step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    if config.lr_schedule == "constant":
        return config.lr
    span = max(1, config.steps - config.warmup_steps)
    t = min(1.0, (step - config.warmup_steps) / span)
    low = config.lr * config.final_lr_fraction
    return low + (config.lr - low) * 0.5 * (1.0 + math.cos(math.pi * t))


@dataclasses.dataclass
class TrainResult:
    """What :func:`train_policy` returns."""

    model: BCPolicy
    step: int
    losses: List[float]  # mean loss per logging interval
    seconds: float
    checkpoint: Optional[str]


def save_checkpoint(path: PathLike, payload: Mapping[str, Any]) -> None:
    """``torch.save`` to a temporary name, fsync, rename: a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(dict(payload), f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: PathLike) -> Dict[str, Any]:
    """Read a checkpoint written by :func:`train_policy`; checks its format."""
    try:
        ckpt = torch.load(os.fspath(path), map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise InvalidArgumentError(f"checkpoint {path} does not exist") from None
    except Exception as exc:
        raise TempsampleError(f"cannot read checkpoint {path}: {exc}") from exc
    if isinstance(ckpt, dict) and ckpt.get("format") in _OLD_FORMATS:
        raise InvalidArgumentError(
            f"{path} is a {ckpt['format']!r} policy checkpoint: its model normalised inputs "
            "itself (and relative features with their own statistics), which this version no "
            f"longer does; retrain it ({CHECKPOINT_FORMAT!r} expected)"
        )
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InvalidArgumentError(
            f"{path} is not a tempsample_rs policy checkpoint (format "
            f"{ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r}, "
            f"expected {CHECKPOINT_FORMAT!r})"
        )
    return ckpt


def _build_model(ckpt: Mapping[str, Any]) -> BCPolicy:
    config = PolicyConfig(**ckpt["config"])
    model = BCPolicy(ckpt["obs_dim"], ckpt["act_dim"], len(ckpt["task_names"]), config)
    model.load_state_dict(ckpt["model"])
    return model


def load_policy(path: PathLike) -> ChunkedPolicy:
    """A :class:`ChunkedPolicy` for the sim from a checkpoint file."""
    ckpt = load_checkpoint(path)
    model = _build_model(ckpt).eval()
    return ChunkedPolicy(model, ckpt["task_names"], execute=ckpt["config"]["execute"])


def train_policy(
    store: Union[Store, PathLike],
    mixture: Any,
    config: Optional[PolicyConfig] = None,
    *,
    seed: int = 0,
    checkpoint: Optional[PathLike] = None,
    resume: bool = False,
    checkpoint_every: int = 0,
    stop_at: Optional[int] = None,
    progress: bool = True,
    desc: str = "training",
    extra: Optional[Mapping[str, Any]] = None,
    log_every: int = 100,
    on_log: Optional[Callable[[int, float], None]] = None,
) -> TrainResult:
    """Train a :class:`BCPolicy` on a store with a task mixture.

    Observations and actions are normalised by the dataset (``normalize=``, mean / std from
    ``store.stats`` with the floors of :func:`normalization_stats`); the statistics are stored
    in the model's buffers and the checkpoint, so evaluation normalises identically.

    Args:
        store: the store (or its path) with ``observation.state`` and ``action`` features.
        mixture: anything :class:`~tempsample_rs.torch.TemperatureSampledDataset` takes: a
            ``TaskMixture``, a temperature, a ``Schedule`` or a spec such as ``"cosine:1:5"``.
        config: hyper-parameters (default :class:`PolicyConfig`).
        seed: seeds the model initialisation, the observation noise and the sample stream.
        checkpoint: file to write (at the end, every ``checkpoint_every`` steps and at
            ``stop_at``).
        resume: continue from ``checkpoint`` if it exists (model, optimiser and sample stream
            restored; the run then matches an uninterrupted one exactly).
        stop_at: stop after this many steps (with a checkpoint) instead of ``config.steps``;
            the schedule still spans ``config.steps``.
        progress: tqdm progress bar.
        extra: JSON-able fields stored in the checkpoint (e.g. the sampler's name).
        log_every: steps per entry of ``losses`` (the mean loss of the interval).
        on_log: called as ``on_log(step, mean_loss)`` after each logging interval.

    Returns:
        A :class:`TrainResult`.
    """
    from torch.utils.data import DataLoader
    from tqdm.auto import tqdm

    from tempsample_rs.torch import TemperatureSampledDataset

    config = (config or PolicyConfig()).validate()
    store = store if isinstance(store, Store) else Store.open(store)
    for key in ("observation.state", "action"):
        if key not in store.features:
            raise InvalidArgumentError(
                f"store {store.path} has no {key!r} feature (it has {sorted(store.features)})"
            )
    obs_dim = int(np.prod(store.features["observation.state"]["shape"]))
    act_dim = int(np.prod(store.features["action"]["shape"]))
    t0 = time.perf_counter()
    ckpt_path = None if checkpoint is None else os.fspath(checkpoint)
    saved = (
        load_checkpoint(ckpt_path) if (resume and ckpt_path and Path(ckpt_path).exists()) else None
    )

    for key in ("observation.state", "action"):
        if len(store.features[key]["shape"]) != 1:
            raise InvalidArgumentError(
                f"{key!r} must be a vector per frame, has shape {store.features[key]['shape']}"
            )

    torch.manual_seed(seed)
    # Saved statistics on resume: the dataset's normaliser is then the one the run started with.
    stats = saved["stats"] if saved else normalization_stats(store)
    model = BCPolicy(obs_dim, act_dim, store.num_tasks, config, stats)
    optim = AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    ds = TemperatureSampledDataset(
        store,
        mixture,
        batch_size=config.batch_size,
        total_steps=config.steps,
        seed=seed,
        deltas={
            "observation.state": list(range(1 - config.obs_horizon, 1)),
            "action": list(range(config.chunk)),
        },
        features=["observation.state", "action"],
        # Batches arrive normalised (vectorised in the gather path) with the model's numbers.
        normalize=dataset_normalizer(stats),
    )
    noise = torch.Generator().manual_seed(seed + 1)
    losses: List[float] = []
    step = 0
    if saved:
        if saved["config"] != dataclasses.asdict(config):
            raise ResumeStateError(
                f"checkpoint {ckpt_path} was trained with {saved['config']}, not {config}"
            )
        model.load_state_dict(saved["model"])
        optim.load_state_dict(saved["optimizer"])
        ds.load_state_dict(saved["data"])
        noise.set_state(saved["noise_rng"])
        step = int(saved["step"])
        losses = list(saved.get("losses", []))
    end = config.steps if stop_at is None else min(config.steps, int(stop_at))

    def payload(at: int) -> Dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "config": dataclasses.asdict(config),
            "obs_dim": obs_dim,
            "act_dim": act_dim,
            "task_names": list(store.task_names),
            "task_instructions": list(store.task_instructions),
            "stats": stats,
            "model": model.state_dict(),
            "optimizer": optim.state_dict(),
            "data": ds.state_dict(at),
            "noise_rng": noise.get_state(),
            "step": at,
            "losses": losses,
            "seed": seed,
            "mixture": ds.mixture.describe(),
            "extra": dict(extra or {}),
        }

    model.train()
    bar = tqdm(total=end, initial=step, desc=desc, unit="step", disable=not progress, leave=False)
    window: List[float] = []
    # num_workers=0: gathers are ~1 ms, and the dataset's state_dict is then exact.
    loader = DataLoader(ds, batch_size=None, num_workers=0)
    if step < end:
        for batch in loader:
            step = int(batch["step"])
            optim.lr = _lr_at(step, config)
            obs = batch["observation.state"]  # normalised by the dataset
            if config.obs_noise > 0:
                obs = obs + config.obs_noise * torch.randn(obs.shape, generator=noise)
            target = batch["action"]  # normalised by the dataset
            pred = model(obs, batch["task_index"])
            err = (pred - target).abs() if config.loss == "l1" else (pred - target) ** 2
            mask = (~batch["action_is_pad"]).to(err.dtype).unsqueeze(-1)
            loss = (err * mask).sum() / (mask.sum() * act_dim).clamp_min(1.0)
            optim.zero_grad()
            loss.backward()
            optim.step()
            window.append(float(loss.detach()))
            step += 1
            bar.update(1)
            if len(window) == log_every or step == end:
                losses.append(float(np.mean(window)))
                bar.set_postfix(loss=f"{losses[-1]:.4f}")
                window = []
                if on_log is not None:
                    on_log(step, losses[-1])
            if ckpt_path and checkpoint_every and step % checkpoint_every == 0 and step < end:
                save_checkpoint(ckpt_path, payload(step))
            if step >= end:
                break
    bar.close()
    if ckpt_path:
        save_checkpoint(ckpt_path, payload(step))
    model.eval()
    return TrainResult(model, step, losses, time.perf_counter() - t0, ckpt_path)


class ChunkedPolicy:
    """A sim policy ``(obs, task_index) -> action`` from a :class:`BCPolicy`.

    Keeps the observation history (the first observation repeated at an episode start, as the
    dataset pads), predicts a chunk, executes its first ``execute`` actions, then re-plans.
    ``reset()`` starts a new episode.

    Args:
        model: the trained policy.
        task_names: the model's task names (its one-hot order, i.e. the store's task order).
        execute: actions executed per chunk.
        index_names: the names of the caller's task indices (default: the sim's ``TASK_NAMES``,
            so ``task_index`` is the sim's index; the store may order its tasks differently).
    """

    def __init__(
        self,
        model: BCPolicy,
        task_names: Sequence[str],
        execute: int,
        index_names: Optional[Sequence[str]] = None,
    ) -> None:
        if index_names is None:
            from tempsample_rs.sim.tasks import TASK_NAMES

            index_names = TASK_NAMES
        self.model = model.eval()
        self.task_names = list(task_names)
        self.execute = int(execute)
        position = {n: i for i, n in enumerate(self.task_names)}
        self._to_model = {i: position.get(n) for i, n in enumerate(index_names)}
        self.reset()

    def reset(self) -> None:
        self._history: deque = deque(maxlen=self.model.obs_horizon)
        self._queue: deque = deque()

    def __call__(self, obs: np.ndarray, task_index: int) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if not self._history:
            self._history.extend([obs] * self.model.obs_horizon)
        else:
            self._history.append(obs)
        if not self._queue:
            k = self._to_model.get(int(task_index))
            if k is None:
                raise InvalidArgumentError(
                    f"task index {task_index} is not a task this policy was trained on "
                    f"({', '.join(self.task_names)})"
                )
            hist = torch.from_numpy(np.stack(self._history))[None]
            chunk = self.model.predict(hist, torch.tensor([k]))[0].numpy()
            self._queue.extend(chunk[: self.execute])
        return self._queue.popleft()


def evaluate_policy(
    policy: Union[PathLike, ChunkedPolicy],
    tasks: Sequence[str],
    episodes: int,
    seed: Optional[int] = None,
    *,
    progress: Optional[Callable[[str, float], None]] = None,
) -> Dict[str, Dict[str, Any]]:
    """Success of a policy on sim tasks: ``{task: {"successes", "episodes", "rate", "lengths",
    "outcomes"}}`` (``outcomes``: per-episode success, 1 or 0, in episode order).

    Episode k of every task starts from ``seed + k`` (default ``EVAL_SEED``), the same initial
    states for every policy.
    """
    from tempsample_rs.sim.rollout import EVAL_SEED, evaluate

    run = load_policy(policy) if not isinstance(policy, ChunkedPolicy) else policy
    out: Dict[str, Dict[str, Any]] = {}
    for task in tasks:
        rate, eps = evaluate(
            run, task, episodes, EVAL_SEED if seed is None else seed, return_episodes=True
        )
        out[task] = {
            "successes": int(sum(e["success"] for e in eps)),
            "episodes": int(episodes),
            "rate": float(rate),
            "lengths": [int(e["length"]) for e in eps],
            "outcomes": [int(e["success"]) for e in eps],
        }
        if progress is not None:
            progress(task, float(rate))
    return out
