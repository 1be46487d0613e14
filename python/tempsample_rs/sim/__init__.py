"""MuJoCo Franka Panda evaluation harness: one tabletop scene, seven tasks, scripted experts.

Importing this module imports ``mujoco``; ``import tempsample_rs`` never does. MCAP recording lives
in :mod:`tempsample_rs.sim.record`, the measurement script in :mod:`tempsample_rs.sim.report`.
See ``docs/sim.md``.
"""

from tempsample_rs.sim.env import CONTROL_HZ, SUBSTEPS, PandaEnv
from tempsample_rs.sim.experts import Expert, expert_for
from tempsample_rs.sim.rollout import (
    EVAL_SEED,
    RenderUnavailableError,
    collect_episode,
    evaluate,
    render_rollout,
)
from tempsample_rs.sim.tasks import (
    ACTION_LAYOUT,
    ACTION_SIZE,
    MAX_DELTA,
    OBS_LAYOUT,
    OBS_SIZE,
    TASK_NAMES,
    TASKS,
    TaskSpec,
    get_task,
    task_index,
)

__all__ = [
    "ACTION_LAYOUT",
    "ACTION_SIZE",
    "CONTROL_HZ",
    "EVAL_SEED",
    "MAX_DELTA",
    "OBS_LAYOUT",
    "OBS_SIZE",
    "SUBSTEPS",
    "TASK_NAMES",
    "TASKS",
    "Expert",
    "PandaEnv",
    "RenderUnavailableError",
    "TaskSpec",
    "collect_episode",
    "evaluate",
    "expert_for",
    "get_task",
    "render_rollout",
    "task_index",
]
