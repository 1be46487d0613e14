"""Helpers that turn an episode table into the per-task sizes the mixtures take."""

from __future__ import annotations

from typing import Optional

import numpy as np
import numpy.typing as npt

from tempsample_rs.errors import InvalidArgumentError

__all__ = ["task_sizes"]


def task_sizes(
    episode_lengths: npt.ArrayLike,
    episode_tasks: npt.ArrayLike,
    unit: str = "frames",
    num_tasks: Optional[int] = None,
) -> np.ndarray:
    """Size of each task, in ``unit`` = ``"frames"`` (default) or ``"episodes"``, as int64.

    ``num_tasks`` defaults to 1 + the largest task id; tasks without episodes get size 0.
    """
    lengths = np.asarray(episode_lengths)
    tasks = np.asarray(episode_tasks)
    if lengths.shape != tasks.shape or lengths.ndim != 1:
        raise InvalidArgumentError(
            f"episode_lengths {lengths.shape} and episode_tasks {tasks.shape} must be 1-D and "
            "of equal length"
        )
    if tasks.size and (tasks.min() < 0):
        raise InvalidArgumentError(f"episode_tasks holds {tasks.min()}; task ids are >= 0")
    n = int(num_tasks if num_tasks is not None else (tasks.max() + 1 if tasks.size else 0))
    if unit == "frames":
        weights = lengths.astype(np.int64)
    elif unit == "episodes":
        weights = np.ones_like(tasks, dtype=np.int64)
    else:
        raise InvalidArgumentError(f"unit = {unit!r}; expected 'frames' or 'episodes'")
    return np.bincount(tasks.astype(np.int64), weights=weights, minlength=n).astype(np.int64)
