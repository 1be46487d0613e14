"""Optional dependencies, imported on first use, with the extra that installs each one.

``import tempsample_rs`` needs numpy only; each command or module that needs more imports it
through :func:`require`, so a missing package says which extra to install instead of raising a
bare ``ModuleNotFoundError`` from deep inside a call.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from tempsample_rs.errors import MissingExtraError

__all__ = ["EXTRA_OF", "require"]

#: Top-level module -> the extra of ``tempsample_rs`` that installs it (see pyproject.toml).
EXTRA_OF = {
    "torch": "torch",
    "torchdata": "torch",
    "fsspec": "remote",
    "pyarrow": "lerobot",
    "mcap": "mcap",
    "mcap_ros2": "mcap",
    "mujoco": "sim",
    "gymnasium_robotics": "sim",
    "matplotlib": "plot",
    "scipy": "sim",
    "ray": "distributed",
}


def require(module: str, needed_for: str) -> ModuleType:
    """Imports ``module`` (dotted names allowed), or raises MissingExtraError naming the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        if exc.name is not None and exc.name.split(".")[0] != top:
            raise  # the package is there but one of its own imports failed: show that error
        extra = EXTRA_OF.get(top)
        hint = f"pip install 'tempsample_rs[{extra}]'" if extra else f"pip install {top}"
        raise MissingExtraError(f"{needed_for} needs the {top!r} package: {hint}") from None
