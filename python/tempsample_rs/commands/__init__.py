"""CLI subcommands; each module exposes ``add_parser(subparsers)``."""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType
from typing import Iterable, Iterator


def optional_modules(package: str, names: Iterable[str]) -> Iterator[ModuleType]:
    """The modules ``package.<name>`` that exist, imported, in order. A missing module is
    skipped; an import error inside an existing one is raised (find_spec tells them apart)."""
    for name in names:
        if importlib.util.find_spec(f"{package}.{name}") is not None:
            yield importlib.import_module(f"{package}.{name}")
