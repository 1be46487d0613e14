"""Episodes: demonstrations (``collect_episode``), policy evaluation (``evaluate``), rendering."""

from __future__ import annotations

import os
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np

from tempsample_rs.errors import InvalidArgumentError, TempsampleError
from tempsample_rs.sim.env import CONTROL_HZ, PandaEnv
from tempsample_rs.sim.experts import Expert, expert_for
from tempsample_rs.sim.tasks import TaskSpec, get_task

__all__ = [
    "EVAL_SEED",
    "PolicyFn",
    "RenderUnavailableError",
    "collect_episode",
    "evaluate",
    "render_rollout",
]

#: First evaluation seed. Episode k of ``evaluate(..., seed=EVAL_SEED)`` starts from seed
#: ``EVAL_SEED + k``; demonstrations recorded from seeds below it never share an initial state with
#: the default evaluation episodes.
EVAL_SEED = 1_000_000

#: A policy: ``(observation float32 [obs_dim], task_index) -> action [4]``. If the callable has a
#: ``reset()`` method it is called at the start of every episode (stateful policies, experts).
PolicyFn = Callable[[np.ndarray, int], Any]


class RenderUnavailableError(TempsampleError, RuntimeError):
    """No OpenGL context could be made for ``mujoco.Renderer`` (set MUJOCO_GL=egl or osmesa
    before importing mujoco, or install the matching system library)."""


def _as_policy(policy: Union[None, Expert, PolicyFn], task: TaskSpec) -> PolicyFn:
    if policy is None:
        policy = expert_for(task)
    if isinstance(policy, Expert):
        expert = policy

        def run(obs: np.ndarray, _task_index: int) -> np.ndarray:
            return expert.act(obs)

        run.reset = expert.reset  # type: ignore[attr-defined]
        return run
    if not callable(policy):
        raise InvalidArgumentError(
            f"policy must be None (scripted expert), an Expert, or a callable (obs, task_index) "
            f"-> action; got {type(policy).__name__}"
        )
    return policy


def _start(policy: PolicyFn) -> None:
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()


def collect_episode(
    task: Union[str, int, TaskSpec],
    seed: int,
    policy: Union[None, Expert, PolicyFn] = None,
    *,
    horizon: Optional[int] = None,
    env: Optional[PandaEnv] = None,
) -> Dict[str, Any]:
    """Run one episode and return it as per-step arrays plus a success flag.

    Args:
        task: task name, index or spec.
        seed: seed of the initial state.
        policy: ``None`` for the task's scripted expert, an :class:`Expert`, or a
            :data:`PolicyFn`.
        horizon: override of the task's horizon.
        env: an existing env of the same task to reuse (saves the model copy).

    Returns:
        A dict. Per-step arrays (T = number of actions; row t is the state *before* action t):
        ``observation.state`` [T, OBS_SIZE] float32, ``action`` [T, 4] float32 (as applied, i.e.
        clipped), ``timestamp`` [T] float64 (seconds since the episode start), ``frame_index`` [T]
        int64, ``next.success`` [T] bool (latched success after the step), ``next.done`` [T] bool,
        ``joint_positions`` [T, 7], ``joint_velocities`` [T, 7], ``finger_positions`` [T, 2],
        ``finger_velocities`` [T, 2],
        ``tcp_pose`` [T, 7] (xyz + wxyz), ``cube_pose`` [T, 7], ``puck_pose`` [T, 7],
        ``button_joint`` [T], ``drawer_joint`` [T] (float64). Scalars: ``success`` (bool),
        ``length`` (T), ``task``, ``task_index``, ``instruction``, ``seed``, ``control_hz``;
        ``final_observation`` [OBS_SIZE] float32 (the state after the last action); ``fixtures``
        (bin / button / cabinet positions of this episode).
    """
    spec = get_task(task)
    if env is None:
        env = PandaEnv(spec, horizon=horizon)
    elif env.task.name != spec.name:
        raise InvalidArgumentError(f"env is for task {env.task.name!r}, not {spec.name!r}")
    elif horizon is not None:
        env.horizon = int(horizon)
    run = _as_policy(policy, spec)
    obs = env.reset(seed=seed)
    _start(run)
    cols: Dict[str, List[Any]] = {
        k: []
        for k in (
            "observation.state",
            "action",
            "next.success",
            "next.done",
            "joint_positions",
            "joint_velocities",
            "finger_positions",
            "finger_velocities",
            "tcp_pose",
            "cube_pose",
            "puck_pose",
            "button_joint",
            "drawer_joint",
        )
    }
    done = False
    success = False
    while not done:
        raw = np.asarray(run(obs, spec.index), dtype=np.float32).reshape(-1)
        cols["observation.state"].append(obs)
        cols["joint_positions"].append(env.joint_positions())
        cols["joint_velocities"].append(env.joint_velocities())
        cols["finger_positions"].append(env.finger_positions())
        cols["finger_velocities"].append(env.finger_velocities())
        cols["tcp_pose"].append(env.tcp_pose())
        poses = env.object_poses()
        cols["cube_pose"].append(poses["cube"])
        cols["puck_pose"].append(poses["puck"])
        fixtures = env.fixture_state()
        cols["button_joint"].append(fixtures["button_joint"])
        cols["drawer_joint"].append(fixtures["drawer_joint"])
        obs, success, done, info = env.step(raw)
        cols["action"].append(info["action"])
        cols["next.success"].append(success)
        cols["next.done"].append(done)
    n = len(cols["action"])
    out: Dict[str, Any] = {
        "observation.state": np.asarray(cols.pop("observation.state"), dtype=np.float32),
        "action": np.asarray(cols.pop("action"), dtype=np.float32),
        "timestamp": np.arange(n, dtype=np.float64) / CONTROL_HZ,
        "frame_index": np.arange(n, dtype=np.int64),
        "next.success": np.asarray(cols.pop("next.success"), dtype=bool),
        "next.done": np.asarray(cols.pop("next.done"), dtype=bool),
    }
    for k, v in cols.items():
        out[k] = np.asarray(v, dtype=np.float64)
    out.update(
        success=bool(success),
        length=n,
        task=spec.name,
        task_index=spec.index,
        instruction=spec.instruction,
        seed=int(seed),
        control_hz=CONTROL_HZ,
        final_observation=obs,
        fixtures={k: v for k, v in env.fixture_state().items() if not k.endswith("_joint")},
    )
    return out


