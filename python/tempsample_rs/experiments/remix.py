"""ReMix (Hejna et al. 2024): learn task weights by group DRO against a reference model.

Model-agnostic pieces, reused by every experiment that wants a ReMix baseline (sparse parity here,
the Panda behaviour-cloning experiment later). Domains are tasks. The three stages are:

1. Train a *reference* model with the base mixture (proportional to task sizes) and keep the
   checkpoint with the best validation loss (:class:`BestCheckpoint`).
2. Train a *proxy* model with group DRO (:func:`run_dro` / :func:`dro_step`). Per step, with
   per-sample losses of the proxy and of the frozen reference on a base-mixture batch:

   - excess loss ``e = loss_proxy - loss_reference``, clipped at 0;
   - ``lambda_i = sum of clipped e in task i / max(1, number of nonzero clipped e in task i)``;
   - ``alpha <- alpha * exp(eta * lambda)``, normalised, then smoothed toward the initial weights:
     ``alpha = (1 - c) * alpha + c * alpha0``;
   - the proxy descends ``sum_i alpha_i * mean of the *unclipped* excess loss in task i``;
   - the running average of ``alpha`` over steps is the result.

   This follows the reference implementation (``jhejna/remix``, ``scripts/train_remix.py``),
   including its per-task normalisation by the count of nonzero entries, its defaults
   ``eta = 0.2`` (``domain_weight_step_size``) and ``c = 0.05`` (``smoothing``), and its running
   mean ``avg += (alpha - avg) / (step + 1)``.
3. Train the final model with the averaged weights as explicit task weights:
   ``TaskMixture.weights(load_remix_weights(path))``.

ReMix compares losses across tasks, so they must be on one scale. Binary cross-entropy is (sparse
parity); for continuous robot actions ReMix discretises each action dimension into uniform bins
over ``[-1, 1]`` and uses the categorical negative log-likelihood (:func:`discretize_actions`,
:func:`binned_action_nll`).

torch is imported only by the functions that need it, so :func:`load_remix_weights` and the numpy
weight update work without it.
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt

from tempsample_rs.errors import InvalidArgumentError, InvalidWeightsError

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = [
    "WEIGHTS_FORMAT",
    "RemixState",
    "RemixResult",
    "BestCheckpoint",
    "per_domain_mean",
    "remix_weight_update",
    "domain_weighted_loss",
    "dro_step",
    "run_dro",
    "discretize_actions",
    "binned_action_nll",
    "save_remix_weights",
    "load_remix_weights",
]

#: ``format`` field of the weights JSON written by :func:`save_remix_weights`.
WEIGHTS_FORMAT = "tempsample-remix-weights"
_WEIGHTS_VERSION = 1


def _check_distribution(weights: npt.ArrayLike, what: str) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.size == 0:
        raise InvalidWeightsError(f"{what} must be a non-empty 1-D array, got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InvalidWeightsError(f"{what} must be finite and >= 0, got {w.tolist()}")
    total = w.sum()
    if total <= 0:
        raise InvalidWeightsError(f"{what} sums to {total}; need a positive sum")
    return w / total


def per_domain_mean(values: npt.ArrayLike, domains: npt.ArrayLike, num_domains: int) -> np.ndarray:
    """Per-domain sum of ``values`` divided by ``max(1, count of nonzero values)`` in the domain.

    Dividing by the nonzero count (not the domain's sample count) is what the reference code does:
    for clipped excess losses it averages over the samples where the proxy is behind.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    d = np.asarray(domains).reshape(-1).astype(np.int64)
    if v.shape != d.shape:
        raise InvalidArgumentError(f"values {v.shape} and domains {d.shape} must match")
    if d.size and (d.min() < 0 or d.max() >= num_domains):
        raise InvalidArgumentError(
            f"domain ids must lie in [0, {num_domains}), got {d.min()}..{d.max()}"
        )
    sums = np.bincount(d, weights=v, minlength=num_domains)
    counts = np.bincount(d, weights=(v != 0).astype(np.float64), minlength=num_domains)
    return sums / np.maximum(counts, 1.0)


def remix_weight_update(
    alpha: npt.ArrayLike,
    alpha0: npt.ArrayLike,
    excess: npt.ArrayLike,
    domains: npt.ArrayLike,
    eta: float = 0.2,
    smoothing: float = 0.05,
) -> np.ndarray:
    """One ReMix/DoReMi step on the task weights; returns the new ``alpha`` (float64, sums to 1).

    ``excess`` is the per-sample excess loss (proxy minus reference) of one batch, *unclipped*:
    it is clipped at 0 here. ``domains`` gives each sample's task id.
    """
    a = np.asarray(alpha, dtype=np.float64)
    a0 = np.asarray(alpha0, dtype=np.float64)
    if a.shape != a0.shape or a.ndim != 1:
        raise InvalidArgumentError(
            f"alpha {a.shape} and alpha0 {a0.shape} must be equal 1-D shapes"
        )
    if not (eta >= 0 and math.isfinite(eta)):
        raise InvalidArgumentError(f"eta = {eta}; expected a finite number >= 0")
    if not 0 <= smoothing <= 1:
        raise InvalidArgumentError(f"smoothing = {smoothing}; expected a number in [0, 1]")
    clipped = np.clip(np.asarray(excess, dtype=np.float64), 0.0, None)
    lam = per_domain_mean(clipped, domains, a.size)
    # Subtracting the max before exp changes nothing after normalising but cannot overflow.
    logits = np.log(np.maximum(a, 1e-300)) + eta * lam
    new = np.exp(logits - logits.max())
    new /= new.sum()
    return (1.0 - smoothing) * new + smoothing * a0


@dataclass
class RemixState:
    """Task weights during a DRO run.

    Args:
        alpha0: initial weights (the base mixture; normalised here).
        eta: step size of the exponentiated-gradient update.
        smoothing: ``c`` in ``alpha = (1 - c) alpha + c alpha0``.
    """

    alpha0: np.ndarray
    eta: float = 0.2
    smoothing: float = 0.05
    alpha: np.ndarray = field(init=False)
    average: np.ndarray = field(init=False)
    steps: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.alpha0 = _check_distribution(self.alpha0, "alpha0")
        self.alpha = self.alpha0.copy()
        self.average = self.alpha0.copy()

    @property
    def num_domains(self) -> int:
        return int(self.alpha0.size)

    def update(self, excess: npt.ArrayLike, domains: npt.ArrayLike) -> np.ndarray:
        """Apply one update from a batch's unclipped excess losses; returns the new ``alpha``."""
        self.alpha = remix_weight_update(
            self.alpha, self.alpha0, excess, domains, self.eta, self.smoothing
        )
        # Running mean over steps, as the reference: avg += (alpha - avg) / (step + 1).
        self.average = self.average + (self.alpha - self.average) / (self.steps + 1)
        self.steps += 1
        return self.alpha


def domain_weighted_loss(
    excess: torch.Tensor, domains: torch.Tensor, alpha: npt.ArrayLike
) -> torch.Tensor:
    """``sum_i alpha_i * per_domain_mean(excess)_i`` as a differentiable torch scalar.

    ``excess`` is unclipped (DoReMi's objective; the reference code notes this was confirmed with
    its authors). ``alpha`` is treated as a constant.
    """
    import torch

    a = torch.as_tensor(np.asarray(alpha, dtype=np.float64), dtype=excess.dtype)
    d = domains.to(torch.int64).reshape(-1)
    e = excess.reshape(-1)
    sums = torch.zeros(a.numel(), dtype=e.dtype).index_add(0, d, e)
    counts = torch.zeros(a.numel(), dtype=e.dtype).index_add(0, d, (e != 0).to(e.dtype))
    return torch.dot(a, sums / counts.clamp(min=1.0))


#: ``per_sample_loss(model, batch) -> Tensor[B]``: the model's loss on each sample of a batch.
PerSampleLoss = Callable[[Any, Any], "torch.Tensor"]


def dro_step(
    proxy: torch.nn.Module,
    reference: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: Any,
    domains: npt.ArrayLike,
    per_sample_loss: PerSampleLoss,
    state: RemixState,
) -> Dict[str, np.ndarray]:
    """One DRO step: update ``state``'s weights, then one optimizer step of the proxy.

    The batch must come from the base mixture (the weights act through the loss, not the
    sampler). Returns per-task mean proxy, reference and excess losses of the batch (numpy).
    """
    import torch

    d = torch.as_tensor(np.asarray(domains), dtype=torch.int64)
    with torch.no_grad():
        ref_losses = per_sample_loss(reference, batch)
    proxy_losses = per_sample_loss(proxy, batch)
    excess = proxy_losses - ref_losses
    excess_np = excess.detach().to(torch.float64).numpy()
    alpha = state.update(excess_np, d.numpy())
    loss = domain_weighted_loss(excess, d, alpha)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    n = state.num_domains
    d_np = d.numpy()
    counts = np.maximum(np.bincount(d_np, minlength=n), 1)

    def mean_of(x: torch.Tensor) -> np.ndarray:
        v = x.detach().to(torch.float64).numpy()
        return np.bincount(d_np, weights=v, minlength=n) / counts

    return {
        "loss": np.asarray(float(loss.detach())),
        "proxy_loss": mean_of(proxy_losses),
        "reference_loss": mean_of(ref_losses),
        "excess_loss": mean_of(excess),
    }


@dataclass
class RemixResult:
    """Outcome of :func:`run_dro`.

    Attributes:
        average_alpha: running mean of the weights over all steps: the ReMix weights.
        final_alpha: the weights after the last step.
        history_steps: steps at which ``history_alpha`` rows were recorded.
        history_alpha: ``[len(history_steps), num_domains]`` weights over training.
    """

    average_alpha: np.ndarray
    final_alpha: np.ndarray
    history_steps: List[int]
    history_alpha: np.ndarray


def run_dro(
    proxy: torch.nn.Module,
    reference: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batches: Iterable[Tuple[Any, npt.ArrayLike]],
    per_sample_loss: PerSampleLoss,
    alpha0: npt.ArrayLike,
    eta: float = 0.2,
    smoothing: float = 0.05,
    record_every: int = 100,
    callback: Optional[Callable[[int, Dict[str, np.ndarray], RemixState], None]] = None,
) -> RemixResult:
    """Run the DRO stage over ``batches`` (pairs of a model batch and its task ids).

    ``reference`` is put in eval mode and never updated. ``callback(step, info, state)`` is called
    after every step (``step`` counts from 1), e.g. for logging.
    """
    reference.eval()
    proxy.train()
    state = RemixState(np.asarray(alpha0, dtype=np.float64), eta=eta, smoothing=smoothing)
    steps: List[int] = [0]
    rows: List[np.ndarray] = [state.alpha.copy()]
    for step, (batch, domains) in enumerate(batches, start=1):
        info = dro_step(proxy, reference, optimizer, batch, domains, per_sample_loss, state)
        if record_every > 0 and step % record_every == 0:
            steps.append(step)
            rows.append(state.alpha.copy())
        if callback is not None:
            callback(step, info, state)
    return RemixResult(state.average.copy(), state.alpha.copy(), steps, np.stack(rows))


class BestCheckpoint:
    """Keeps a copy of the model state with the lowest validation loss seen so far.

    The reference model of ReMix is this checkpoint, not the last one: an overfit reference would
    make every task look "behind" on held-out data.
    """

    def __init__(self) -> None:
        self.best_loss = math.inf
        self.best_step: Optional[int] = None
        self.state: Optional[Dict[str, Any]] = None

    def update(self, model: torch.nn.Module, val_loss: float, step: int) -> bool:
        """Record ``model`` if ``val_loss`` is the best so far; returns whether it was."""
        if val_loss < self.best_loss:
            self.best_loss = float(val_loss)
            self.best_step = int(step)
            self.state = copy.deepcopy(model.state_dict())
            return True
        return False

    def restore(self, model: torch.nn.Module) -> torch.nn.Module:
        """Load the best state into ``model`` (in place) and return it."""
        if self.state is None:
            raise InvalidArgumentError("BestCheckpoint.restore: no checkpoint was recorded")
        model.load_state_dict(self.state)
        return model


def discretize_actions(actions: Any, num_bins: int, low: float = -1.0, high: float = 1.0) -> Any:
    """Bin index (int64) of each action value in ``num_bins`` uniform bins over ``[low, high]``.

    Values outside are clipped into the end bins; ``high`` itself falls in the last bin. Works on
    numpy arrays and torch tensors. Actions are expected normalised (ReMix uses ``[-1, 1]``).
    """
    if num_bins < 1:
        raise InvalidArgumentError(f"num_bins = {num_bins}; expected >= 1")
    if not high > low:
        raise InvalidArgumentError(f"high = {high} must exceed low = {low}")
    scale = num_bins / (high - low)
    if type(actions).__module__.startswith("torch"):
        import torch

        idx = torch.floor((actions - low) * scale).to(torch.int64)
        return idx.clamp(0, num_bins - 1)
    a = np.asarray(actions, dtype=np.float64)
    return np.clip(np.floor((a - low) * scale), 0, num_bins - 1).astype(np.int64)


def binned_action_nll(
    logits: torch.Tensor,
    actions: torch.Tensor,
    low: float = -1.0,
    high: float = 1.0,
    reduction: str = "sum",
) -> torch.Tensor:
    """Per-sample categorical NLL of continuous ``actions`` under per-dimension bin ``logits``.

    ``logits`` is ``[B, ..., num_bins]`` and ``actions`` ``[B, ...]`` (e.g. ``[B, horizon, dim]``).
    The NLL is summed (``reduction="sum"``, as the reference code) or averaged (``"mean"``) over
    every non-batch dimension, giving one loss per sample: comparable across tasks, which is what
    ReMix's excess losses need.
    """
    import torch

    if logits.shape[:-1] != actions.shape:
        raise InvalidArgumentError(
            f"logits {tuple(logits.shape)} must be actions {tuple(actions.shape)} + [num_bins]"
        )
    bins = discretize_actions(actions, logits.shape[-1], low, high)
    nll = -torch.log_softmax(logits, dim=-1).gather(-1, bins.unsqueeze(-1)).squeeze(-1)
    nll = nll.reshape(nll.shape[0], -1)
    if reduction == "sum":
        return nll.sum(dim=1)
    if reduction == "mean":
        return nll.mean(dim=1)
    raise InvalidArgumentError(f"reduction = {reduction!r}; expected 'sum' or 'mean'")


def save_remix_weights(
    path: os.PathLike[str] | str,
    weights: npt.ArrayLike,
    task_names: Optional[Sequence[str]] = None,
    config: Optional[Dict[str, Any]] = None,
    extra: Optional[Dict[str, Any]] = None,
) -> Dict[str, Any]:
    """Write ReMix weights as JSON (atomically) and return the document.

    The file holds ``tasks`` (``[{"id", "name", "weight"}]`` in task-id order), ``weights``
    (name -> weight), the run's ``config`` and anything in ``extra`` (e.g. the weight history).
    """
    w = _check_distribution(weights, "weights")
    names = list(task_names) if task_names is not None else [f"task_{i}" for i in range(w.size)]
    if len(names) != w.size or len(set(names)) != len(names):
        raise InvalidArgumentError(f"need {w.size} distinct task names, got {names}")
    doc: Dict[str, Any] = {
        "format": WEIGHTS_FORMAT,
        "version": _WEIGHTS_VERSION,
        "tasks": [
            {"id": i, "name": n, "weight": float(x)} for i, (n, x) in enumerate(zip(names, w))
        ],
        "weights": {n: float(x) for n, x in zip(names, w)},
        "config": dict(config or {}),
    }
    if extra:
        doc.update(extra)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)
    return doc


