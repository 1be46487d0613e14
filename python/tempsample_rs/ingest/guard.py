"""Stray builtin exceptions from a source reader become :class:`~tempsample_rs.IngestError`.

Readers check what they know to check and word those errors themselves. Metadata of a shape
nobody anticipated (a list where a dict was expected, a string where a number was), a
corrupt compressed stream or a flipped byte inside a parquet page can still surface as
``AttributeError``, ``ValueError``, ``UnicodeDecodeError``, ``zlib.error``, ...: the guard
turns those into an ``IngestError`` naming the file being read, so every failure of an
import is a ``TempsampleError``.
"""

from __future__ import annotations

import functools
import zlib
from contextlib import contextmanager
from typing import Any, Callable, Iterator, TypeVar

from tempsample_rs.errors import IngestError, TempsampleError

__all__ = ["STRAY_ERRORS", "guard_episodes", "guard_init", "guarded", "reader_errors"]

#: What malformed input raises from code that did not expect it.
STRAY_ERRORS = (
    AttributeError,
    TypeError,
    ValueError,  # UnicodeDecodeError, json's JSONDecodeError
    KeyError,
    IndexError,
    OverflowError,
    MemoryError,
    RecursionError,
    OSError,
    EOFError,
    zlib.error,
)

T = TypeVar("T")


def _typed(exc: BaseException, where: Any) -> IngestError:
    if isinstance(exc, RecursionError):
        return IngestError(f"{where}: nested too deeply to read")
    if isinstance(exc, MemoryError):
        return IngestError(f"{where}: declares more data than fits in memory")
    return IngestError(f"{where}: malformed input: {type(exc).__name__}: {exc}")


@contextmanager
def reader_errors(where: Any) -> Iterator[None]:
    """Re-raises stray builtin errors inside the block as ``IngestError`` naming ``where``."""
    try:
        yield
    except TempsampleError:
        raise
    except STRAY_ERRORS as exc:
        raise _typed(exc, where) from exc


def guarded(where: Callable[[], Any], items: Iterator[T]) -> Iterator[T]:
    """Iterates ``items``, re-raising stray builtin errors as ``IngestError``; ``where()``
    names what was being read when the error happened."""
    it = iter(items)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except TempsampleError:
            raise
        except STRAY_ERRORS as exc:
            raise _typed(exc, where()) from exc
        yield item


def guard_init(init: Callable[..., None]) -> Callable[..., None]:
    """Decorates a reader's ``__init__(self, root, ...)``: stray errors name ``root``."""

    @functools.wraps(init)
    def wrapper(self: Any, root: Any, *args: Any, **kwargs: Any) -> None:
        with reader_errors(root):
            init(self, root, *args, **kwargs)

    return wrapper


def guard_episodes(episodes: Callable[[Any], Iterator[T]]) -> Callable[[Any], Iterator[T]]:
    """Decorates a reader's ``episodes(self)``: stray errors name ``self.reading`` (the file
    being read, kept up to date by the reader) or else ``self.path``."""

    @functools.wraps(episodes)
    def wrapper(self: Any) -> Iterator[T]:
        return guarded(lambda: getattr(self, "reading", None) or self.path, episodes(self))

    return wrapper