def evaluate(
    policy_fn: Union[None, Expert, PolicyFn],
    task: Union[str, int, TaskSpec],
    episodes: int = 50,
    seed: int = EVAL_SEED,
    *,
    horizon: Optional[int] = None,
    return_episodes: bool = False,
) -> Union[float, Tuple[float, List[Dict[str, Any]]]]:
    """Success rate of a policy on a task over fixed, seeded episodes.

    Episode k starts from seed ``seed + k`` (the same initial states for every policy evaluated with
    the same arguments) and runs until latched success or the horizon.

    Args:
        policy_fn: ``(obs, task_index) -> action``; a ``reset()`` attribute is called per episode.
            ``None`` evaluates the scripted expert.
        task: task name, index or spec.
        episodes: number of episodes (> 0).
        seed: seed of episode 0.
        horizon: override of the task's horizon.
        return_episodes: also return per-episode ``{"seed", "success", "length"}`` dicts.

    Returns:
        The success rate in [0, 1] (and the per-episode list if ``return_episodes``).
    """
    spec = get_task(task)
    if not isinstance(episodes, (int, np.integer)) or episodes <= 0:
        raise InvalidArgumentError(f"episodes must be a positive integer, got {episodes!r}")
    env = PandaEnv(spec, horizon=horizon)
    run = _as_policy(policy_fn, spec)
    results: List[Dict[str, Any]] = []
    for k in range(int(episodes)):
        obs = env.reset(seed=int(seed) + k)
        _start(run)
        done = success = False
        while not done:
            obs, success, done, _ = env.step(run(obs, spec.index))
        results.append({"seed": int(seed) + k, "success": bool(success), "length": env.t})
    rate = float(np.mean([r["success"] for r in results]))
    return (rate, results) if return_episodes else rate


def render_rollout(
    task: Union[str, int, TaskSpec],
    seed: int,
    path: Union[str, os.PathLike],
    policy: Union[None, Expert, PolicyFn] = None,
    *,
    camera: str = "front",
    width: int = 320,
    height: int = 240,
    every: int = 2,
    horizon: Optional[int] = None,
) -> Dict[str, Any]:
    """Roll out a policy (default: the expert) and write frames to ``path``.

    ``.gif`` writes an animation of every ``every``-th control step; ``.png`` writes a strip of six
    frames spread over the episode. Needs an OpenGL context: set ``MUJOCO_GL=egl`` (or ``osmesa``)
    before ``mujoco`` is first imported on a headless machine.

    Returns:
        ``{"success", "length", "frames", "path"}``.

    Raises:
        RenderUnavailableError: no GL context could be created.
        InvalidArgumentError: an unsupported file extension or camera name.
    """
    import mujoco
    from PIL import Image

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".png"):
        raise InvalidArgumentError(f"render_rollout writes .gif or .png, got {path!r}")
    spec = get_task(task)
    env = PandaEnv(spec, horizon=horizon)
    if mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
        raise InvalidArgumentError(f"unknown camera {camera!r}; the scene has 'front' and 'top'")
    try:
        renderer = mujoco.Renderer(env.model, height, width)
    except Exception as exc:  # the GL backends raise a variety of types
        raise RenderUnavailableError(
            f"cannot create an OpenGL context for rendering ({type(exc).__name__}: {exc}); "
            f"set MUJOCO_GL=egl or MUJOCO_GL=osmesa before importing mujoco "
            f"(currently MUJOCO_GL={os.environ.get('MUJOCO_GL')!r})"
        ) from exc
    try:
        run = _as_policy(policy, spec)
        obs = env.reset(seed=seed)
        _start(run)
        frames = []

        def grab() -> None:
            renderer.update_scene(env.data, camera=camera)
            frames.append(renderer.render().copy())

        grab()
        done = success = False
        while not done:
            obs, success, done, _ = env.step(run(obs, spec.index))
            if env.t % max(1, every) == 0 or done:
                grab()
    finally:
        renderer.close()
    images = [Image.fromarray(f) for f in frames]
    if ext == ".gif":
        images[0].save(
            path,
            save_all=True,
            append_images=images[1:],
            duration=int(1000 * max(1, every) / CONTROL_HZ),
            loop=0,
        )
    else:
        picks = np.linspace(0, len(images) - 1, num=min(6, len(images))).round().astype(int)
        strip = Image.new("RGB", (width * len(picks), height))
        for i, k in enumerate(picks):
            strip.paste(images[k], (i * width, 0))
        strip.save(path)
    return {"success": bool(success), "length": env.t, "frames": len(frames), "path": path}