def load_remix_weights(
    path: os.PathLike[str] | str, task_names: Optional[Sequence[str]] = None
) -> np.ndarray:
    """Task weights (float64, sum 1) from a file written by :func:`save_remix_weights`.

    Without ``task_names`` they are in the file's task-id order; with them, in that order (looked
    up by name: use it when the consumer's task numbering may differ). Feed the result to
    ``TaskMixture.weights``.
    """
    with open(path) as f:
        try:
            doc = json.load(f)
        except json.JSONDecodeError as exc:
            raise InvalidArgumentError(f"{path}: not JSON ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != WEIGHTS_FORMAT:
        raise InvalidArgumentError(f"{path}: 'format' must be {WEIGHTS_FORMAT!r}")
    if doc.get("version") != _WEIGHTS_VERSION:
        raise InvalidArgumentError(
            f"{path}: version {doc.get('version')!r}; this reads {_WEIGHTS_VERSION}"
        )
    tasks = sorted(doc.get("tasks", []), key=lambda t: t["id"])
    if [t["id"] for t in tasks] != list(range(len(tasks))):
        raise InvalidArgumentError(f"{path}: task ids must be 0..n-1")
    if task_names is None:
        values = [t["weight"] for t in tasks]
    else:
        by_name = {t["name"]: t["weight"] for t in tasks}
        missing = [n for n in task_names if n not in by_name]
        if missing:
            raise InvalidArgumentError(
                f"{path}: no weight for tasks {missing}; it has {sorted(by_name)}"
            )
        values = [by_name[n] for n in task_names]
    return _check_distribution(values, f"{path}: weights")
