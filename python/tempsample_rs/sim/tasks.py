"""Task specifications and the fixed observation / action layout shared by every task.

The task list is ordered and fixed: a task's index in :data:`TASKS` is its ``task_index`` everywhere
(observation conditioning, stores, success tables). High-resource tasks come first.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Dict, Tuple

from tempsample_rs.errors import InvalidArgumentError

__all__ = [
    "TaskSpec",
    "TASKS",
    "TASK_NAMES",
    "task_index",
    "get_task",
    "OBS_LAYOUT",
    "OBS_SIZE",
    "ACTION_LAYOUT",
    "ACTION_SIZE",
    "MAX_DELTA",
]


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One evaluation task.

    Attributes:
        name: identifier, e.g. ``"pick_place_goal"``.
        instruction: the language instruction given to a policy.
        horizon: control steps before an episode times out (~2-3x the scripted expert's length).
        high_resource: whether the task belongs to the high-resource group of the paper's setup
            (pick-and-place); the others are the low-resource group.
        index: position in :data:`TASKS` (the ``task_index``).
    """

    name: str
    instruction: str
    horizon: int
    high_resource: bool
    index: int


#: The ordered task list; ``TASKS[i].index == i``.
TASKS: Tuple[TaskSpec, ...] = (
    TaskSpec(
        "pick_place_goal", "pick up the red cube and place it on the green marker", 200, True, 0
    ),
    TaskSpec("pick_place_bin", "pick up the red cube and drop it into the bin", 200, True, 1),
    TaskSpec("stack_on_puck", "stack the red cube on top of the blue puck", 200, True, 2),
    TaskSpec("push_puck", "push the blue puck onto the green marker", 150, False, 3),
    TaskSpec("press_button", "press the yellow button", 80, False, 4),
    TaskSpec("open_drawer", "open the drawer", 90, False, 5),
    TaskSpec("close_drawer", "close the drawer", 90, False, 6),
    # Appended (indices are fixed): a placing variant whose marker lies outside the object
    # region, beside the cabinet, so a policy has to learn where to carry the cube from this
    # task's own demos (the low-resource placing task of ``tempsample experiment panda``).
    TaskSpec(
        "pick_place_side",
        "pick up the red cube and place it on the green marker beside the cabinet",
        200,
        False,
        7,
    ),
)

#: Task names in task-index order.
TASK_NAMES: Tuple[str, ...] = tuple(t.name for t in TASKS)
_BY_NAME: Dict[str, TaskSpec] = {t.name: t for t in TASKS}


def get_task(task: str | int | TaskSpec) -> TaskSpec:
    """Look a task up by name, index or spec.

    Raises:
        InvalidArgumentError: unknown name or out-of-range index.
    """
    if isinstance(task, TaskSpec):
        return task
    if isinstance(task, str):
        try:
            return _BY_NAME[task]
        except KeyError:
            raise InvalidArgumentError(
                f"unknown task {task!r}; expected one of {', '.join(TASK_NAMES)}"
            ) from None
    if isinstance(task, int) and not isinstance(task, bool) and 0 <= task < len(TASKS):
        return TASKS[task]
    raise InvalidArgumentError(
        f"task must be a name in {TASK_NAMES} or an index in [0, {len(TASKS)}), got {task!r}"
    )


def task_index(task: str | int | TaskSpec) -> int:
    """The ``task_index`` of a task given by name, index or spec."""
    return get_task(task).index


def _layout(fields: list[tuple[str, int]]) -> OrderedDict[str, slice]:
    out: OrderedDict[str, slice] = OrderedDict()
    start = 0
    for name, width in fields:
        out[name] = slice(start, start + width)
        start += width
    return out


#: Slices of the flat float32 observation vector (``observation.state``), the same in every task.
#: Positions are world-frame metres; quaternions are (w, x, y, z); joints are radians / metres.
OBS_LAYOUT: OrderedDict[str, slice] = _layout(
    [
        ("joint_pos", 7),  # arm joints 1-7 (rad)
        ("gripper_width", 1),  # sum of the two finger joints (m): 0 closed .. 0.08 open
        ("tcp_pos", 3),  # tool centre point between the finger pads
        ("tcp_vel", 3),  # TCP linear velocity (m/s); the arm lags its targets, so this matters
        ("cube_pos", 3),
        ("cube_quat", 4),
        ("puck_pos", 3),
        ("bin_pos", 3),  # bin floor centre on the table
        ("button_pos", 3),  # top centre of the button cap (moves down when pressed)
        ("button_joint", 1),  # cap travel (m): 0 up, negative pressed, -0.012 at the stop
        ("handle_pos", 3),  # centre of the drawer handle bar
        ("drawer_joint", 1),  # drawer opening (m): 0 closed .. 0.16 fully open
        ("goal_pos", 3),  # task goal: see docs/sim.md for its meaning per task
    ]
)
#: Length of the observation vector.
OBS_SIZE: int = next(reversed(OBS_LAYOUT.values())).stop

#: Largest TCP displacement target per control step (m); larger actions are clipped.
MAX_DELTA = 0.025

#: Slices of the float32 action vector.
ACTION_LAYOUT: OrderedDict[str, slice] = _layout([("delta_pos", 3), ("gripper", 1)])
#: Length of the action vector: TCP position delta (3, metres, clipped to +-MAX_DELTA) and
#: gripper command (1, in [-1, 1]: -1 fully open, +1 closed).
ACTION_SIZE: int = 4
