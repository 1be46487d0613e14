"""Exception hierarchy. Every error the library raises on bad input is a ``TempsampleError``.

Each class also derives from the closest builtin (ValueError, KeyError, ...) so existing
``except ValueError`` code keeps working. The Rust core raises these exact classes.
"""

from __future__ import annotations

__all__ = [
    "TempsampleError",
    "InvalidWeightsError",
    "InvalidTemperatureError",
    "InvalidScheduleError",
    "InvalidMixtureError",
    "InvalidEpisodeTableError",
    "InvalidArgumentError",
    "StoreError",
    "StoreNotFoundError",
    "StoreExistsError",
    "StoreFormatError",
    "StoreCorruptError",
    "ShardNotPresentError",
    "RemoteStoreError",
    "SchemaError",
    "UnknownFeatureError",
    "GatherIndexError",
    "ResumeStateError",
    "IngestError",
    "MissingExtraError",
]


class TempsampleError(Exception):
    """Base class of every error raised by tempsample_rs."""


class InvalidWeightsError(TempsampleError, ValueError):
    """Weights or sizes that define no distribution: empty, NaN, negative, infinite, zero sum."""


class InvalidTemperatureError(TempsampleError, ValueError):
    """A temperature that is not a finite number > 0."""


class InvalidScheduleError(TempsampleError, ValueError):
    """A schedule specification that cannot be parsed or evaluated."""


class InvalidMixtureError(TempsampleError, ValueError):
    """A mixture that cannot be realised (e.g. a UniMax cap that cannot absorb the budget)."""


class InvalidEpisodeTableError(TempsampleError, ValueError):
    """Episode lengths / tasks that form no valid table (lengths <= 0, unknown task ids, ...)."""


class InvalidArgumentError(TempsampleError, ValueError):
    """Any other argument with a wrong value, shape or dtype."""


class StoreError(TempsampleError):
    """Base class of trajectory-store errors."""


class StoreNotFoundError(StoreError, FileNotFoundError):
    """The store directory or one of its files does not exist."""


class StoreExistsError(StoreError, FileExistsError):
    """A writer was pointed at a path that already holds a store or is being written."""


class StoreFormatError(StoreError, ValueError):
    """A manifest or table that is malformed or of an unsupported format version."""


class StoreCorruptError(StoreError):
    """File contents disagree with the manifest: truncated, wrong checksum, bad header."""


class ShardNotPresentError(StoreNotFoundError):
    """A lazily opened store (the local cache of a remote store) gathered from a shard whose
    file is not in the cache. A remote store fetches shards first; seeing this there is a bug."""


class RemoteStoreError(StoreError, OSError):
    """A remote store could not be read: a download failed after its retries, or a file
    arrived with the wrong size or checksum. The message names the URL, the file and what
    failed (status, expected vs received size or checksum, attempts made)."""


class SchemaError(StoreError, ValueError):
    """Episode data that does not match the declared feature schema (dtype, shape, NaN)."""


class UnknownFeatureError(StoreError, KeyError):
    """A feature name that the store does not hold."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class GatherIndexError(StoreError, IndexError):
    """A global frame id outside [0, num_frames)."""


class ResumeStateError(TempsampleError, ValueError):
    """A state dict that does not match this sampler (other store, seed, schedule, version)."""


class IngestError(TempsampleError):
    """An input file (MCAP, LeRobot, RLDS) that cannot be converted."""


class MissingExtraError(TempsampleError, ImportError):
    """An optional dependency is not installed; the message names the extra that installs it."""
