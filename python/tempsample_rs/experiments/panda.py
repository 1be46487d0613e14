"""The imbalanced behaviour-cloning experiment on the MuJoCo Franka Panda (``tempsample experiment
panda``), and the engine of ``tempsample demo``.

Pipeline, end to end through the library: scripted experts record MCAP demos (many for the three
pick-and-place tasks, few for the four others) -> ``ingest mcap`` builds a store -> one BC policy
per (sampler, seed) is trained through :class:`~tempsample_rs.torch.TemperatureSampledDataset`
with the same budget (steps x batch) -> every policy is rolled out on the same evaluation seeds ->
per-task success with Wilson 95% intervals, high- / low-resource means, a Markdown page and a PNG.

Everything is cached under ``cache_dir``: demos (``demos/``, reused across runs; a larger demo
count records only the missing seeds), stores (``stores/<key>``), and each finished run
(``runs/<sampler>_seed<s>_<key>.json`` + checkpoint), so an interrupted experiment resumes and a
re-run with the same setup only rewrites the page. Runs go to a pool of worker processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import platform
import re
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from tempsample_rs._core import SAMPLER_FORMAT
from tempsample_rs.errors import InvalidArgumentError

__all__ = [
    "SAMPLERS",
    "MAIN_SAMPLERS",
    "ABLATION_SAMPLERS",
    "RELATIVE_FEATURES",
    "PandaConfig",
    "build_mixture",
    "wilson_interval",
    "ensure_demos",
    "ensure_store",
    "run_panda_experiment",
    "summarize",
    "format_table",
    "write_results",
    "add_parser",
]

#: Samplers compared, name -> description (all get the same steps x batch budget).
SAMPLERS: Dict[str, str] = {
    "random": "tau = 1: frames drawn in proportion to task size (the usual default)",
    "tau5": "fixed tau = 5",
    "uniform": "uniform over tasks (tau -> infinity)",
    "unimax": "UniMax: uniform budget, at most N epochs per task, rest to the large tasks",
    "cosine_warm": "cosine warming tau 1 -> 5 (the paper's schedule)",
    "cosine_decay": "cosine decay tau 5 -> 1",
    "linear_warm": "linear warming tau 1 -> 5",
    "linear_decay": "linear decay tau 5 -> 1",
    "exp_warm": "exponential warming tau 1 -> 5",
    "exp_decay": "exponential decay tau 5 -> 1",
    "remix": "ReMix (Hejna et al. 2024): fixed task weights learned per seed by group DRO of a "
    "binned-action proxy against a best-validation reference",
}
#: The main comparison; the other schedules are the ablation (the paper's schedule table).
MAIN_SAMPLERS: Tuple[str, ...] = (
    "random",
    "tau5",
    "uniform",
    "unimax",
    "cosine_warm",
    "cosine_decay",
    "remix",
)
ABLATION_SAMPLERS: Tuple[str, ...] = (
    "cosine_warm",
    "cosine_decay",
    "linear_warm",
    "linear_decay",
    "exp_warm",
    "exp_decay",
)
#: (a, b) pairs of OBS_LAYOUT fields whose difference a - b is an extra policy input.
RELATIVE_FEATURES: Tuple[Tuple[str, str], ...] = (
    ("cube_pos", "tcp_pos"),
    ("goal_pos", "cube_pos"),
    ("puck_pos", "tcp_pos"),
    ("goal_pos", "puck_pos"),
    ("button_pos", "tcp_pos"),
    ("handle_pos", "tcp_pos"),
    ("goal_pos", "tcp_pos"),
    ("bin_pos", "tcp_pos"),
)
_RUN_FORMAT = "tempsample_rs.experiments.panda.run/1"
#: Part of every run's cache key: bumped when training changes what a run produces, so runs of
#: older code are not reused. 2: normalisation by the dataset from ``store.stats`` (checkpoint
#: format 2) instead of inside the model with statistics of its own pass.
#: 3: per-episode outcomes, LR schedule in the policy settings, curves and held-out losses.
_TRAINING_VERSION = 3
#: Part of a ``remix`` run's key: bumped when the ReMix stages change.
_REMIX_VERSION = 1


#: Samplers trained on every seed of ``PandaConfig.seeds`` (the paired endpoints compare them);
#: the others run on ``PandaConfig.other_seeds`` when that is set.
PAIRED_SAMPLERS: Tuple[str, ...] = ("random", "tau5", "cosine_warm")
SUITES: Tuple[str, ...] = ("placing", "v1")
_PLACING_TASKS = ("pick_place_goal", "pick_place_bin", "stack_on_puck", "pick_place_side")
_V1_TASKS = (
    "pick_place_goal",
    "pick_place_bin",
    "stack_on_puck",
    "push_puck",
    "press_button",
    "open_drawer",
    "close_drawer",
)


@dataclasses.dataclass
class PandaConfig:
    """The experiment's setup (defaults: the ``placing`` suite; :func:`suite_config` gives the
    defaults of each suite).

    Attributes:
        suite: ``"placing"`` (two high-resource placing tasks, two low-resource placing tasks)
            or ``"v1"`` (three pick-and-place tasks against four short tasks at 10 demos).
        tasks: sim task names.
        low_tasks: the low-resource group (a subset of ``tasks``); the rest are high-resource.
        demos_high, demos_low: training demonstrations per high- and per low-resource task.
        disjoint_low: each training seed gets its own slice of the low-resource demos (seed s:
            demos ``s * demos_low`` to ``(s + 1) * demos_low - 1`` of the recorded pool), so seeds
            are independent replicates; otherwise every seed trains on the same demos.
        samplers: names from :data:`SAMPLERS`.
        seeds: training seeds (model init, noise, sample stream, low-resource demo slice).
        other_seeds: seeds of the samplers outside :data:`PAIRED_SAMPLERS` (``None``: ``seeds``).
        episodes: final evaluation episodes per task per seed (seeds ``eval_seed + k``).
        curve_points: fractions of training at which the policy is also evaluated, on the first
            ``curve_episodes`` (at most ``episodes``) of the same initial states.
        val_demos: held-out demos per task (seeds from ``val_seed``, never trained on) whose
            per-task BC loss is computed every ``val_every`` steps; 0 disables.
        unimax_epochs: UniMax's cap on epochs per task.
        demo_seed: first demo seed.
        steps, obs_horizon, batch_size, hidden, layers, chunk, execute, lr, lr_schedule,
            obs_noise: the policy's :class:`~tempsample_rs.policy.PolicyConfig` fields
            (``lr_schedule``: ``"constant"`` after the warm-up, as in the paper, or ``"cosine"``).
        relative: give the policy the object-minus-gripper and goal-minus-object differences of
            :data:`RELATIVE_FEATURES` as extra inputs.
        remix_steps, remix_bins, remix_eta, remix_smoothing, remix_val_fraction,
            remix_eval_every: the ``remix`` sampler's
            :class:`~tempsample_rs.experiments.panda_remix.RemixSettings` (its proxies use the
            policy's settings, with ``remix_steps`` steps each; 0: ``steps``).
    """

    suite: str = "placing"
    tasks: Tuple[str, ...] = _PLACING_TASKS
    low_tasks: Tuple[str, ...] = ("stack_on_puck", "pick_place_side")
    demos_high: int = 200
    demos_low: int = 25
    disjoint_low: bool = True
    samplers: Tuple[str, ...] = MAIN_SAMPLERS
    seeds: Tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    other_seeds: Optional[Tuple[int, ...]] = None
    episodes: int = 40
    curve_points: Tuple[float, ...] = (0.25, 0.5, 0.75)
    curve_episodes: int = 10
    val_demos: int = 10
    val_every: int = 500
    val_seed: int = 900_000
    eval_seed: int = 1_000_000
    unimax_epochs: float = 100.0
    demo_seed: int = 0
    steps: int = 4000
    # 8 observations (0.4 s), not 2: with 2, the 3 x 256 MLP confused "cube just grasped: lift"
    # with "cube lowered onto the goal: release" and placed 0% in pilot runs; a 3 x 512 MLP at
    # 8000 steps placed with 2, but at ~4x the training cost (pilot table in docs/panda.md).
    obs_horizon: int = 8
    batch_size: int = 128
    hidden: int = 256
    layers: int = 3
    chunk: int = 8
    execute: int = 4
    lr: float = 1e-3
    lr_schedule: str = "constant"
    obs_noise: float = 0.0
    relative: bool = True
    remix_steps: int = 0
    remix_bins: int = 32
    remix_eta: float = 0.2
    remix_smoothing: float = 0.05
    remix_val_fraction: float = 0.1
    remix_eval_every: int = 250

    @property
    def high_tasks(self) -> Tuple[str, ...]:
        return tuple(t for t in self.tasks if t not in self.low_tasks)

    def seeds_for(self, sampler: str) -> Tuple[int, ...]:
        """Training seeds of ``sampler``."""
        if sampler in PAIRED_SAMPLERS or self.other_seeds is None:
            return self.seeds
        return self.other_seeds

    def remix_settings(self) -> Any:
        from tempsample_rs.experiments.panda_remix import RemixSettings

        return RemixSettings(
            steps=self.remix_steps,
            bins=self.remix_bins,
            eta=self.remix_eta,
            smoothing=self.remix_smoothing,
            val_fraction=self.remix_val_fraction,
            eval_every=self.remix_eval_every,
        )

    def policy_config(self) -> Any:
        from tempsample_rs.policy import PolicyConfig
        from tempsample_rs.sim.tasks import OBS_LAYOUT

        rel = [
            [OBS_LAYOUT[a].start, OBS_LAYOUT[b].start, OBS_LAYOUT[a].stop - OBS_LAYOUT[a].start]
            for a, b in RELATIVE_FEATURES
        ]
        return PolicyConfig(
            steps=self.steps,
            obs_horizon=self.obs_horizon,
            batch_size=self.batch_size,
            hidden=self.hidden,
            layers=self.layers,
            chunk=self.chunk,
            execute=self.execute,
            lr=self.lr,
            lr_schedule=self.lr_schedule,
            obs_noise=self.obs_noise,
            relative=rel if self.relative else [],
        ).validate()

    def demo_counts(self) -> Dict[str, int]:
        """Training demos to record per task (the whole low-resource pool when disjoint)."""
        slices = max(max(self.seeds_for(s)) for s in self.samplers) + 1 if self.disjoint_low else 1
        return {
            t: (self.demos_low * slices if t in self.low_tasks else self.demos_high)
            for t in self.tasks
        }

    def validate(self) -> PandaConfig:
        from tempsample_rs.sim.tasks import get_task

        if self.suite not in SUITES:
            raise InvalidArgumentError(
                f"unknown suite {self.suite!r}; expected one of {', '.join(SUITES)}"
            )
        if not self.tasks:
            raise InvalidArgumentError("tasks must not be empty")
        for t in self.tasks:
            get_task(t)
        stray = [t for t in self.low_tasks if t not in self.tasks]
        if stray:
            raise InvalidArgumentError(
                f"low-resource tasks {', '.join(stray)} are not among the tasks "
                f"({', '.join(self.tasks)})"
            )
        if any(not 0 < p < 1 for p in self.curve_points):
            raise InvalidArgumentError(
                f"curve points are fractions of training in (0, 1), got {self.curve_points}"
            )
        if self.curve_points and self.curve_episodes < 1:
            raise InvalidArgumentError(f"curve episodes must be >= 1, got {self.curve_episodes}")
        if self.val_demos < 0 or self.val_every < 1:
            raise InvalidArgumentError("val_demos must be >= 0 and val_every >= 1")
        if any(s < 0 for s in (*self.seeds, *(self.other_seeds or ()))):
            raise InvalidArgumentError("seeds must be >= 0")
        if self.other_seeds is not None and not self.other_seeds:
            raise InvalidArgumentError("other_seeds must not be empty (None: the same as seeds)")
        for s in self.samplers:
            if s not in SAMPLERS:
                raise InvalidArgumentError(
                    f"unknown sampler {s!r}; expected some of {', '.join(SAMPLERS)}"
                )
        if not self.seeds:
            raise InvalidArgumentError("seeds must not be empty")
        if self.episodes < 1 or self.demos_high < 1 or self.demos_low < 1:
            raise InvalidArgumentError("episodes and demo counts must be >= 1")
        self.policy_config()
        if "remix" in self.samplers:
            self.remix_settings().validate()
        return self


def suite_config(suite: str) -> PandaConfig:
    """The defaults of a suite: ``placing`` (:class:`PandaConfig`'s own) or ``v1``, the earlier
    suite and protocol (its pages stay reproducible): seven tasks, 10 low-resource demos shared
    by three seeds, 20 episodes at the end only, no held-out loss, cosine-decayed LR."""
    if suite == "placing":
        return PandaConfig()
    if suite == "v1":
        return PandaConfig(
            suite="v1",
            tasks=_V1_TASKS,
            low_tasks=("push_puck", "press_button", "open_drawer", "close_drawer"),
            demos_low=10,
            disjoint_low=False,
            seeds=(0, 1, 2),
            episodes=20,
            curve_points=(),
            val_demos=0,
            lr_schedule="cosine",
        )
    raise InvalidArgumentError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)}")


def build_mixture(
    name: str,
    sizes: Sequence[int],
    budget: int,
    unimax_epochs: float,
    remix_weights: Optional[Sequence[float]] = None,
) -> Any:
    """The :class:`~tempsample_rs.TaskMixture` of a sampler over task sizes (frames);
    ``remix`` needs its learned ``remix_weights`` (task order of ``sizes``)."""
    from tempsample_rs._core import TaskMixture

    sizes = np.asarray(sizes, dtype=np.int64)
    if name == "remix":
        if remix_weights is None:
            raise InvalidArgumentError("sampler 'remix' needs learned remix_weights")
        return TaskMixture.weights(np.asarray(remix_weights, dtype=np.float64))
    if name == "random":
        return TaskMixture.proportional(sizes)
    if name == "tau5":
        return TaskMixture.temperature(sizes, 5.0)
    if name == "uniform":
        return TaskMixture.uniform(sizes)
    if name == "unimax":
        return TaskMixture.unimax(sizes, float(budget), float(unimax_epochs))
    if name == "cosine_warm":
        return TaskMixture.temperature(sizes, "cosine:1:5")
    if name == "cosine_decay":
        return TaskMixture.temperature(sizes, "cosine:5:1")
    schedules = {
        "linear_warm": "linear:1:5",
        "linear_decay": "linear:5:1",
        "exp_warm": "exponential:1:5",
        "exp_decay": "exponential:5:1",
    }
    if name in schedules:
        return TaskMixture.temperature(sizes, schedules[name])
    raise InvalidArgumentError(f"unknown sampler {name!r}; expected one of {', '.join(SAMPLERS)}")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> Tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


# -- workers --------------------------------------------------------------------------------------

_QUEUE: Any = None  # progress queue of a worker process (set by the pool initializer)


def _worker_init(queue: Any) -> None:
    global _QUEUE
    _QUEUE = queue
    import torch

    torch.set_num_threads(1)  # one process per core; threads would only fight over them


def _report(msg: Tuple[Any, ...]) -> None:
    if _QUEUE is not None:
        _QUEUE.put(msg)


def _record_job(task: str, count: int, seed: int, demo_dir: str) -> int:
    from tempsample_rs.sim.record import record_demos

    done = 0
    s = seed
    while done < count:
        # A few episodes per call: the parent's progress bar moves, the env is built rarely.
        n = min(5, count - done)
        res = record_demos({task: n}, demo_dir, seed=s, progress=False)
        s = res[-1]["seed"] + 1
        done += n
        _report(("demo", n))
    return done


def _run_job(spec: Dict[str, Any]) -> Dict[str, Any]:
    """Train one (sampler, seed) policy and evaluate it; writes and returns the run record."""
    import torch

    from tempsample_rs.mixtures import task_sizes
    from tempsample_rs.policy import ChunkedPolicy, PolicyConfig, evaluate_policy, train_policy
    from tempsample_rs.store import Store

    torch.set_num_threads(1)
    store = Store.open(spec["store"])
    config = PolicyConfig(**spec["policy"])
    sizes = task_sizes(store.episode_lengths, store.episode_tasks, "frames", store.num_tasks)
    label = f"{spec['sampler']}/s{spec['seed']}"
    remix_info, weights = (
        _remix_stage(spec, store, config) if spec["sampler"] == "remix" else ({}, None)
    )
    mixture = build_mixture(
        spec["sampler"], sizes, config.steps * config.batch_size, spec["unimax_epochs"], weights
    )
    last = [0]

    def on_log(step: int, loss: float) -> None:
        _report(("train", step - last[0], label, loss))
        last[0] = step

    # Training runs in segments (stop_at + resume continue exactly as one uninterrupted run), so
    # the held-out losses and the curve evaluations see the model at their step; what a segment
    # measured is kept in the partial file, so an interrupted run resumes without redoing it.
    partial: Dict[str, Any] = {"val": {}, "curve": {}, "train_seconds": 0.0}
    if os.path.exists(spec["partial"]):
        with open(spec["partial"]) as f:
            partial = json.load(f)
    heldout = None
    if spec["val_store"]:
        from tempsample_rs.experiments.panda_heldout import HeldOutSet
        from tempsample_rs.policy import normalization_stats

        heldout = HeldOutSet(
            Store.open(spec["val_store"]), spec["tasks"], config, normalization_stats(store)
        )
    every = spec["val_every"] if heldout else config.steps
    points = sorted({*range(every, config.steps, every), *spec["curve_steps"], config.steps})
    result = None
    for end in points:
        result = train_policy(
            store,
            mixture,
            config,
            seed=spec["seed"],
            checkpoint=spec["checkpoint"],
            resume=True,  # continues from the last segment (or an interrupted run)
            stop_at=end,
            progress=False,
            log_every=50,
            on_log=on_log,
            extra={"sampler": spec["sampler"]},
        )
        if result.step != end:
            continue  # the checkpoint is past this point (interrupted after it): not measurable
        partial["train_seconds"] += result.seconds
        if heldout is not None and (end % every == 0 or end == config.steps):
            partial["val"].setdefault(str(end), heldout.losses(result.model, store.task_names))
        if end in spec["curve_steps"] and str(end) not in partial["curve"]:
            policy = ChunkedPolicy(result.model, store.task_names, execute=config.execute)
            partial["curve"][str(end)] = evaluate_policy(
                policy,
                spec["tasks"],
                spec["curve_episodes"],
                spec["eval_seed"],
                progress=lambda task, rate: _report(("eval", spec["curve_episodes"], label, task)),
            )
        _write_json(spec["partial"], partial)
    assert result is not None
    t0 = time.perf_counter()
    per_task = evaluate_policy(
        spec["checkpoint"],
        spec["tasks"],
        spec["episodes"],
        spec["eval_seed"],
        progress=lambda task, rate: _report(("eval", spec["episodes"], label, task)),
    )
    record = {
        "format": _RUN_FORMAT,
        "sampler": spec["sampler"],
        "seed": spec["seed"],
        "key": spec["key"],
        "store": os.path.basename(spec["store"]),
        "per_task": per_task,
        "train_seconds": partial["train_seconds"],
        "eval_seconds": time.perf_counter() - t0,
        "final_loss": result.losses[-1] if result.losses else None,
        "losses": result.losses,
        "mixture": mixture.describe(),
        "curve": {
            "steps": [int(k) for k in sorted(partial["curve"], key=int)],
            "per_task": [partial["curve"][k] for k in sorted(partial["curve"], key=int)],
        },
        "val_loss": {
            "steps": [int(k) for k in sorted(partial["val"], key=int)],
            "tasks": {
                t: [partial["val"][k][t] for k in sorted(partial["val"], key=int)]
                for t in spec["tasks"]
            },
            "frames": heldout.frames if heldout is not None else {},
        },
    }
    if remix_info:
        record["remix"] = remix_info
    _write_json(spec["record"], record)
    if os.path.exists(spec["partial"]):
        os.remove(spec["partial"])
    return record


def _write_json(path: str, doc: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f)
    os.replace(tmp, path)


def _remix_stage(
    spec: Mapping[str, Any], store: Any, config: Any
) -> Tuple[Dict[str, Any], np.ndarray]:
    """ReMix stages 1-2 for a ``remix`` run (weights file cached beside the run)."""
    from tempsample_rs.experiments import panda_remix
    from tempsample_rs.experiments.remix import load_remix_weights

    path = spec["remix_weights"]
    if not os.path.exists(path):
        _report(("remix", spec["seed"]))
        panda_remix.learn_remix_weights(
            store,
            config,
            panda_remix.RemixSettings(**spec["remix"]),
            spec["seed"],
            path,
        )
    with open(path) as f:
        doc = json.load(f)
    weights = load_remix_weights(path, store.task_names)
    info = {
        "weights_file": os.path.basename(path),
        "weights": {n: float(w) for n, w in zip(store.task_names, weights)},
        "base_alpha": dict(zip(store.task_names, doc["base_alpha"])),
        "reference_best_step": doc["reference_best_step"],
        "reference_best_val_loss": doc["reference_best_val_loss"],
        "reference_seconds": doc["reference_seconds"],
        "dro_seconds": doc["dro_seconds"],
    }
    return info, weights


class _Pool:
    """A process pool with a progress queue, or in-process execution for ``workers <= 1``."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.executor: Any = None
        self.queue: Any = None
        if workers > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # fork: the children inherit torch and mujoco already imported (an import of torch
            # alone takes 10+ s on a busy 2-core machine); nothing here has started threads yet.
            method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            ctx = mp.get_context(method)
            self.queue = ctx.Queue()
            self.executor = ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_worker_init, initargs=(self.queue,)
            )

    def map(
        self, fn: Callable, jobs: Sequence[Tuple[Any, ...]], on_msg: Callable, on_done: Callable
    ) -> List[Any]:
        global _QUEUE
        if self.executor is None:
            results = []
            _QUEUE = _Inline(on_msg)
            try:
                for job in jobs:
                    results.append(fn(*job))
                    on_done(results[-1])
            finally:
                _QUEUE = None
            return results
        import queue as _queue

        futures = [self.executor.submit(fn, *job) for job in jobs]
        pending = set(futures)
        while pending:
            try:
                on_msg(self.queue.get(timeout=0.2))
            except _queue.Empty:
                pass
            for fut in [f for f in pending if f.done()]:
                pending.discard(fut)
                on_done(fut.result())  # re-raises a worker's exception here
        while True:
            try:
                on_msg(self.queue.get_nowait())
            except _queue.Empty:
                break
        return [f.result() for f in futures]

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(cancel_futures=True)


class _Inline:
    def __init__(self, fn: Callable) -> None:
        self.put = fn


# -- data -----------------------------------------------------------------------------------------

_DEMO_NAME = re.compile(r"^(?P<task>[a-z_]+)_seed(?P<seed>\d+)\.mcap$")


def _existing_demos(demo_dir: Path, task: str, first_seed: int) -> List[Tuple[int, Path]]:
    found = []
    for p in demo_dir.glob(f"{task}_seed*.mcap"):
        m = _DEMO_NAME.match(p.name)
        if m and m.group("task") == task and int(m.group("seed")) >= first_seed:
            found.append((int(m.group("seed")), p))
    return sorted(found)


def ensure_demos(
    demo_dir: os.PathLike | str,
    counts: Mapping[str, int],
    first_seed: int = 0,
    pool: Optional[_Pool] = None,
    progress: bool = True,
    record: bool = True,
) -> List[str]:
    """The first ``counts[task]`` demo files of each task in ``demo_dir``, recording missing ones.

    Files are ``<task>_seed<seed>.mcap`` as ``record_demos`` writes them; the cache is reused
    across experiments (a larger count records only the seeds after the last one present).
    """
    from tqdm.auto import tqdm

    demo_dir = Path(demo_dir)
    demo_dir.mkdir(parents=True, exist_ok=True)
    jobs = []
    for task, n in counts.items():
        have = _existing_demos(demo_dir, task, first_seed)
        if len(have) < n:
            start = have[-1][0] + 1 if have else first_seed
            jobs.append((task, n - len(have), start, str(demo_dir)))
    if jobs and not record:
        missing = ", ".join(f"{j[1]} {j[0]}" for j in jobs)
        raise InvalidArgumentError(f"{demo_dir} lacks demos ({missing} missing)")
    if jobs:
        # Long tasks first so two workers finish together.
        jobs.sort(key=lambda j: -j[1])
        bar = tqdm(
            total=sum(j[1] for j in jobs), desc="recording demos", unit="ep", disable=not progress
        )
        (pool or _Pool(1)).map(
            _record_job, jobs, on_msg=lambda m: bar.update(m[1]), on_done=lambda r: None
        )
        bar.close()
    files: List[str] = []
    for task, n in counts.items():
        have = _existing_demos(demo_dir, task, first_seed)[:n]
        if len(have) < n:
            raise RuntimeError(f"only {len(have)} of {n} {task} demos in {demo_dir}")
        files += [str(p) for _, p in have]
    return sorted(files)


def ensure_store(files: Sequence[str], stores_dir: os.PathLike | str, progress: bool = True) -> str:
    """A store ingested (``ingest mcap``, default mapping) from ``files``, cached by file list.

    A cached store without statistics (ingested before the writer computed them) is ingested
    again: training normalises with ``store.stats``.
    """
    from tempsample_rs.ingest.mcap import ingest_mcap
    from tempsample_rs.store import Store

    key = _digest([(os.path.basename(f), os.path.getsize(f)) for f in sorted(files)])
    path = Path(stores_dir) / key
    fresh = (path / "manifest.json").exists() and Store.open(path).has_stats
    if not fresh:
        summary = ingest_mcap(sorted(files), path, overwrite=True, strict=True, progress=progress)
        if progress:
            print(summary.format().splitlines()[0], file=sys.stderr)
    return str(path)


def seed_demo_files(files: Sequence[str], config: PandaConfig, seed: int) -> List[str]:
    """The training demos of one seed: every high-resource demo, and the seed's own slice of
    each low-resource task's pool (``disjoint_low``) or its first ``demos_low`` demos."""
    by_task: Dict[str, List[str]] = {}
    for f in sorted(files):
        m = _DEMO_NAME.match(os.path.basename(f))
        if m:
            by_task.setdefault(m.group("task"), []).append(f)
    out: List[str] = []
    for task in config.tasks:
        have = by_task.get(task, [])
        if task not in config.low_tasks:
            out += have[: config.demos_high]
            continue
        first = seed * config.demos_low if config.disjoint_low else 0
        part = have[first : first + config.demos_low]
        if len(part) < config.demos_low:
            raise InvalidArgumentError(
                f"seed {seed} needs {task} demos {first}..{first + config.demos_low - 1} of the "
                f"pool, which has {len(have)}"
            )
        out += part
    return sorted(out)


# -- the experiment -------------------------------------------------------------------------------


def run_panda_experiment(
    config: PandaConfig,
    cache_dir: os.PathLike | str = "runs/panda",
    *,
    workers: int = 2,
    progress: bool = True,
    log: Optional[Callable[[str], None]] = None,
    report_only: bool = False,
) -> Dict[str, Any]:
    """Record (or reuse) demos, ingest, train and evaluate every (sampler, seed) of ``config``.

    ``report_only``: use finished runs only (no recording, training or evaluation); raises
    InvalidArgumentError naming the runs that are not in the cache.

    Returns ``{"config", "store", "data": {task: {"demos", "frames"}}, "runs": [run records],
    "cached": number of runs reused, "seconds"}``.
    """
    from tqdm.auto import tqdm

    import tempsample_rs.sim  # noqa: F401  (imported before forking the workers)
    import tempsample_rs.torch  # noqa: F401
    from tempsample_rs.store import Store

    config.validate()
    t0 = time.perf_counter()
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cache = Path(cache_dir)
    pool = _Pool(workers)
    try:
        counts = config.demo_counts()
        have = sum(
            min(n, len(_existing_demos(cache / "demos", t, config.demo_seed)))
            for t, n in counts.items()
        )
        files = ensure_demos(
            cache / "demos", counts, config.demo_seed, pool, progress, record=not report_only
        )
        recorded = len(files) - have
        val_store_path = None
        if config.val_demos:
            val_counts = {t: config.val_demos for t in config.tasks}
            have_val = sum(
                min(n, len(_existing_demos(cache / "demos-val", t, config.val_seed)))
                for t, n in val_counts.items()
            )
            val_files = ensure_demos(
                cache / "demos-val",
                val_counts,
                config.val_seed,
                pool,
                progress,
                record=not report_only,
            )
            recorded += len(val_files) - have_val
            val_store_path = ensure_store(val_files, cache / "stores", progress)
        stores = {}
        data: Dict[int, Dict[str, Dict[str, int]]] = {}
        all_seeds = sorted({d for s in config.samplers for d in config.seeds_for(s)})
        for seed in all_seeds if config.disjoint_low else all_seeds[:1]:
            path = ensure_store(seed_demo_files(files, config, seed), cache / "stores", progress)
            store = Store.open(path)
            stores[seed] = path
            data[seed] = {}
            for t, name in enumerate(store.task_names):
                mask = store.episode_tasks == t
                data[seed][name] = {
                    "demos": int(mask.sum()),
                    "frames": int(store.episode_lengths[mask].sum()),
                }
        if not config.disjoint_low:
            stores = {d: stores[all_seeds[0]] for d in all_seeds}
            data = {d: data[all_seeds[0]] for d in all_seeds}
        log(
            f"{len(set(stores.values()))} training store(s), {store.num_frames} frames in the last "
            f"({time.perf_counter() - t0:.0f} s)"
        )
        policy = dataclasses.asdict(config.policy_config())
        remix = dataclasses.asdict(config.remix_settings())
        curve_steps = sorted({max(1, int(round(p * config.steps))) for p in config.curve_points})
        # The curve points use the first of the final evaluation's initial states.
        curve_episodes = min(config.curve_episodes, config.episodes)
        run_dir = cache / "runs"
        run_dir.mkdir(parents=True, exist_ok=True)
        records: List[Dict[str, Any]] = []
        jobs = []
        for sampler in config.samplers:
            for seed in config.seeds_for(sampler):
                store_path = stores[seed]
                keyed = {
                    "store": os.path.basename(store_path),
                    "sampler": sampler,
                    "seed": seed,
                    "policy": policy,
                    "unimax_epochs": config.unimax_epochs if sampler == "unimax" else None,
                    "tasks": list(config.tasks),
                    "episodes": config.episodes,
                    "eval_seed": config.eval_seed,
                    "training": _TRAINING_VERSION,
                    # A new sample stream gives other runs: never reuse one across it.
                    "sampler_format": SAMPLER_FORMAT,
                }
                if curve_steps:
                    keyed["curve"] = {"steps": curve_steps, "episodes": curve_episodes}
                if val_store_path:
                    keyed["val"] = {
                        "store": os.path.basename(val_store_path),
                        "every": config.val_every,
                    }
                if sampler == "remix":
                    keyed["remix"] = {"settings": remix, "version": _REMIX_VERSION}
                key = _digest(keyed)
                stem = run_dir / f"{sampler}_seed{seed}_{key}"
                spec = {
                    "store": store_path,
                    "sampler": sampler,
                    "seed": seed,
                    "policy": policy,
                    "unimax_epochs": config.unimax_epochs,
                    "tasks": list(config.tasks),
                    "episodes": config.episodes,
                    "eval_seed": config.eval_seed,
                    "curve_steps": curve_steps,
                    "curve_episodes": curve_episodes,
                    "val_store": val_store_path,
                    "val_every": config.val_every,
                    "key": key,
                    "checkpoint": str(stem) + ".pt",
                    "record": str(stem) + ".json",
                    "partial": str(stem) + ".partial.json",
                    "remix": remix,
                    "remix_weights": str(run_dir / "remix_weights" / f"seed{seed}_{key}.json"),
                }
                if os.path.exists(spec["record"]):
                    with open(spec["record"]) as f:
                        records.append(json.load(f))
                else:
                    jobs.append((spec,))
        cached = len(records)
        if jobs and report_only:
            names = ", ".join(f"{j[0]['sampler']}/seed {j[0]['seed']}" for j in jobs)
            raise InvalidArgumentError(f"--report-only: no finished run in {run_dir} for {names}")
        if cached:
            log(f"reusing {cached} finished run(s) from {run_dir}")
        if jobs:
            n_train = len(jobs) * config.steps
            n_eval = (
                len(jobs)
                * len(config.tasks)
                * (config.episodes + len(curve_steps) * curve_episodes)
            )
            tbar = tqdm(total=n_train, desc="training", unit="step", disable=not progress)
            ebar = tqdm(total=n_eval, desc="evaluating", unit="ep", disable=not progress)

            def on_msg(msg: Tuple[Any, ...]) -> None:
                if msg[0] == "train":
                    tbar.update(msg[1])
                    tbar.set_postfix(run=msg[2], loss=f"{msg[3]:.3f}")
                elif msg[0] == "remix":
                    tbar.set_postfix(run=f"remix/s{msg[1]}", stage="reference + DRO")
                elif msg[0] == "eval":
                    ebar.update(msg[1])
                    ebar.set_postfix(run=msg[2], task=msg[3])

            def on_done(rec: Dict[str, Any]) -> None:
                rates = [v["rate"] for v in rec["per_task"].values()]
                tbar.clear()
                log(
                    f"finished {rec['sampler']} seed {rec['seed']}: mean success "
                    f"{np.mean(rates):.0%} (train {rec['train_seconds']:.0f} s, eval "
                    f"{rec['eval_seconds']:.0f} s; {time.perf_counter() - t0:.0f} s elapsed)"
                )

            records += pool.map(_run_job, jobs, on_msg, on_done)
            tbar.close()
            ebar.close()
    finally:
        pool.close()
    order = {
        (s, d): i
        for i, (s, d) in enumerate((s, d) for s in config.samplers for d in config.seeds_for(s))
    }
    records.sort(key=lambda r: order[(r["sampler"], r["seed"])])
    # The wall time of the invocation that trained runs is kept beside them, so a page rewritten
    # later from the cache still reports what the experiment cost.
    wall_file = run_dir / f"wall_{_digest(sorted(r['key'] for r in records))}.json"
    if jobs:
        trained = {"seconds": time.perf_counter() - t0, "trained": len(jobs), "workers": workers}
        wall_file.write_text(json.dumps(trained))
    first = json.loads(wall_file.read_text()) if wall_file.exists() else None
    return {
        "config": dataclasses.asdict(config),
        "store": stores[all_seeds[0]],
        "stores": {str(k): v for k, v in stores.items()},
        "val_store": val_store_path,
        "data": data[all_seeds[0]],
        "data_per_seed": {str(k): v for k, v in data.items()},
        "runs": records,
        "cached": cached,
        "seconds": time.perf_counter() - t0,
        "training_invocation": first,
        "demos_recorded": recorded,
    }


# -- reporting ------------------------------------------------------------------------------------


def summarize(results: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """Per sampler: pooled successes per task and per group, with Wilson intervals.

    ``{sampler: {"tasks": {task: (successes, n, lo, hi)}, "high": (...), "low": (...),
    "all": (...), "seed_means": {"high": [..], "low": [..], "all": [..]}}}``; a group's rate is
    the mean of its tasks' rates (equal weight per task), its interval the Wilson interval of
    the pooled counts (every task has the same number of episodes).
    """
    tasks = list(results["config"]["tasks"])
    low_tasks = set(results["config"]["low_tasks"])
    groups = {
        "high": [t for t in tasks if t not in low_tasks],
        "low": [t for t in tasks if t in low_tasks],
        "all": tasks,
    }
    out: Dict[str, Dict[str, Any]] = {}
    for sampler in results["config"]["samplers"]:
        runs = [r for r in results["runs"] if r["sampler"] == sampler]
        if not runs:
            continue
        entry: Dict[str, Any] = {"tasks": {}, "seed_means": {g: [] for g in groups}}
        for t in tasks:
            s = sum(r["per_task"][t]["successes"] for r in runs)
            n = sum(r["per_task"][t]["episodes"] for r in runs)
            entry["tasks"][t] = (s, n, *wilson_interval(s, n))
        for g, members in groups.items():
            if not members:
                entry[g] = None
                continue
            s = sum(entry["tasks"][t][0] for t in members)
            n = sum(entry["tasks"][t][1] for t in members)
            entry[g] = (s, n, *wilson_interval(s, n))
            for r in runs:
                entry["seed_means"][g].append(
                    float(np.mean([r["per_task"][t]["rate"] for t in members]))
                )
        out[sampler] = entry
    return out


def _pct(cell: Optional[Tuple[int, int, float, float]], ci: bool = True) -> str:
    if cell is None:
        return "-"
    s, n, lo, hi = cell
    text = f"{100 * s / n:.0f}"
    return f"{text} [{100 * lo:.0f}, {100 * hi:.0f}]" if ci else text


def format_table(results: Mapping[str, Any], ci: bool = True, markdown: bool = True) -> str:
    """The per-task success table (percent; ``[lo, hi]`` Wilson 95% intervals)."""
    summary = summarize(results)
    tasks = list(results["config"]["tasks"])
    head = ["sampler", *tasks, "high mean", "low mean", "all"]
    rows = []
    for sampler, e in summary.items():
        rows.append(
            [sampler]
            + [_pct(e["tasks"][t], ci) for t in tasks]
            + [_pct(e["high"], ci), _pct(e["low"], ci), _pct(e["all"], ci)]
        )
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    table = [head] + rows
    widths = [max(len(r[c]) for r in table) for c in range(len(head))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _plot(results: Mapping[str, Any], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = summarize(results)
    tasks = list(results["config"]["tasks"])
    samplers = list(summary)
    fig, (ax1, ax2) = plt.subplots(
        1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [3, 1.2]}, constrained_layout=True
    )
    width = 0.8 / max(1, len(samplers))
    cmap = plt.get_cmap("tab10")
    for i, s in enumerate(samplers):
        e = summary[s]
        x = np.arange(len(tasks)) + (i - (len(samplers) - 1) / 2) * width
        rate = np.array([e["tasks"][t][0] / e["tasks"][t][1] for t in tasks])
        # Clipped at 0: at a rate of 0 or 1 the interval's end equals it up to rounding.
        lo = np.maximum(0.0, rate - np.array([e["tasks"][t][2] for t in tasks]))
        hi = np.maximum(0.0, np.array([e["tasks"][t][3] for t in tasks]) - rate)
        ax1.bar(x, 100 * rate, width, yerr=100 * np.stack([lo, hi]), label=s, color=cmap(i),
                capsize=2, error_kw={"lw": 0.8})  # fmt: skip
    ax1.set_xticks(np.arange(len(tasks)), tasks, rotation=20, ha="right")
    ax1.set_ylabel("success (%)")
    ax1.set_ylim(0, 105)
    ax1.set_title("per task (Wilson 95% intervals, pooled over seeds)")
    ax1.legend(fontsize=8, ncol=3)
    groups = [g for g in ("high", "low") if summary[samplers[0]][g] is not None]
    for i, s in enumerate(samplers):
        e = summary[s]
        x = np.arange(len(groups)) + (i - (len(samplers) - 1) / 2) * width
        rate = np.array([e[g][0] / e[g][1] for g in groups])
        err = np.stack([rate - [e[g][2] for g in groups], [e[g][3] for g in groups] - rate])
        err = np.maximum(0.0, err)
        ax2.bar(x, 100 * rate, width, yerr=100 * err, color=cmap(i), capsize=2,
                error_kw={"lw": 0.8})  # fmt: skip
    ax2.set_xticks(np.arange(len(groups)), [f"{g}-resource" for g in groups])
    ax2.set_ylim(0, 105)
    ax2.set_title("group means")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _environment() -> str:
    import mujoco
    import torch

    return (
        f"{platform.machine()}, {os.cpu_count()} CPU cores (shared with other jobs), Python "
        f"{platform.python_version()}, torch {torch.__version__} (CPU, 1 thread per process), "
        f"mujoco {mujoco.__version__}"
    )


def write_results(
    results: Mapping[str, Any],
    out_dir: os.PathLike | str,
    command: str,
    wall_seconds: float,
    name: str = "panda",
    title: str = "Imbalanced behaviour cloning on the MuJoCo Franka Panda",
    note: Optional[str] = None,
) -> str:
    """Write ``<out_dir>/<name>.md`` and ``<out_dir>/<name>.png``; returns the page path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png = out / f"{name}.png"
    _plot(results, str(png))
    cfg = results["config"]
    summary = summarize(results)
    total_frames = sum(d["frames"] for d in results["data"].values())
    lines = [f"# {title}", ""]
    if note:
        lines += [note, ""]
    lines += [
        "Generated by:",
        "",
        "```",
        command,
        "```",
        "",
        f"Wall time: {wall_seconds / 60:.1f} min ({len(results['runs'])} runs, "
        f"{results['cached']} reused from the cache{_first_wall(results)}; "
        f"{results.get('demos_recorded', 0)} of "
        f"{sum(d['demos'] for d in results['data'].values())} demos recorded by this "
        "invocation, the rest reused). "
        f"Machine: {_environment()}.",
        "",
        "## Setup",
        "",
        "Scripted-expert demos recorded as MCAP (`tempsample sim record`), ingested with "
        "`tempsample ingest mcap` into a store, one multi-task BC policy per (sampler, seed) "
        "trained through `TemperatureSampledDataset`, evaluated on the same initial states "
        f"(episode k of every task starts from seed {cfg['eval_seed']} + k) for every policy.",
        "",
        "| task | group | demos | frames | share of frames |",
        "|---|---|---|---|---|",
    ]
    for t in cfg["tasks"]:
        d = results["data"].get(t, {"demos": 0, "frames": 0})
        group = "low" if t in cfg["low_tasks"] else "high"
        lines.append(
            f"| {t} | {group} | {d['demos']} | {d['frames']} | "
            f"{100 * d['frames'] / total_frames:.1f}% |"
        )
    budget = cfg["steps"] * cfg["batch_size"]
    lines += [
        "",
        f"Policy: MLP {cfg['layers']} x {cfg['hidden']} (LayerNorm, GELU) on the last "
        f"{cfg['obs_horizon']} observations (38-D state"
        + (", plus object-minus-gripper / goal-minus-object differences" if cfg["relative"] else "")
        + f", normalised) + task one-hot -> {cfg['chunk']} actions; L1 "
        f"loss masked by `action_is_pad`; AdamW lr {cfg['lr']:g} ("
        + ("warm-up, cosine to 10%" if cfg["lr_schedule"] == "cosine" else "constant after warm-up")
        + f"); "
        f"{cfg['steps']} steps x batch {cfg['batch_size']} = {budget} samples for every sampler; "
        f"executes {cfg['execute']} actions per chunk, then re-plans. Seeds "
        f"{', '.join(map(str, cfg['seeds']))}; {cfg['episodes']} evaluation episodes per task "
        "per seed.",
        "",
        "Samplers (expected share of all training samples that go to the low-resource tasks):",
        "",
    ]
    low = list(cfg["low_tasks"])
    for s in cfg["samplers"]:
        share = _low_share(results, s) if low else None
        desc = SAMPLERS[s] + (f", N = {cfg['unimax_epochs']:g}" if s == "unimax" else "")
        lines.append(
            f"- `{s}`: {desc}"
            + (
                f"; low-resource share {100 * share:.1f}%"
                + (" (mean of the learned weights over seeds)" if s == "remix" else "")
                if share is not None
                else ""
            )
        )
    lines += _remix_section(results)
    lines += [
        "",
        "## Results",
        "",
        "Success rate (%) per task, pooled over seeds, with Wilson 95% intervals `[lo, hi]`; "
        "group means weight each task equally. The intervals count evaluation episodes as "
        "independent trials: they cover rollout noise, not the spread between training seeds, "
        "which the `seed spread` column (std of the per-seed means of all tasks, points) and "
        "the per-seed table show.",
        "",
        _with_seed_spread(format_table(results), summary),
        "",
        f"![success per task and group]({png.name})",
        "",
        "Per seed (group means, %; training time and final training loss):",
        "",
        "| sampler | seed | high | low | all | train s | eval s | final loss |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results["runs"]:
        rates = {t: r["per_task"][t]["rate"] for t in cfg["tasks"]}
        hi = [rates[t] for t in cfg["tasks"] if t not in cfg["low_tasks"]]
        lo = [rates[t] for t in cfg["tasks"] if t in cfg["low_tasks"]]

        def m(v: List[float]) -> str:
            return f"{100 * np.mean(v):.0f}" if v else "-"

        loss = f"{r['final_loss']:.4f}" if r.get("final_loss") is not None else "-"
        lines.append(
            f"| {r['sampler']} | {r['seed']} | {m(hi)} | {m(lo)} | {m(list(rates.values()))} | "
            f"{r['train_seconds']:.0f} | {r['eval_seconds']:.0f} | {loss} |"
        )
    lines += ["", "## What the numbers say", ""] + _observations(summary) + [""]
    page = out / f"{name}.md"
    page.write_text("\n".join(lines))
    return str(page)


def _remix_section(results: Mapping[str, Any]) -> List[str]:
    """The learned ReMix weights per seed (and the base mixture they started from)."""
    cfg = results["config"]
    runs = [r for r in results["runs"] if r["sampler"] == "remix" and "remix" in r]
    if not runs:
        return []
    tasks = list(cfg["tasks"])
    low = list(cfg["low_tasks"])

    def row(label: str, w: Mapping[str, float], tail: str) -> str:
        cells = " | ".join(f"{100 * w[t]:.1f}" for t in tasks)
        return f"| {label} | {cells} | {100 * sum(w[t] for t in low):.1f} | {tail} |"

    lines = [
        "",
        "### ReMix",
        "",
        "Per seed, as `tempsample remix panda` does it (`tempsample_rs.experiments.panda_remix`): "
        f"{100 * cfg['remix_val_fraction']:g}% of each task's episodes held out; a reference proxy "
        "trained on the rest with the proportional mixture, kept at its best validation loss "
        f"(checked every {cfg['remix_eval_every']} steps); a fresh proxy trained by group DRO "
        f"against it (eta {cfg['remix_eta']:g}, smoothing {cfg['remix_smoothing']:g}); the "
        "running mean of its weights is used as fixed task weights (`TaskMixture.weights`) for "
        "the ordinary L1 BC policy, trained and evaluated like every other sampler. Proxies: the "
        f"policy's trunk with a categorical head, {cfg['remix_bins']} bins per action dimension "
        "over the min-max range of each action dimension, NLL summed over dimensions and "
        f"averaged over the unpadded chunk steps; {cfg['remix_steps'] or cfg['steps']} steps x "
        f"batch {cfg['batch_size']} each for the reference and the DRO run.",
        "",
        "Learned weights (% of samples per task):",
        "",
        "| seed | " + " | ".join(tasks) + " | low-resource share | reference best step "
        "(val NLL) | reference s | DRO s |",
        "|" + "---|" * (len(tasks) + 5),
    ]
    lines.append(
        row(
            f"base (proportional over seed {runs[0]['seed']}'s training split)",
            runs[0]["remix"]["base_alpha"],
            "- | - | -",
        )
    )
    for r in runs:
        x = r["remix"]
        tail = (
            f"{x['reference_best_step']} ({x['reference_best_val_loss']:.3f}) | "
            f"{x['reference_seconds']:.0f} | {x['dro_seconds']:.0f}"
        )
        lines.append(row(str(r["seed"]), x["weights"], tail))
    if len(runs) > 1:
        mean = {t: float(np.mean([r["remix"]["weights"][t] for r in runs])) for t in tasks}
        lines.append(row("mean", mean, "- | - | -"))
    lines.append("")
    lines.append(
        "The reference and DRO seconds come on top of the `remix` runs' training time in the "
        "per-seed table below."
    )
    return lines


def _first_wall(results: Mapping[str, Any]) -> str:
    first = results.get("training_invocation")
    if not results.get("cached") or not first:
        return ""
    return (
        f"; the invocation that trained the last {first['trained']} of them took "
        f"{first['seconds'] / 60:.1f} min on {first['workers']} worker processes"
    )


def _low_share(results: Mapping[str, Any], sampler: str) -> float:
    from tempsample_rs.store import Store

    cfg = results["config"]
    if sampler == "remix":
        runs = [r for r in results["runs"] if r["sampler"] == "remix" and "remix" in r]
        if not runs:
            return float("nan")
        return float(
            np.mean(
                [
                    sum(w for t, w in r["remix"]["weights"].items() if t in cfg["low_tasks"])
                    for r in runs
                ]
            )
        )
    store = Store.open(results["store"])
    sizes = np.array(
        [int(store.episode_lengths[store.episode_tasks == t].sum()) for t in range(store.num_tasks)]
    )
    mix = build_mixture(sampler, sizes, cfg["steps"] * cfg["batch_size"], cfg["unimax_epochs"])
    grid = (np.arange(1000) + 0.5) / 1000
    probs = np.mean([mix.probabilities(float(t)) for t in grid], axis=0)
    low = [i for i, n in enumerate(store.task_names) if n in cfg["low_tasks"]]
    return float(probs[low].sum())


def _with_seed_spread(table: str, summary: Mapping[str, Any]) -> str:
    lines = table.splitlines()
    lines[0] += " seed spread |"
    lines[1] += "---|"
    for i, e in enumerate(summary.values()):
        lines[2 + i] += f" {100 * float(np.std(e['seed_means']['all'])):.0f} |"
    return "\n".join(lines)


def _seed_range(values: Sequence[float]) -> str:
    if len(values) < 2:
        return ""
    lo, hi = f"{100 * min(values):.0f}", f"{100 * max(values):.0f}"
    return f" (seeds {lo})" if lo == hi else f" (seeds {lo}-{hi})"


def _observations(summary: Mapping[str, Any]) -> List[str]:
    """Generated, not hand-written: rankings and which differences the intervals resolve."""
    out: List[str] = []
    for g in ("low", "high", "all"):
        cells = {s: e[g] for s, e in summary.items() if e[g] is not None}
        if not cells:
            continue
        ranked = sorted(cells, key=lambda s: -cells[s][0] / cells[s][1])
        best = ranked[0]
        b = cells[best]
        overlapping = [s for s in ranked[1:] if cells[s][3] >= b[2]]
        seeds = {s: summary[s]["seed_means"][g] for s in ranked}

        text = ", ".join(
            f"`{s}` {100 * cells[s][0] / cells[s][1]:.0f}%{_seed_range(seeds[s])}" for s in ranked
        )
        label = "overall mean" if g == "all" else f"{g}-resource mean"
        line = f"- {label}, best to worst: {text}. The best (`{best}`) is " + (
            "not separated from " + ", ".join(f"`{s}`" for s in overlapping)
            + " by the 95% rollout intervals"
            if overlapping
            else "ahead of every other sampler beyond the 95% rollout intervals"
        )  # fmt: skip
        if len(seeds[best]) > 1:
            # The intervals ignore training-seed variation; say whether the seeds agree too.
            beaten = [s for s in ranked[1:] if min(seeds[best]) > max(seeds[s])]
            line += (
                ("; and" if not overlapping else "; but")
                + " every training seed of it beats every seed of the others."
                if len(beaten) == len(ranked) - 1
                else ("; but" if not overlapping else "; and")
                + " its worst training seed does not beat the best seed of "
                + ", ".join(f"`{s}`" for s in ranked[1:] if s not in beaten)
                + "."
            )
        else:
            line += "."
        out.append(line)
    if "random" in summary and "cosine_warm" in summary:
        r, c = summary["random"], summary["cosine_warm"]
        for g in ("low", "high"):
            if r[g] is None:
                continue
            d = 100 * (c[g][0] / c[g][1] - r[g][0] / r[g][1])
            out.append(
                f"- cosine warming vs random, {g}-resource: {d:+.0f} points "
                f"({_pct(c[g])} vs {_pct(r[g])})."
            )
    return out


# -- CLI ------------------------------------------------------------------------------------------


def _names(text: str) -> Tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _ints(flag: str) -> Callable[[str], Tuple[int, ...]]:
    def parse(text: str) -> Tuple[int, ...]:
        try:
            return tuple(int(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{flag} takes comma-separated integers, got {text!r}"
            ) from None

    return parse


def _floats(text: str) -> Tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


#: PandaConfig field -> (flag type, help). Every flag defaults to None: unset flags take the
#: suite's value (``--suite``), so one parser serves every suite and ``tempsample demo``.
_FLAGS: Dict[str, Tuple[Callable[[str], Any], str]] = {
    "tasks": (_names, "comma-separated sim tasks"),
    "low_tasks": (_names, "the low-resource group among --tasks"),
    "demos_high": (int, "training demos per high-resource task"),
    "demos_low": (int, "training demos per low-resource task (per seed when disjoint)"),
    "samplers": (_names, f"comma-separated, from {', '.join(SAMPLERS)}"),
    "seeds": (_ints("--seeds"), "training seeds of random / tau5 / cosine_warm (paired)"),
    "other_seeds": (_ints("--other-seeds"), "training seeds of the other samplers"),
    "episodes": (int, "final evaluation episodes per task per seed"),
    "curve_points": (_floats, "fractions of training evaluated as curve points ('' none)"),
    "curve_episodes": (int, "evaluation episodes per task at each curve point"),
    "val_demos": (int, "held-out demos per task for the BC-loss curves (0: none)"),
    "val_every": (int, "steps between held-out losses"),
    "steps": (int, "training steps per run"),
    "obs_horizon": (int, "observations fed to the policy"),
    "batch_size": (int, "samples per step"),
    "hidden": (int, "MLP width"),
    "layers": (int, "MLP hidden layers"),
    "chunk": (int, "actions predicted"),
    "execute": (int, "actions executed before re-planning"),
    "lr": (float, "learning rate"),
    "lr_schedule": (str, "constant (after warm-up) or cosine"),
    "obs_noise": (float, "std of noise on normalised observations"),
    "unimax_epochs": (float, "UniMax: at most this many epochs per task"),
    "remix_steps": (int, "ReMix: steps of the reference and of the DRO proxy run (0: --steps)"),
    "remix_bins": (int, "ReMix proxies: bins per action dimension"),
    "remix_eta": (float, "ReMix weight step size"),
    "remix_smoothing": (float, "ReMix smoothing toward the base mixture"),
    "remix_val_fraction": (float, "ReMix: share of each task's episodes held out"),
    "remix_eval_every": (int, "ReMix: steps between validation losses"),
}


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def add_config_args(p: argparse.ArgumentParser, defaults: PandaConfig) -> None:
    """Flags of :class:`PandaConfig` (shared with ``tempsample demo``); help shows ``defaults``."""
    g = p.add_argument_group("setup (unset flags: the suite's value)")
    for name, (kind, text) in _FLAGS.items():
        value = getattr(defaults, name)
        shown = "same as --seeds" if value is None else _show(value) or "none"
        g.add_argument(
            "--" + name.replace("_", "-"), type=kind, default=None, help=f"{text} ({shown})"
        )
    g.add_argument(
        "--no-relative",
        dest="relative",
        action="store_const",
        const=False,
        default=None,
        help="no object-minus-gripper difference inputs",
    )
    g.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    g.add_argument("--quiet", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace, base: Optional[PandaConfig] = None) -> PandaConfig:
    """``base`` (default: the ``--suite``'s defaults) with every flag that was given."""
    base = base or suite_config(getattr(args, "suite", "placing"))
    given = {n: getattr(args, n) for n in (*_FLAGS, "relative") if getattr(args, n) is not None}
    if "tasks" in given and "low_tasks" not in given:
        given["low_tasks"] = tuple(t for t in base.low_tasks if t in given["tasks"])
    return dataclasses.replace(base, **given).validate()


def command_line(
    prog: str, config: PandaConfig, defaults: PandaConfig, extra: Sequence[str]
) -> str:
    """The command that reproduces ``config``: every flag that differs from the defaults."""
    flags: List[str] = []
    if config.suite != defaults.suite:
        flags.append(f"--suite {config.suite}")
        defaults = suite_config(config.suite)
    for name in _FLAGS:
        value, default = getattr(config, name), getattr(defaults, name)
        if value != default and value is not None:
            flags.append(f"--{name.replace('_', '-')} {shlex.quote(_show(value))}")
    if not config.relative and defaults.relative:
        flags.append("--no-relative")
    return " ".join([prog, *flags, *map(shlex.quote, extra)]).strip()


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Registers ``panda`` under ``tempsample experiment``."""
    p = subparsers.add_parser(
        "panda",
        help="imbalanced multi-task BC on the MuJoCo Panda: samplers compared",
        description="Record imbalanced MCAP demos (cached), ingest, train one BC policy per "
        "(sampler, seed) with the same budget, evaluate in the sim, write <out>/<page>.md + PNGs.",
    )
    p.add_argument(
        "--suite",
        choices=SUITES,
        default="placing",
        help="placing (default): two high-resource placing tasks at 200 demos against two "
        "low-resource placing tasks; v1: the earlier seven-task suite",
    )
    add_config_args(p, PandaConfig())
    p.add_argument("--out", default="docs/results", help="folder of the page and its PNGs")
    p.add_argument("--page-name", default=None, help="page file name (default panda / panda-v1)")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="rewrite the page from finished runs in --cache-dir; never record or train",
    )
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="search --calibrate-steps x --calibrate-demos (in that order) with one seed each of "
        "random and tau5 until the gate holds (a low-resource task with random <= 40%% and tau5 "
        ">= 60%%); records the result in the cache for the page",
    )
    p.add_argument(
        "--calibrate-demos",
        type=_ints("--calibrate-demos"),
        default=CALIBRATE_DEMOS,
        help="low-resource demo counts to try (default %(default)s)",
    )
    p.add_argument(
        "--calibrate-steps",
        type=_ints("--calibrate-steps"),
        default=CALIBRATE_STEPS,
        help="step budgets to try (default %(default)s)",
    )
    p.add_argument(
        "--imbalance",
        type=_ints("--imbalance"),
        default=None,
        help="imbalance ablation: run the setup at each of these high-resource demo counts "
        "(e.g. 200,100,50) and write the imbalance page (default name panda-imbalance)",
    )
    p.add_argument("--cache-dir", default="runs/panda", help="demos, stores, finished runs")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    from tempsample_rs.experiments import panda_report

    t0 = time.perf_counter()
    config = config_from_args(args)
    default_page = (
        "panda-imbalance"
        if args.imbalance
        else "panda-calibration"
        if args.calibrate
        else "panda"
        if config.suite == "placing"
        else f"panda-{config.suite}"
    )
    name = args.page_name or default_page
    extra = [] if args.out == "docs/results" else ["--out", args.out]
    if args.cache_dir != "runs/panda":
        extra += ["--cache-dir", args.cache_dir]
    if args.page_name and args.page_name != default_page:
        extra += ["--page-name", args.page_name]
    run = {"workers": args.workers, "progress": not args.quiet, "report_only": args.report_only}
    if args.calibrate:
        cal = run_calibration(
            config, args.cache_dir, args.calibrate_demos, args.calibrate_steps, **run
        )
        extra += ["--calibrate"]
        if tuple(args.calibrate_demos) != CALIBRATE_DEMOS:
            extra += ["--calibrate-demos", _show(tuple(args.calibrate_demos))]
        if tuple(args.calibrate_steps) != CALIBRATE_STEPS:
            extra += ["--calibrate-steps", _show(tuple(args.calibrate_steps))]
        command = command_line("tempsample experiment panda", config, PandaConfig(), extra)
        page = panda_report.write_calibration_page(
            cal, args.out, command, time.perf_counter() - t0, name=name
        )
        print(panda_report.calibration_table(cal))
        print(f"wrote {page} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        return 0
    if args.imbalance:
        by_count = {}
        for n in args.imbalance:
            by_count[n] = run_panda_experiment(
                dataclasses.replace(config, demos_high=n), args.cache_dir, **run
            )
        extra += ["--imbalance", _show(tuple(args.imbalance))]
        command = command_line("tempsample experiment panda", config, PandaConfig(), extra)
        page = panda_report.write_imbalance_page(
            by_count, args.out, command, time.perf_counter() - t0, name=name
        )
        print(f"wrote {page} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        return 0
    results = run_panda_experiment(config, args.cache_dir, **run)
    command = command_line("tempsample experiment panda", config, PandaConfig(), extra)
    if config.suite == "v1":
        page = write_results(results, args.out, command, time.perf_counter() - t0, name=name)
    else:
        page = panda_report.write_page(
            results,
            args.out,
            command,
            time.perf_counter() - t0,
            name=name,
            calibration=load_calibration(args.cache_dir, config),
        )
    print(format_table(results, markdown=False))
    print(f"wrote {page} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


# -- calibration ----------------------------------------------------------------------------------

#: The default calibration search: low-resource demo counts x step budgets.
CALIBRATE_DEMOS: Tuple[int, ...] = (15, 25, 35, 50)
CALIBRATE_STEPS: Tuple[int, ...] = (4000, 8000)
#: The gate: on at least one low-resource task, random <= RANDOM_MAX and tau5 >= TAU5_MIN.
GATE_RANDOM_MAX, GATE_TAU5_MIN = 0.40, 0.60


def gate_check(results: Mapping[str, Any], seed: Optional[int] = None) -> Dict[str, Any]:
    """The calibration gate on one seed (default: the first) of ``random`` and ``tau5``:
    ``{"seed", "tasks": {task: {"random", "tau5", "passes"}}, "passed"}`` (``passed`` is None
    when either sampler has no run of that seed)."""
    cfg = results["config"]
    seed = cfg["seeds"][0] if seed is None else seed
    runs = {r["sampler"]: r for r in results["runs"] if r["seed"] == seed}
    out: Dict[str, Any] = {"seed": seed, "tasks": {}, "passed": None}
    if "random" not in runs or "tau5" not in runs:
        return out
    for t in cfg["low_tasks"]:
        r, f = runs["random"]["per_task"][t]["rate"], runs["tau5"]["per_task"][t]["rate"]
        out["tasks"][t] = {
            "random": r,
            "tau5": f,
            "passes": r <= GATE_RANDOM_MAX and f >= GATE_TAU5_MIN,
        }
    out["passed"] = any(v["passes"] for v in out["tasks"].values())
    out["high_tasks"] = {
        t: {
            "random": runs["random"]["per_task"][t]["rate"],
            "tau5": runs["tau5"]["per_task"][t]["rate"],
        }
        for t in cfg["tasks"]
        if t not in cfg["low_tasks"]
    }
    out["run_seconds"] = {
        s: runs[s]["train_seconds"] + runs[s]["eval_seconds"] for s in ("random", "tau5")
    }
    return out


def _calibration_file(cache_dir: os.PathLike | str, config: PandaConfig) -> Path:
    # Keyed by everything but the searched settings and the sampler / seed lists.
    keyed = dataclasses.asdict(
        dataclasses.replace(config, demos_low=0, steps=0, samplers=(), seeds=(0,), other_seeds=None)
    )
    return Path(cache_dir) / f"calibration_{_digest(keyed)}.json"


def run_calibration(
    config: PandaConfig,
    cache_dir: os.PathLike | str,
    demos: Sequence[int],
    steps: Sequence[int],
    **run: Any,
) -> Dict[str, Any]:
    """Try (steps, low-resource demos) in order, one seed (the first of ``config.seeds``) of
    random and tau5 each, until :func:`gate_check` passes; the runs are ordinary cached runs
    (the main comparison reuses the chosen setting's). Writes and returns the record."""
    t0 = time.perf_counter()
    tried: List[Dict[str, Any]] = []
    chosen = None
    for n_steps in steps:
        for n in demos:
            c = dataclasses.replace(
                config,
                demos_low=n,
                steps=n_steps,
                samplers=("random", "tau5"),
                seeds=config.seeds[:1],
                other_seeds=None,
            ).validate()
            res = run_panda_experiment(c, cache_dir, **run)
            gate = gate_check(res)
            tried.append({"demos_low": n, "steps": n_steps, "gate": gate})
            if gate["passed"]:
                chosen = {"demos_low": n, "steps": n_steps}
                break
        if chosen:
            break
    record = {
        "grid": {"demos_low": list(demos), "steps": list(steps)},
        "tried": tried,
        "chosen": chosen,
        "seed": config.seeds[0],
        "thresholds": {"random_max": GATE_RANDOM_MAX, "tau5_min": GATE_TAU5_MIN},
        "seconds": time.perf_counter() - t0,
        "config": dataclasses.asdict(config),
    }
    _write_json(str(_calibration_file(cache_dir, config)), record)
    return record


def load_calibration(cache_dir: os.PathLike | str, config: PandaConfig) -> Optional[Dict[str, Any]]:
    """The calibration record of ``config``'s setup in the cache, if one was run."""
    path = _calibration_file(cache_dir, config)
    return json.loads(path.read_text()) if path.exists() else None


def add_remix_parser(subparsers: argparse._SubParsersAction) -> None:
    """Registers ``panda`` under ``tempsample remix`` (found by ``commands/remix.py``)."""
    d = PandaConfig()
    p = subparsers.add_parser(
        "panda",
        help="ReMix weights for a BC store (default: the Panda experiment's store)",
        description="Hold out part of each task's episodes, train the binned-action reference "
        "proxy (proportional mixture, best validation loss), run the DRO proxy against it and "
        "write the averaged task weights (tempsample_rs.experiments.panda_remix).",
    )
    p.add_argument("--out", required=True, help="weights JSON to write")
    p.add_argument(
        "--store",
        help="store with observation.state and action (default: the Panda experiment's store in "
        "--cache-dir, recording / ingesting what is missing); the relative inputs assume the "
        "sim's observation layout, so pass --no-relative for another store",
    )
    p.add_argument("--cache-dir", default="runs/panda", help="the Panda experiment's cache")
    p.add_argument("--seed", type=int, default=0, help="split, init and sample-stream seed")
    g = p.add_argument_group("setup")
    g.add_argument(
        "--suite", choices=SUITES, default="placing", help="task suite (default placing)"
    )
    g.add_argument("--tasks", default=None, help="comma-separated sim tasks (default: the suite's)")
    g.add_argument("--demos-high", type=int, default=d.demos_high)
    g.add_argument("--demos-low", type=int, default=None, help="default: the suite's")
    g.add_argument("--obs-horizon", type=int, default=d.obs_horizon)
    g.add_argument("--batch-size", type=int, default=d.batch_size)
    g.add_argument("--hidden", type=int, default=d.hidden)
    g.add_argument("--layers", type=int, default=d.layers)
    g.add_argument("--chunk", type=int, default=d.chunk)
    g.add_argument("--lr", type=float, default=d.lr)
    g.add_argument("--no-relative", dest="relative", action="store_false")
    for name in _FLAGS:
        if name.startswith("remix_"):
            kind, text = _FLAGS[name]
            g.add_argument(
                "--" + name.replace("_", "-"),
                type=kind,
                default=getattr(d, name),
                help=f"{text} (default {_show(getattr(d, name))})",
            )
    g.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_run_remix_cli)


def _run_remix_cli(args: argparse.Namespace) -> int:
    import torch

    from tempsample_rs.experiments import panda_remix
    from tempsample_rs.store import Store

    t0 = time.perf_counter()
    torch.set_num_threads(1)
    base = suite_config(args.suite)
    tasks = base.tasks if args.tasks is None else _names(args.tasks)
    config = dataclasses.replace(
        base,
        tasks=tasks,
        low_tasks=tuple(t for t in base.low_tasks if t in tasks),
        demos_high=args.demos_high,
        demos_low=base.demos_low if args.demos_low is None else args.demos_low,
        samplers=("remix",),
        seeds=(args.seed,),
        obs_horizon=args.obs_horizon,
        batch_size=args.batch_size,
        hidden=args.hidden,
        layers=args.layers,
        chunk=args.chunk,
        execute=min(PandaConfig.execute, args.chunk),
        lr=args.lr,
        relative=args.relative,
        remix_steps=args.remix_steps,
        remix_bins=args.remix_bins,
        remix_eta=args.remix_eta,
        remix_smoothing=args.remix_smoothing,
        remix_val_fraction=args.remix_val_fraction,
        remix_eval_every=args.remix_eval_every,
    ).validate()
    if args.store:
        store_path = args.store
    else:
        cache = Path(args.cache_dir)
        files = ensure_demos(
            cache / "demos", config.demo_counts(), config.demo_seed, progress=not args.quiet
        )
        store_path = ensure_store(
            seed_demo_files(files, config, args.seed), cache / "stores", progress=not args.quiet
        )
    store = Store.open(store_path)
    log = None if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    doc = panda_remix.learn_remix_weights(
        store, config.policy_config(), config.remix_settings(), args.seed, args.out, log=log
    )
    low = sum(t["weight"] for t in doc["tasks"] if t["name"] in config.low_tasks)
    print(
        f"wrote {args.out}: "
        + ", ".join(f"{t['name']} {t['weight']:.4f}" for t in doc["tasks"])
        + f"; low-resource share {low:.3f}"
        + f" ({time.perf_counter() - t0:.0f} s)",
        file=sys.stderr,
    )
    return 0
