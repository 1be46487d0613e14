"""Statistics of the Panda comparison with the training seed as the unit.

Two samplers trained with the same seed share the initialisation, the sample stream and the
low-resource demos, so their results are paired by seed. The endpoints are differences of group
means (a group's mean: the mean of its tasks' success rates) per seed:

- :func:`sign_flip_test`: the exact paired sign-flip (randomisation) test of the mean difference
  over seeds (``scipy.stats.permutation_test`` with ``permutation_type="samples"``, every one of
  the ``2^n`` sign patterns enumerated), optionally against a shifted null (non-inferiority).
- :func:`hierarchical_bootstrap`: a percentile interval of the mean difference that resamples the
  seeds (pairs kept together) and then, within each drawn seed, the evaluation episodes of every
  task and sampler (drawing ``n`` episodes with replacement from ``k`` successes in ``n`` is a
  ``Binomial(n, k / n)`` count).
- :func:`holm`: Holm's step-down adjustment of a family of p-values.
- :func:`wilson`: the Wilson score interval of one task of one seed.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np

__all__ = ["sign_flip_test", "hierarchical_bootstrap", "holm", "wilson"]


def wilson(successes: int, n: int) -> Tuple[float, float]:
    """Wilson 95% score interval of ``successes`` in ``n`` (``scipy.stats.binomtest``)."""
    from scipy.stats import binomtest

    if n <= 0:
        return (0.0, 1.0)
    ci = binomtest(int(successes), int(n)).proportion_ci(0.95, method="wilson")
    return (float(ci.low), float(ci.high))


def sign_flip_test(
    differences: Sequence[float], alternative: str = "two-sided", null: float = 0.0
) -> float:
    """Exact paired sign-flip p-value of ``mean(differences)`` against ``null``.

    Every one of the ``2^n`` sign patterns of ``differences - null`` is enumerated (n <= 20);
    ``alternative`` is ``"two-sided"``, ``"greater"`` (H1: mean > null) or ``"less"``. The
    smallest p-value n seeds can give is ``2 / 2^n`` two-sided, ``1 / 2^n`` one-sided.
    """
    from scipy.stats import permutation_test

    d = np.asarray(differences, dtype=np.float64) - float(null)
    if d.ndim != 1 or len(d) == 0:
        raise ValueError("sign_flip_test needs a non-empty 1-D sequence of differences")
    if len(d) > 20:
        raise ValueError(f"exact enumeration of 2^{len(d)} sign patterns is too large")
    if not np.any(d):
        return 1.0

    def statistic(x: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean(x, axis=axis)

    res = permutation_test(
        (d,),
        statistic,
        permutation_type="samples",
        vectorized=True,
        n_resamples=2 ** len(d),  # >= the number of distinct patterns: exact enumeration
        alternative=alternative,
    )
    return float(res.pvalue)


def hierarchical_bootstrap(
    successes_a: np.ndarray,
    successes_b: np.ndarray,
    episodes: np.ndarray,
    *,
    resamples: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> Tuple[float, float, float]:
    """Percentile interval of the mean over seeds of ``mean_task(rate_a) - mean_task(rate_b)``.

    Args:
        successes_a, successes_b: ``[seeds, tasks]`` success counts of the two samplers, row i
            of both from training seed i.
        episodes: ``[seeds, tasks]`` episodes behind each count (the same for both samplers).
        resamples: bootstrap replicates.
        seed: seeds the resampling (the interval is reproducible).
        level: coverage of the interval.

    Returns:
        ``(estimate, low, high)``: the observed mean difference and the interval. Each replicate
        draws the seeds with replacement (keeping a seed's two samplers together), then for
        every drawn seed, task and sampler a ``Binomial(n, k / n)`` count: the episodes of that
        seed resampled with replacement.
    """
    a = np.asarray(successes_a, dtype=np.float64)
    b = np.asarray(successes_b, dtype=np.float64)
    n = np.asarray(episodes, dtype=np.int64)
    if a.shape != b.shape or a.shape != n.shape or a.ndim != 2 or a.size == 0:
        raise ValueError("successes_a, successes_b and episodes must be equal [seeds, tasks]")
    if np.any(n < 1) or np.any(a > n) or np.any(b > n) or np.any(a < 0) or np.any(b < 0):
        raise ValueError("counts must satisfy 0 <= successes <= episodes, episodes >= 1")
    estimate = float(np.mean((a / n).mean(axis=1) - (b / n).mean(axis=1)))
    rng = np.random.default_rng(seed)
    seeds, _ = a.shape
    pick = rng.integers(0, seeds, size=(resamples, seeds))
    na = n[pick]
    ra = rng.binomial(na, (a / n)[pick]) / na
    rb = rng.binomial(na, (b / n)[pick]) / na
    reps = (ra.mean(axis=2) - rb.mean(axis=2)).mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(reps, [tail, 1.0 - tail])
    return estimate, float(low), float(high)


def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm step-down adjusted p-values, in the input order."""
    p = np.asarray(pvalues, dtype=np.float64)
    order = np.argsort(p, kind="stable")
    k = len(p)
    adjusted = np.empty(k)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (k - rank) * p[i]))
        adjusted[i] = running
    return adjusted
