"""The Panda comparison's statistics against small cases worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("scipy")

from tempsample_rs.experiments import panda_stats as st  # noqa: E402


def test_sign_flip_enumerates_every_pattern():
    # d = (1, 2, 3): of the 8 sign patterns only (+,+,+) and (-,-,-) reach |mean| >= 2.
    assert st.sign_flip_test([1, 2, 3]) == pytest.approx(2 / 8)
    assert st.sign_flip_test([1, 2, 3], alternative="greater") == pytest.approx(1 / 8)
    assert st.sign_flip_test([1, 2, 3], alternative="less") == pytest.approx(1.0)
    # Mean 0: every pattern is at least as extreme.
    assert st.sign_flip_test([1, -1]) == pytest.approx(1.0)
    # Six equal positive differences: the smallest p six seeds can give.
    assert st.sign_flip_test([0.1] * 6) == pytest.approx(2 / 64)
    assert st.sign_flip_test([0.1] * 6, alternative="greater") == pytest.approx(1 / 64)
    # All zero: no evidence either way.
    assert st.sign_flip_test([0.0, 0.0]) == 1.0


def test_sign_flip_against_a_shifted_null():
    # Non-inferiority at margin 0.1: d + 0.1 = (-0.05, 0.12), mean 0.035; the patterns (+,+)
    # (0.035) and (-,+) (0.085) are >= it, (+,-) (-0.085) and (-,-) (-0.035) are not: p = 2/4.
    p = st.sign_flip_test([-0.15, 0.02], alternative="greater", null=-0.1)
    assert p == pytest.approx(0.5)
    # d + 0.1 = (0.05, 0.12): only (+,+) reaches the observed mean.
    p = st.sign_flip_test([-0.05, 0.02], alternative="greater", null=-0.1)
    assert p == pytest.approx(0.25)


def test_sign_flip_rejects_bad_input():
    with pytest.raises(ValueError):
        st.sign_flip_test([])
    with pytest.raises(ValueError):
        st.sign_flip_test(np.ones(21))


def test_hierarchical_bootstrap_resamples_seeds():
    # Rates of 0 or 1 leave no episode noise: the replicates are means of 2 seeds drawn with
    # replacement from the per-seed differences (1.0, 0.5): 1.0 (1/4), 0.75 (1/2), 0.5 (1/4).
    a = np.array([[4, 4], [4, 0]])
    b = np.zeros((2, 2), dtype=int)
    n = np.full((2, 2), 4)
    est, lo, hi = st.hierarchical_bootstrap(a, b, n, resamples=4000)
    assert est == pytest.approx(0.75)
    assert (lo, hi) == (pytest.approx(0.5), pytest.approx(1.0))


def test_hierarchical_bootstrap_resamples_episodes_within_a_seed():
    # One seed, 5 of 10 against 0 of 10: the replicates are Binomial(10, 0.5) / 10, whose 2.5%
    # and 97.5% quantiles are 2 / 10 and 8 / 10 (P(X <= 1) = 0.011, P(X <= 2) = 0.055,
    # P(X <= 7) = 0.945, P(X <= 8) = 0.989).
    est, lo, hi = st.hierarchical_bootstrap([[5]], [[0]], [[10]], resamples=20000)
    assert est == pytest.approx(0.5)
    assert (lo, hi) == (pytest.approx(0.2), pytest.approx(0.8))


def test_hierarchical_bootstrap_is_reproducible_and_checks_shapes():
    a, b, n = [[3, 2], [1, 4]], [[2, 2], [0, 1]], [[5, 5], [5, 5]]
    assert st.hierarchical_bootstrap(a, b, n, seed=3) == st.hierarchical_bootstrap(a, b, n, seed=3)
    with pytest.raises(ValueError):
        st.hierarchical_bootstrap([[1]], [[1, 2]], [[5]])
    with pytest.raises(ValueError):
        st.hierarchical_bootstrap([[6]], [[1]], [[5]])


def test_holm_step_down():
    # Sorted 0.01, 0.03, 0.04 -> 3 * 0.01, 2 * 0.03, max(0.06, 1 * 0.04); back in input order.
    assert st.holm([0.01, 0.04, 0.03]).tolist() == pytest.approx([0.03, 0.06, 0.06])
    # 2 * 0.01 = 0.02; the larger p is not lowered below its own value.
    assert st.holm([0.5, 0.01]).tolist() == pytest.approx([0.5, 0.02])
    assert st.holm([0.6, 0.7]).tolist() == pytest.approx([1.0, 1.0])


def test_wilson_interval():
    # 0 of 20: upper end z^2 / (n + z^2) = 3.8415 / 23.8415.
    lo, hi = st.wilson(0, 20)
    assert lo == pytest.approx(0.0, abs=1e-12)
    assert hi == pytest.approx(1.959964**2 / (20 + 1.959964**2), rel=1e-6)
    lo, hi = st.wilson(10, 20)
    assert (lo + hi) / 2 == pytest.approx(0.5)
    assert st.wilson(0, 0) == (0.0, 1.0)
