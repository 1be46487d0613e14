"""tempsample_rs: temperature-scheduled, exact, resumable multi-task sampling for robot learning."""

from tempsample_rs.errors import *  # noqa: F401,F403
from tempsample_rs.errors import __all__ as _error_names

__all__ = [*_error_names]
