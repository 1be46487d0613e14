"""tempsample_rs: temperature-scheduled, exact, resumable multi-task sampling for robot learning.

The core import needs only numpy. ``tempsample_rs.torch`` (torch) and ``tempsample_rs.sim``
(mujoco) are imported on demand.
"""

from tempsample_rs._core import (
    SAMPLER_FORMAT,
    VECTOR_KERNELS,
    IndexSampler,
    Schedule,
    ShardLocal,
    TaskMixture,
    __version__,
    rank_slice,
)
from tempsample_rs.assemble import assemble_stores
from tempsample_rs.errors import *  # noqa: F401,F403
from tempsample_rs.errors import __all__ as _error_names
from tempsample_rs.mixtures import task_sizes
from tempsample_rs.stats import Normalizer, compute_stats, normalize_arrays, unnormalize
from tempsample_rs.store import Store, StoreWriter

__all__ = [
    "SAMPLER_FORMAT",
    "VECTOR_KERNELS",
    "IndexSampler",
    "Normalizer",
    "Schedule",
    "ShardLocal",
    "Store",
    "StoreWriter",
    "TaskMixture",
    "__version__",
    "assemble_stores",
    "compute_stats",
    "normalize_arrays",
    "unnormalize",
    "rank_slice",
    "task_sizes",
    *_error_names,
]
