"""Reading files the library did not write: JSON metadata and the data files next to it.

Every failure becomes the caller's ``TempsampleError`` subclass naming the file: malformed
or non-UTF-8 text, nesting deep enough to exhaust Python's recursion limit, a file larger
than the caller's cap, and anything that is not a regular file (a FIFO would block the open
forever, so the type is checked before reading and the open itself does not block).
"""

from __future__ import annotations

import json
import os
import stat
from typing import IO, Any, Type

from tempsample_rs.errors import TempsampleError

__all__ = ["DEFAULT_MAX_JSON_BYTES", "open_regular", "parse_json", "read_json"]

#: The default cap on a metadata JSON file (dataset_info.json, info.json, features.json).
DEFAULT_MAX_JSON_BYTES = 256 << 20


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "directory"
    if stat.S_ISFIFO(mode):
        return "FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device"
    return "special file"


def open_regular(path: os.PathLike[str] | str, error: Type[TempsampleError]) -> IO[bytes]:
    """Opens ``path`` for binary reading; anything but a regular file raises ``error``.

    The open is non-blocking (a FIFO swapped in after a check cannot hang it) and the type is
    checked on the open descriptor; the returned file reads normally. ``FileNotFoundError``
    passes through for callers that word "not found" themselves.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: is a {_kind(st.st_mode)}, not a regular file")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise error(f"{path}: cannot open: {exc}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise error(f"{path}: is a {_kind(mode)}, not a regular file")
    os.set_blocking(fd, True)
    return open(fd, "rb", closefd=True)


def parse_json(data: str | bytes, where: object, error: Type[TempsampleError]) -> Any:
    """``json.loads`` whose every failure is ``error`` naming ``where``."""
    try:
        return json.loads(data)
    except RecursionError:
        raise error(f"{where}: JSON nested too deeply to parse") from None
    except UnicodeDecodeError as exc:
        raise error(f"{where}: not UTF-8 text: {exc}") from None
    except ValueError as exc:
        raise error(f"{where}: not valid JSON: {exc}") from None


def read_json(
    path: os.PathLike[str] | str,
    error: Type[TempsampleError],
    *,
    max_bytes: int = DEFAULT_MAX_JSON_BYTES,
) -> Any:
    """Reads and parses a JSON file of at most ``max_bytes``; every failure is ``error``.

    ``FileNotFoundError`` passes through (callers say what was expected there)."""
    with open_regular(path, error) as f:
        try:
            data = f.read(max_bytes + 1)
        except OSError as exc:
            raise error(f"{path}: cannot read: {exc}") from None
    if len(data) > max_bytes:
        raise error(f"{path}: larger than {max_bytes} bytes, the most this reader accepts")
    return parse_json(data, path, error)
