"""Paper reproductions and baselines: sparse parity (``parity``) and ReMix (``remix``).

Submodules import torch (and matplotlib for plots) when used; importing this package does not.
"""

__all__ = ["parity", "remix"]
