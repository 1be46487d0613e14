"""MuJoCo Franka Panda evaluation harness: one tabletop scene, seven tasks, scripted experts.

Importing this module imports ``mujoco``; ``import tempsample_rs`` never does. See ``docs/sim.md``.
"""

from tempsample_rs.sim.env import CONTROL_HZ, SUBSTEPS, PandaEnv
from tempsample_rs.sim.experts import Expert, expert_for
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
    "MAX_DELTA",
    "OBS_LAYOUT",
    "OBS_SIZE",
    "SUBSTEPS",
    "TASK_NAMES",
    "TASKS",
    "Expert",
    "PandaEnv",
    "TaskSpec",
    "expert_for",
    "get_task",
    "task_index",
]
