"""Multi-task sparse parity (the seed paper's Appendix A) with every sampler we compare.

Setup (paper values unless said otherwise):

- ``T = 10`` tasks; input = ``n = 50`` random bits (encoded as -1/+1) plus a one-hot task id
  (60 inputs). Task ``i``'s label is the XOR of its own ``k = 3`` bits; the ``T`` bit subsets are
  disjoint (drawn as one random permutation of the bits).
- Task frequencies are Zipf with ``alpha = 1.5``: ``P(t) = t^-alpha / sum_i i^-alpha``. Here that is
  a finite training pool: task ``i`` owns ``N_i = round(pool_size * P(i))`` items, laid out as
  one "episode" per task, and :class:`tempsample_rs.IndexSampler` picks the task *and* the item of
  every training sample (without replacement within a task's epoch). Item ``g`` of the pool has
  bits ``hash(seed, g)``, so the pool costs no memory and the default pool (``steps * batch``
  items, i.e. about one epoch under proportional sampling) stands in for the paper's fresh data.
- An MLP with two hidden layers of 100 ReLU units, Adam (lr ``1e-3``, no weight decay), binary
  cross-entropy; a balanced test set of 1,000 samples per task.
- The paper trains 250,000 steps at batch 10,000 on a GPU; ``steps`` and ``batch_size`` are
  parameters (the CLI defaults fit a CPU budget).

Samplers: proportional ("random", tau = 1), fixed tau, any temperature schedule, uniform, and ReMix
(reference = the proportional run of the same seed at its best validation loss, then a DRO proxy
run, then a run with the averaged weights; see :mod:`tempsample_rs.experiments.remix`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

import tempsample_rs as ts
from tempsample_rs.errors import InvalidArgumentError
from tempsample_rs.experiments import remix as remix_lib
from tempsample_rs.extras import require

__all__ = [
    "ParityConfig",
    "ParityProblem",
    "RunResult",
    "SAMPLERS",
    "MAIN_SAMPLERS",
    "ABLATION_SAMPLERS",
    "sampler_label",
    "zipf_task_sizes",
    "build_mixture",
    "make_model",
    "train_run",
    "run_remix_weights",
    "steps_to_accuracy",
    "run_experiment",
    "mean_ci",
    "steps_table",
    "accuracy_table",
    "probability_table",
    "ablation_tables",
    "summary_lines",
    "plot_curves",
    "plot_remix_alpha",
    "setup_text",
    "update_page",
    "write_results",
]

# Bump when a change alters training results, so cached runs are not reused across it.
_CODE_VERSION = 1

# Hash streams: training pool items, test set, validation set.
_STREAM_TRAIN, _STREAM_TEST, _STREAM_VAL = 1, 2, 3

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


@dataclass(frozen=True)
class ParityConfig:
    """Everything one sparse-parity training run depends on (besides sampler and seed).

    Args:
        num_tasks: ``T``.
        n_bits: ``n``, random input bits (the one-hot task id is added to them).
        k: bits per task's parity.
        zipf_alpha: exponent of the Zipf task frequencies.
        pool_size: items in the training pool over all tasks; ``None`` = ``steps * batch_size``.
        hidden: units per hidden layer.
        depth: hidden layers.
        lr: Adam learning rate (no weight decay).
        steps: optimizer steps of every run (the ReMix proxy run included).
        batch_size: samples per step.
        eval_every: steps between evaluations on the test set.
        test_per_task: balanced test samples per task.
        val_size: validation samples (base-mixture frequencies) for ReMix's reference checkpoint.
        replacement: pool items drawn with replacement instead of per-task epochs.
        remix_eta: ReMix weight step size.
        remix_smoothing: ReMix smoothing toward the initial weights.
        threshold: accuracy for the "steps to reach" metric.
    """

    num_tasks: int = 10
    n_bits: int = 50
    k: int = 3
    zipf_alpha: float = 1.5
    pool_size: Optional[int] = None
    hidden: int = 100
    depth: int = 2
    lr: float = 1e-3
    steps: int = 10_000
    batch_size: int = 1000
    eval_every: int = 100
    test_per_task: int = 1000
    val_size: int = 10_000
    replacement: bool = False
    remix_eta: float = 0.2
    remix_smoothing: float = 0.05
    threshold: float = 0.95

    def __post_init__(self) -> None:
        if self.num_tasks < 1 or self.k < 1 or self.num_tasks * self.k > self.n_bits:
            raise InvalidArgumentError(
                f"need num_tasks * k <= n_bits for disjoint subsets, got {self.num_tasks} * "
                f"{self.k} > {self.n_bits}"
            )
        if self.n_bits > 64:
            raise InvalidArgumentError(f"n_bits = {self.n_bits}; the item hash gives at most 64")
        for name in ("steps", "batch_size", "eval_every", "test_per_task", "hidden", "depth"):
            if getattr(self, name) < 1:
                raise InvalidArgumentError(f"{name} = {getattr(self, name)}; expected >= 1")
        if self.pool_size is not None and self.pool_size < self.num_tasks:
            raise InvalidArgumentError(f"pool_size = {self.pool_size}; need >= num_tasks")

    @property
    def total_samples(self) -> int:
        return self.steps * self.batch_size

    @property
    def resolved_pool_size(self) -> int:
        return int(self.pool_size) if self.pool_size is not None else self.total_samples

    def fingerprint(self) -> str:
        """Short digest of the config (and code version) that names cached runs."""
        doc = json.dumps(
            {"v": _CODE_VERSION, "sampler_format": ts.SAMPLER_FORMAT, **asdict(self)},
            sort_keys=True,
        )
        return hashlib.sha256(doc.encode()).hexdigest()[:12]


def _splitmix64(x: np.ndarray) -> np.ndarray:
    # uint64 array arithmetic wraps modulo 2^64 silently, which is what the mix needs.
    z = (x + np.uint64(0x9E3779B97F4A7C15)) & _M64
    z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _M64
    z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _M64
    return z ^ (z >> np.uint64(31))


def zipf_task_sizes(num_tasks: int, alpha: float, total: int) -> np.ndarray:
    """``round(total * t^-alpha / sum_i i^-alpha)`` for ``t = 1..num_tasks``, each at least 1."""
    p = np.arange(1, num_tasks + 1, dtype=np.float64) ** -float(alpha)
    p /= p.sum()
    return np.maximum(np.rint(total * p), 1).astype(np.int64)


class ParityProblem:
    """One draw of the multi-task sparse-parity problem: bit subsets, pool sizes, data.

    Args:
        config: the experiment configuration.
        seed: picks the bit subsets and the hash key of every pool, test and validation item.
    """

    def __init__(self, config: ParityConfig, seed: int) -> None:
        self.config = config
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0x5A7])
        perm = rng.permutation(config.n_bits)
        self.subsets = perm[: config.num_tasks * config.k].reshape(config.num_tasks, config.k)
        self.sizes = zipf_task_sizes(config.num_tasks, config.zipf_alpha, config.resolved_pool_size)
        self._key = _splitmix64(np.array([self.seed], dtype=np.uint64))[0]
        self.task_names = [f"task_{i + 1}" for i in range(config.num_tasks)]

    @property
    def num_inputs(self) -> int:
        return self.config.n_bits + self.config.num_tasks

    @property
    def episode_lengths(self) -> np.ndarray:
        """One episode per task, of ``N_i`` frames: the pool as an episode table."""
        return self.sizes

    @property
    def episode_tasks(self) -> np.ndarray:
        return np.arange(self.config.num_tasks, dtype=np.int64)

    def bits(self, index: np.ndarray, stream: int = _STREAM_TRAIN) -> np.ndarray:
        """Bits (uint8 ``[m, n_bits]``) of items ``index`` of ``stream``: a pure function."""
        idx = np.asarray(index, dtype=np.int64).astype(np.uint64)
        salt = _splitmix64(np.array([self._key ^ np.uint64(stream)], dtype=np.uint64))[0]
        z = _splitmix64(idx ^ salt)
        shifts = np.arange(self.config.n_bits, dtype=np.uint64)
        return ((z[:, None] >> shifts[None, :]) & np.uint64(1)).astype(np.uint8)

    def labels(self, bits: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        """XOR of each sample's task bits (uint8 0/1)."""
        t = np.asarray(tasks, dtype=np.int64)
        chosen = bits[np.arange(bits.shape[0])[:, None], self.subsets[t]]
        return (chosen.sum(axis=1) % 2).astype(np.uint8)

    def encode(self, bits: np.ndarray, tasks: np.ndarray) -> np.ndarray:
        """Network input (float32 ``[m, n_bits + T]``): bits as -1/+1, then the one-hot task id."""
        m = bits.shape[0]
        x = np.zeros((m, self.num_inputs), dtype=np.float32)
        x[:, : self.config.n_bits] = bits.astype(np.float32) * 2.0 - 1.0
        x[np.arange(m), self.config.n_bits + np.asarray(tasks, dtype=np.int64)] = 1.0
        return x

    def batch(
        self, index: np.ndarray, tasks: np.ndarray, stream: int = _STREAM_TRAIN
    ) -> Tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` for items ``index`` (global pool frame ids) of tasks ``tasks``."""
        b = self.bits(index, stream)
        return self.encode(b, tasks), self.labels(b, tasks).astype(np.float32)

    def test_set(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Balanced test set: ``(x, y, tasks)`` with ``test_per_task`` samples of every task."""
        n = self.config.test_per_task
        tasks = np.repeat(np.arange(self.config.num_tasks, dtype=np.int64), n)
        x, y = self.batch(np.arange(tasks.size), tasks, _STREAM_TEST)
        return x, y, tasks

    def validation_set(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Held-out set with the base (proportional) task frequencies, for ReMix's reference."""
        p = self.sizes / self.sizes.sum()
        counts = np.maximum(np.rint(p * self.config.val_size), 1).astype(np.int64)
        tasks = np.repeat(np.arange(self.config.num_tasks, dtype=np.int64), counts)
        x, y = self.batch(np.arange(tasks.size), tasks, _STREAM_VAL)
        return x, y, tasks


# Sampler name -> (label, factory(sizes) -> TaskMixture). ReMix is special-cased (learned weights).
_Factory = Callable[[np.ndarray], Any]


def _schedule(spec: str) -> _Factory:
    return lambda s: ts.TaskMixture.temperature(s, spec)


SAMPLERS: Dict[str, Tuple[str, Optional[_Factory]]] = {
    "random": ("random (tau = 1)", lambda s: ts.TaskMixture.proportional(s)),
    "fixed5": ("fixed tau = 5", _schedule("constant:5")),
    "cosine_warm": ("cosine 1 -> 5", _schedule("cosine:1:5")),
    "cosine_decay": ("cosine 5 -> 1", _schedule("cosine:5:1")),
    "linear_warm": ("linear 1 -> 5", _schedule("linear:1:5")),
    "linear_decay": ("linear 5 -> 1", _schedule("linear:5:1")),
    "exp_warm": ("exponential 1 -> 5", _schedule("exponential:1:5")),
    "exp_decay": ("exponential 5 -> 1", _schedule("exponential:5:1")),
    "uniform": ("uniform", lambda s: ts.TaskMixture.uniform(s)),
    "remix": ("ReMix", None),
}
MAIN_SAMPLERS = ["random", "fixed5", "cosine_warm", "cosine_decay", "uniform", "remix"]
ABLATION_SAMPLERS = [
    "cosine_warm",
    "cosine_decay",
    "exp_warm",
    "exp_decay",
    "linear_warm",
    "linear_decay",
]


def sampler_label(name: str) -> str:
    """Human label of a sampler name (``temp:<schedule>`` names label themselves)."""
    if name in SAMPLERS:
        return SAMPLERS[name][0]
    return name


def build_mixture(name: str, sizes: np.ndarray, remix_weights: Optional[np.ndarray] = None) -> Any:
    """The :class:`tempsample_rs.TaskMixture` of sampler ``name``.

    ``name`` is a key of :data:`SAMPLERS` or ``temp:<schedule>`` (e.g. ``temp:cosine:1:3``, any
    string ``Schedule.parse`` takes). ``remix`` needs ``remix_weights``.
    """
    if name == "remix":
        if remix_weights is None:
            raise InvalidArgumentError("sampler 'remix' needs remix_weights")
        return ts.TaskMixture.weights(np.asarray(remix_weights, dtype=np.float64))
    if name.startswith("temp:"):
        return ts.TaskMixture.temperature(sizes, ts.Schedule.parse(name[len("temp:") :]))
    if name not in SAMPLERS:
        raise InvalidArgumentError(
            f"unknown sampler {name!r}; expected one of {sorted(SAMPLERS)} or temp:<schedule>"
        )
    factory = SAMPLERS[name][1]
    assert factory is not None
    return factory(sizes)


def make_model(config: ParityConfig, num_inputs: int, seed: int) -> Any:
    """The MLP, initialised from ``seed``: all samplers of one seed start from the same weights."""
    import torch

    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    layers: List[Any] = []
    width = num_inputs
    for _ in range(config.depth):
        layers += [torch.nn.Linear(width, config.hidden), torch.nn.ReLU()]
        width = config.hidden
    layers.append(torch.nn.Linear(width, 1))
    model = torch.nn.Sequential(*layers)
    torch.random.set_rng_state(gen_state)
    return model


def _per_sample_bce(model: Any, batch: Tuple[Any, Any]) -> Any:
    import torch

    x, y = batch
    return torch.nn.functional.binary_cross_entropy_with_logits(
        model(x).squeeze(1), y, reduction="none"
    )


@dataclass
class RunResult:
    """History of one training run.

    Attributes:
        sampler, seed: what was run.
        steps: evaluation steps (0 first).
        test_loss, test_acc: ``[len(steps), T]`` per-task BCE and accuracy on the test set.
        task_fraction: fraction of training samples drawn from each task.
        wall_s: seconds the run took.
        remix_weights: the weights used (ReMix runs only).
        remix_alpha: ``[len(remix_alpha_steps), T]`` DRO weights over the proxy run (ReMix only).
        reference_best_step: step of the reference checkpoint (ReMix only).
    """

    sampler: str
    seed: int
    steps: List[int]
    test_loss: np.ndarray
    test_acc: np.ndarray
    task_fraction: np.ndarray
    wall_s: float
    remix_weights: Optional[np.ndarray] = None
    remix_alpha: Optional[np.ndarray] = None
    remix_alpha_steps: Optional[List[int]] = None
    reference_best_step: Optional[int] = None
    extra: Dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {}
        for k, v in asdict(self).items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_json(cls, doc: Dict[str, Any]) -> RunResult:
        d = dict(doc)
        for k in ("test_loss", "test_acc", "task_fraction", "remix_weights", "remix_alpha"):
            if d.get(k) is not None:
                d[k] = np.asarray(d[k], dtype=np.float64)
        return cls(**d)


def _evaluate(model: Any, x: Any, y: Any, tasks: np.ndarray, num_tasks: int) -> Tuple[Any, Any]:
    import torch

    with torch.no_grad():
        logits = model(x).squeeze(1)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, y, reduction="none")
        correct = ((logits > 0).to(y.dtype) == y).to(torch.float64)
    counts = np.maximum(np.bincount(tasks, minlength=num_tasks), 1)
    per_loss = np.bincount(tasks, weights=loss.double().numpy(), minlength=num_tasks) / counts
    per_acc = np.bincount(tasks, weights=correct.numpy(), minlength=num_tasks) / counts
    return per_loss, per_acc


def train_run(
    problem: ParityProblem,
    sampler: str,
    seed: int,
    remix_weights: Optional[np.ndarray] = None,
    keep_best_validation: bool = False,
    log: Optional[Callable[[str], None]] = None,
) -> Tuple[RunResult, Optional[remix_lib.BestCheckpoint]]:
    """Train one model with sampler ``sampler``; evaluate every ``eval_every`` steps.

    The task and pool item of every training sample come from an :class:`IndexSampler` over the
    pool's episode table. With ``keep_best_validation`` the state with the lowest validation loss
    (checked at each evaluation) is returned too: ReMix's reference model.
    """
    import torch

    cfg = problem.config
    mixture = build_mixture(sampler, problem.sizes, remix_weights)
    smp = ts.IndexSampler(
        problem.episode_lengths,
        problem.episode_tasks,
        mixture,
        cfg.total_samples,
        seed=seed,
        replacement=cfg.replacement,
    )
    model = make_model(cfg, problem.num_inputs, seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=0.0)
    xt_np, yt_np, tt = problem.test_set()
    xt, yt = torch.from_numpy(xt_np), torch.from_numpy(yt_np)
    if keep_best_validation:
        xv, yv, tv = problem.validation_set()
        xv_t, yv_t = torch.from_numpy(xv), torch.from_numpy(yv)
        best = remix_lib.BestCheckpoint()
    else:
        best = None
    steps: List[int] = []
    losses: List[np.ndarray] = []
    accs: List[np.ndarray] = []
    counts = np.zeros(cfg.num_tasks, dtype=np.int64)

    def evaluate(step: int) -> None:
        model.eval()
        loss, acc = _evaluate(model, xt, yt, tt, cfg.num_tasks)
        steps.append(step)
        losses.append(loss)
        accs.append(acc)
        if best is not None:
            with torch.no_grad():
                vl = float(_per_sample_bce(model, (xv_t, yv_t)).mean())
            best.update(model, vl, step)
        model.train()

    t0 = time.perf_counter()
    evaluate(0)
    for step in range(1, cfg.steps + 1):
        s = smp.sample((step - 1) * cfg.batch_size, cfg.batch_size)
        tasks = s["task_index"]
        counts += np.bincount(tasks, minlength=cfg.num_tasks)
        x, y = problem.batch(s["index"], tasks)
        loss = _per_sample_bce(model, (torch.from_numpy(x), torch.from_numpy(y))).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % cfg.eval_every == 0 or step == cfg.steps:
            evaluate(step)
    wall = time.perf_counter() - t0
    result = RunResult(
        sampler=sampler,
        seed=int(seed),
        steps=steps,
        test_loss=np.stack(losses),
        test_acc=np.stack(accs),
        task_fraction=counts / counts.sum(),
        wall_s=wall,
        remix_weights=None if remix_weights is None else np.asarray(remix_weights, np.float64),
    )
    if log is not None:
        log(
            f"{sampler} seed {seed}: {wall:.1f} s, final mean acc "
            f"{result.test_acc[-1].mean():.3f}, per task "
            f"{np.round(result.test_acc[-1], 2).tolist()}"
        )
    return result, best


def run_remix_weights(
    problem: ParityProblem,
    reference: Any,
    seed: int,
    log: Optional[Callable[[str], None]] = None,
) -> remix_lib.RemixResult:
    """ReMix's DRO stage on sparse parity: a fresh proxy trained against ``reference``.

    Batches come from the base (proportional) mixture through an :class:`IndexSampler`, as in the
    reference implementation, where the weights act through the loss.
    """
    import torch

    cfg = problem.config
    smp = ts.IndexSampler(
        problem.episode_lengths,
        problem.episode_tasks,
        ts.TaskMixture.proportional(problem.sizes),
        cfg.total_samples,
        seed=seed,
        replacement=cfg.replacement,
    )
    # A different init from the reference (which shares the seed's init with the other runs).
    proxy = make_model(cfg, problem.num_inputs, seed + 1_000_003)
    opt = torch.optim.Adam(proxy.parameters(), lr=cfg.lr, weight_decay=0.0)

    def batches():
        for step in range(cfg.steps):
            s = smp.sample(step * cfg.batch_size, cfg.batch_size)
            x, y = problem.batch(s["index"], s["task_index"])
            yield (torch.from_numpy(x), torch.from_numpy(y)), s["task_index"]

    t0 = time.perf_counter()
    out = remix_lib.run_dro(
        proxy,
        reference,
        opt,
        batches(),
        _per_sample_bce,
        alpha0=problem.sizes / problem.sizes.sum(),
        eta=cfg.remix_eta,
        smoothing=cfg.remix_smoothing,
        record_every=cfg.eval_every,
    )
    if log is not None:
        log(
            f"remix DRO seed {seed}: {time.perf_counter() - t0:.1f} s, average alpha "
            f"{np.round(out.average_alpha, 3).tolist()}"
        )
    return out


def steps_to_accuracy(result: RunResult, threshold: float) -> np.ndarray:
    """First evaluation step at which each task's test accuracy is >= ``threshold`` (NaN: never)."""
    acc = result.test_acc
    out = np.full(acc.shape[1], np.nan)
    steps = np.asarray(result.steps, dtype=np.float64)
    for t in range(acc.shape[1]):
        hit = np.nonzero(acc[:, t] >= threshold)[0]
        if hit.size:
            out[t] = steps[hit[0]]
    return out


class _Cache:
    """Finished runs as JSON (and reference checkpoints) under ``root``, keyed by config."""

    def __init__(self, root: Optional[str], config: ParityConfig) -> None:
        self.root = root
        self.prefix = config.fingerprint()
        if root:
            os.makedirs(root, exist_ok=True)

    def _path(self, sampler: str, seed: int, suffix: str) -> Optional[str]:
        if not self.root:
            return None
        safe = sampler.replace(":", "_")
        return os.path.join(self.root, f"{self.prefix}_{safe}_seed{seed}{suffix}")

    def load(self, sampler: str, seed: int) -> Optional[RunResult]:
        p = self._path(sampler, seed, ".json")
        if p and os.path.exists(p):
            with open(p) as f:
                return RunResult.from_json(json.load(f))
        return None

    def save(self, result: RunResult) -> None:
        p = self._path(result.sampler, result.seed, ".json")
        if p:
            tmp = p + ".tmp"
            with open(tmp, "w") as f:
                json.dump(result.to_json(), f)
            os.replace(tmp, p)

    def reference_path(self, seed: int) -> Optional[str]:
        return self._path("reference", seed, ".pt")


def run_experiment(
    config: ParityConfig,
    samplers: Sequence[str],
    seeds: Sequence[int],
    cache_dir: Optional[str] = None,
    weights_dir: Optional[str] = None,
    log: Optional[Callable[[str], None]] = print,
) -> Dict[str, List[RunResult]]:
    """Train every sampler on every seed; returns ``{sampler: [result per seed]}``.

    Runs found in ``cache_dir`` (same config fingerprint) are read instead of trained. ReMix per
    seed: the proportional run of that seed is the reference (best validation checkpoint), then
    the DRO proxy run, then the final run with the averaged weights, written to ``weights_dir``.
    """
    import torch

    cache = _Cache(cache_dir, config)
    results: Dict[str, List[RunResult]] = {s: [] for s in samplers}
    for seed in seeds:
        problem = ParityProblem(config, seed)
        reference: Optional[Any] = None
        # ReMix needs the proportional run's checkpoint, so that run goes first.
        order = sorted(samplers, key=lambda s: (s != "random", s == "remix"))
        for sampler in order:
            cached = cache.load(sampler, seed)
            if cached is not None:
                cached.extra["from_cache"] = True
                results[sampler].append(cached)
                if log:
                    log(f"{sampler} seed {seed}: cached ({cached.wall_s:.1f} s when run)")
                continue
            if sampler != "remix":
                keep = "remix" in samplers and sampler == "random"
                res, best = train_run(problem, sampler, seed, keep_best_validation=keep, log=log)
                if best is not None:
                    reference = best.restore(make_model(config, problem.num_inputs, seed))
                    res.reference_best_step = best.best_step
                    ref_path = cache.reference_path(seed)
                    if ref_path:
                        torch.save({"state": best.state, "step": best.best_step}, ref_path)
                cache.save(res)
                results[sampler].append(res)
                continue
            if reference is None:
                reference = _load_or_train_reference(problem, seed, cache, log)
            t0 = time.perf_counter()
            dro = run_remix_weights(problem, reference, seed, log=log)
            dro_s = time.perf_counter() - t0
            if weights_dir:
                remix_lib.save_remix_weights(
                    os.path.join(weights_dir, f"parity_remix_weights_seed{seed}.json"),
                    dro.average_alpha,
                    problem.task_names,
                    config={"experiment": "parity", "seed": seed, **asdict(config)},
                    extra={"final_alpha": dro.final_alpha.tolist()},
                )
            res, _ = train_run(problem, "remix", seed, remix_weights=dro.average_alpha, log=log)
            res.remix_alpha = dro.history_alpha
            res.remix_alpha_steps = dro.history_steps
            res.extra["dro_wall_s"] = dro_s
            # Count the DRO stage in the run's cost (the reference is the random run's cost).
            res.wall_s += dro_s
            cache.save(res)
            results["remix"].append(res)
    return results


def _load_or_train_reference(
    problem: ParityProblem, seed: int, cache: _Cache, log: Optional[Callable[[str], None]]
) -> Any:
    import torch

    model = make_model(problem.config, problem.num_inputs, seed)
    path = cache.reference_path(seed)
    if path and os.path.exists(path):
        model.load_state_dict(torch.load(path)["state"])
        return model
    _, best = train_run(problem, "random", seed, keep_best_validation=True, log=log)
    assert best is not None
    if path:
        torch.save({"state": best.state, "step": best.best_step}, path)
    return best.restore(model)


# --------------------------------------------------------------------------------------------
# Summaries, plots and the results page.


def _t975(df: int) -> float:
    """The two-sided 95% Student-t quantile for ``df`` degrees of freedom."""
    stats = require("scipy.stats", "confidence intervals")
    return float(stats.t.ppf(0.975, df))


def mean_ci(values: Sequence[float]) -> Tuple[float, float, int]:
    """Mean, half-width of the 95% t-interval, and count of the finite values (NaN ignored)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, 0
    if v.size == 1:
        return float(v[0]), math.nan, 1
    half = _t975(v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return float(v.mean()), half, int(v.size)


def _fmt(mean: float, half: float, digits: int) -> str:
    if not math.isfinite(mean):
        return "n/a"
    if not math.isfinite(half):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def _fmt_steps(values: Sequence[float]) -> str:
    n = len(values)
    mean, half, r = mean_ci(values)
    if r == 0:
        return f"not reached (0/{n})"
    cell = f"{mean:,.0f}" + (f" ± {half:,.0f}" if math.isfinite(half) else "")
    return cell if r == n else f"{cell} ({r}/{n} reached)"


def _groups(num_tasks: int) -> Tuple[np.ndarray, np.ndarray]:
    # High-resource = the more frequent half of the Zipf tasks, low-resource = the rarer half.
    half = num_tasks // 2
    return np.arange(half), np.arange(half, num_tasks)


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def steps_table(results: Dict[str, List[RunResult]], threshold: float) -> str:
    """Markdown: steps to ``threshold`` accuracy per task (and for all tasks), mean ± 95% CI."""
    any_runs = next(iter(results.values()))
    num_tasks = any_runs[0].test_acc.shape[1]
    header = ["sampler", *[f"task {t + 1}" for t in range(num_tasks)], "all tasks"]
    rows = []
    for sampler, runs in results.items():
        per = np.stack([steps_to_accuracy(r, threshold) for r in runs])  # [seeds, T]
        # "All tasks" is the last task to get there; a seed where one never does has no value.
        all_tasks = np.where(np.isnan(per).any(axis=1), np.nan, np.nanmax(per, axis=1, initial=0))
        rows.append(
            [
                sampler_label(sampler),
                *[_fmt_steps(per[:, t]) for t in range(num_tasks)],
                _fmt_steps(all_tasks),
            ]
        )
    return _md_table(header, rows)


def accuracy_table(results: Dict[str, List[RunResult]]) -> str:
    """Markdown: final test accuracy per task, by resource group, and mean over training."""
    any_runs = next(iter(results.values()))
    num_tasks = any_runs[0].test_acc.shape[1]
    high, low = _groups(num_tasks)
    header = [
        "sampler",
        *[f"task {t + 1}" for t in range(num_tasks)],
        f"high (1-{high[-1] + 1})",
        f"low ({low[0] + 1}-{num_tasks})",
        "all",
        "all, mean over training",
    ]
    rows = []
    for sampler, runs in results.items():
        final = np.stack([r.test_acc[-1] for r in runs])
        auc = np.stack([r.test_acc.mean() for r in runs])
        cells = [_fmt(*mean_ci(final[:, t])[:2], 3) for t in range(num_tasks)]
        cells += [_fmt(*mean_ci(final[:, g].mean(axis=1))[:2], 3) for g in (high, low)]
        cells += [_fmt(*mean_ci(final.mean(axis=1))[:2], 3), _fmt(*mean_ci(auc)[:2], 3)]
        rows.append([sampler_label(sampler), *cells])
    return _md_table(header, rows)


def probability_table(
    results: Dict[str, List[RunResult]], sizes: np.ndarray, progress: Sequence[float]
) -> str:
    """Markdown: each sampler's task probabilities (in %) at a few training progress values."""
    header = ["sampler", "progress", *[f"task {t + 1}" for t in range(sizes.size)]]
    rows = []
    for sampler, runs in results.items():
        if sampler == "remix":
            w = np.stack([r.remix_weights for r in runs if r.remix_weights is not None])
            cells = [_fmt(*mean_ci(100 * w[:, t])[:2], 1) for t in range(sizes.size)]
            rows.append([sampler_label(sampler), "learned (mean ± CI over seeds)", *cells])
            continue
        mix = build_mixture(sampler, sizes)
        for i, t in enumerate(progress if not mix.is_static else [0.0]):
            p = mix.probabilities(float(t))
            label = sampler_label(sampler) if i == 0 else ""
            rows.append(
                [label, "any" if mix.is_static else f"{t:g}", *[f"{100 * x:.1f}" for x in p]]
            )
    return _md_table(header, rows)


def ablation_tables(results: Dict[str, List[RunResult]], threshold: float) -> str:
    """Markdown: the paper's schedule table (shape x warming/decay, high/low resource)."""
    any_runs = next(iter(results.values()))
    num_tasks = any_runs[0].test_acc.shape[1]
    high, low = _groups(num_tasks)
    shapes = [("Cosine", "cosine"), ("Exponential", "exp"), ("Linear", "linear")]
    out = []
    metrics = [
        ("Final test accuracy", lambda r, g: r.test_acc[-1, g].mean()),
        (
            "Mean test accuracy over training (area under the curve)",
            lambda r, g: r.test_acc[:, g].mean(),
        ),
    ]
    for title, metric in metrics:
        rows = []
        for group_name, g in (("High-resource", high), ("Low-resource", low)):
            for i, (label, key) in enumerate(shapes):
                cells = []
                for direction in ("warm", "decay"):
                    runs = results.get(f"{key}_{direction}")
                    cells.append(
                        _fmt(*mean_ci([metric(r, g) for r in runs])[:2], 3) if runs else "-"
                    )
                rows.append([f"**{group_name}**" if i == 0 else "", label, *cells])
        out.append(
            f"{title}, mean ± 95% CI over seeds:\n\n"
            + _md_table(["", "", "Warming (1 -> 5)", "Decay (5 -> 1)"], rows)
        )
    out.append(f"Steps to {threshold:.0%} test accuracy:\n\n" + steps_table(results, threshold))
    return "\n\n".join(out)


def summary_lines(results: Dict[str, List[RunResult]], threshold: float) -> str:
    """Markdown bullets ranking the samplers on the tables' numbers (no judgement added)."""
    any_runs = next(iter(results.values()))
    num_tasks = any_runs[0].test_acc.shape[1]
    high, low = _groups(num_tasks)

    def ranking(metric: Callable[[RunResult], float]) -> str:
        rows = []
        for sampler, runs in results.items():
            mean, half, _ = mean_ci([metric(r) for r in runs])
            rows.append((mean, f"{sampler_label(sampler)} {_fmt(mean, half, 3)}"))
        return "; ".join(text for _, text in sorted(rows, key=lambda r: -r[0]))

    reached = []
    for sampler, runs in results.items():
        n_all = sum(int(not np.isnan(steps_to_accuracy(r, threshold)).any()) for r in runs)
        tasks = np.mean([np.sum(~np.isnan(steps_to_accuracy(r, threshold))) for r in runs])
        reached.append(
            f"{sampler_label(sampler)} {tasks:.1f} tasks per seed ({n_all}/{len(runs)} seeds: all)"
        )
    return "\n".join(
        [
            "- Final accuracy, mean over all tasks, best first: "
            + ranking(lambda r: float(r.test_acc[-1].mean())),
            f"- Final accuracy, low-resource tasks {low[0] + 1}-{num_tasks}, best first: "
            + ranking(lambda r: float(r.test_acc[-1, low].mean())),
            f"- Final accuracy, high-resource tasks 1-{high[-1] + 1}, best first: "
            + ranking(lambda r: float(r.test_acc[-1, high].mean())),
            "- Mean accuracy over training (all tasks), best first: "
            + ranking(lambda r: float(r.test_acc.mean())),
            f"- Tasks that reached {threshold:.0%}: " + "; ".join(reached),
        ]
    )


def plot_curves(results: Dict[str, List[RunResult]], path: str, metric: str, title: str) -> None:
    """Per-task curves of ``metric`` (``test_acc`` or ``test_loss``): seed mean, 95% CI band."""
    matplotlib = require("matplotlib", "plotting")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    any_runs = next(iter(results.values()))
    num_tasks = any_runs[0].test_acc.shape[1]
    cols = 4
    rows = math.ceil((num_tasks + 1) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.8 * rows), sharex=True, squeeze=False)
    panels = [(t, f"task {t + 1}") for t in range(num_tasks)] + [(None, "mean over tasks")]
    for ax, (t, name) in zip(axes.flat, panels):
        for sampler, runs in results.items():
            steps = np.asarray(runs[0].steps)
            vals = np.stack([getattr(r, metric) for r in runs])  # [seeds, E, T]
            v = vals[:, :, t] if t is not None else vals.mean(axis=2)
            m = v.mean(axis=0)
            (line,) = ax.plot(steps, m, label=sampler_label(sampler), lw=1.3)
            if v.shape[0] > 1:
                # The seeds' range: a t-interval over 3 seeds is too wide to read overlaid.
                lo, hi = v.min(axis=0), v.max(axis=0)
                ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.12, lw=0)
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
        if metric == "test_loss":
            ax.set_yscale("log")
        else:
            ax.set_ylim(0.3, 1.02)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    legend_ax = list(axes.flat)[len(panels)] if len(panels) < rows * cols else axes.flat[-1]
    legend_ax.legend(handles, labels, loc="center", fontsize=9, frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("step")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_remix_alpha(runs: List[RunResult], path: str) -> None:
    """ReMix weights over the DRO proxy run (mean over seeds), one line per task."""
    matplotlib = require("matplotlib", "plotting")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in runs if r.remix_alpha is not None]
    if not runs:
        return
    alpha = np.stack([r.remix_alpha for r in runs]).mean(axis=0)
    steps = np.asarray(runs[0].remix_alpha_steps)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for t in range(alpha.shape[1]):
        ax.plot(steps, alpha[:, t], label=f"task {t + 1}", lw=1.2)
    ax.set_xlabel("DRO step")
    ax.set_ylabel("alpha")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("ReMix task weights during the proxy run (mean over seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


_BEGIN = (
    "<!-- BEGIN {name} (generated by `tempsample experiment parity`; edits are overwritten) -->"
)
_END = "<!-- END {name} -->"
_TITLE = "# Sparse parity: temperature sampling vs. baselines\n"


def update_page(path: str, section: str, body: str) -> None:
    """Replace section ``section`` of the markdown page at ``path`` (create the page if needed)."""
    begin, end = _BEGIN.format(name=section), _END.format(name=section)
    block = f"{begin}\n{body.rstrip()}\n{end}\n"
    text = Path(path).read_text() if os.path.exists(path) else _TITLE
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = head + block.rstrip("\n") + tail
    else:
        # Keep "main" above "ablation" whatever order the two commands run in.
        if section == "main" and _BEGIN.format(name="ablation") in text:
            i = text.index(_BEGIN.format(name="ablation"))
            text = text[:i] + block + "\n" + text[i:]
        else:
            text = text.rstrip("\n") + "\n\n" + block
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def setup_text(config: ParityConfig, seeds: Sequence[int], with_remix: bool = True) -> str:
    """The setup paragraph of a results section: what was run and how it differs from the paper."""
    sizes = zipf_task_sizes(config.num_tasks, config.zipf_alpha, config.resolved_pool_size)
    p = sizes / sizes.sum()
    return (
        f"T = {config.num_tasks} tasks, n = {config.n_bits} bits + one-hot task id, k = {config.k} "
        f"disjoint bits per task, Zipf alpha = {config.zipf_alpha} (task 1: {100 * p[0]:.1f}% of "
        f"the pool, task {config.num_tasks}: {100 * p[-1]:.2f}%), MLP {config.depth} x "
        f"{config.hidden} ReLU, Adam lr {config.lr:g}, no weight decay, balanced test set of "
        f"{config.test_per_task:,} samples per task. **Scaled down for one CPU core:** "
        f"{config.steps:,} steps at batch {config.batch_size:,} "
        f"({config.total_samples:,} samples; the paper: 250,000 steps at batch 10,000). Training "
        f"pool: {sizes.sum():,} items (task sizes {sizes.tolist()}), drawn "
        f"{'with' if config.replacement else 'without'} replacement within each task by "
        f"`IndexSampler`, which picks the task and the item of every training sample. Test "
        f"accuracy every {config.eval_every} steps. Seeds {list(seeds)} (each seed: its own bit "
        f"subsets, pool, test set, init and sample stream; all samplers of a seed share them). "
        "Intervals are 95% Student-t intervals over seeds."
    ) + (
        f" ReMix (eta = {config.remix_eta}, c = {config.remix_smoothing}): the reference is the "
        "random-sampler run of the same seed at its best validation loss "
        f"({config.val_size:,} held-out samples at the base mixture), the DRO proxy runs "
        f"{config.steps:,} steps on base-mixture batches, and the final model trains with the "
        "averaged weights."
        if with_remix
        else ""
    )


def write_results(
    results: Dict[str, List[RunResult]],
    config: ParityConfig,
    seeds: Sequence[int],
    out_dir: str,
    section: str,
    command: str,
    wall_s: float,
    raw_path: Optional[str] = None,
) -> str:
    """Write the PNGs and this section of ``out_dir/parity.md``; returns the page path.

    ``raw_path``: also write every run's curves there as JSON.
    """
    os.makedirs(out_dir, exist_ok=True)
    page = os.path.join(out_dir, "parity.md")
    compute_s = sum(r.wall_s for runs in results.values() for r in runs)
    n_runs = sum(len(runs) for runs in results.values())
    n_cached = sum(bool(r.extra.get("from_cache")) for runs in results.values() for r in runs)
    prefix = "parity" if section == "main" else "parity_ablation"
    plot_curves(
        results,
        os.path.join(out_dir, f"{prefix}_accuracy.png"),
        "test_acc",
        "Per-task test accuracy (line: mean over seeds; band: min to max over seeds)",
    )
    plot_curves(
        results,
        os.path.join(out_dir, f"{prefix}_loss.png"),
        "test_loss",
        "Per-task test loss (BCE; line: mean over seeds; band: min to max over seeds)",
    )
    sizes = ParityProblem(config, seeds[0]).sizes
    parts = [
        "## Samplers compared" if section == "main" else "## Schedule ablation",
        "",
        f"Command. Training took {compute_s / 60:.1f} min of wall time summed over its "
        f"{n_runs} runs ({'ReMix runs include their DRO stage; ' if 'remix' in results else ''}"
        "one core, "
        "`torch.set_num_threads(1)`, on a shared 2-core machine); "
        f"the invocation that wrote this section took {wall_s / 60:.1f} min and trained "
        f"{n_runs - n_cached} of them ({n_cached} were read from its run cache, with the time "
        "they took when trained):",
        "",
        f"```\n{command}\n```",
        "",
        setup_text(config, seeds, with_remix="remix" in results),
        "",
        f"![accuracy]({prefix}_accuracy.png)",
        "",
        f"![loss]({prefix}_loss.png)",
        "",
    ]
    if section == "main":
        if "remix" in results:
            plot_remix_alpha(results["remix"], os.path.join(out_dir, "parity_remix_alpha.png"))
        parts += [
            "### Summary (generated from the runs below)",
            "",
            summary_lines(results, config.threshold),
            "",
            f"### Steps to {config.threshold:.0%} test accuracy (mean ± 95% CI over seeds; "
            "evaluated every "
            f"{config.eval_every} steps; a mean over fewer seeds says how many reached it)",
            "",
            steps_table(results, config.threshold),
            "",
            "### Final test accuracy (mean ± 95% CI over seeds)",
            "",
            accuracy_table(results),
            "",
            "### Task probabilities (%)",
            "",
            probability_table(results, sizes, [0.0, 0.5, 1.0]),
            "",
        ]
        if "remix" in results:
            parts += ["![remix weights](parity_remix_alpha.png)", ""]
    else:
        parts += [
            "### Summary (generated from the runs below)",
            "",
            summary_lines(results, config.threshold),
            "",
            ablation_tables(results, config.threshold),
            "",
        ]
    update_page(page, section, "\n".join(parts))
    if raw_path is None:
        return page
    os.makedirs(os.path.dirname(os.path.abspath(raw_path)), exist_ok=True)
    with open(raw_path, "w") as f:
        json.dump(
            {
                "config": asdict(config),
                "command": command,
                "runs": {s: [r.to_json() for r in rs] for s, rs in results.items()},
            },
            f,
        )
    return page
