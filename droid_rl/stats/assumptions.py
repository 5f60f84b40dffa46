"""Checks of the parametric assumptions (supplement §3): normality and homoscedasticity.

The supplement runs them to justify non-parametric tests (Friedman, PERMANOVA); these are thin,
validated wrappers of :func:`scipy.stats.shapiro` and :func:`scipy.stats.levene`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from droid_rl.errors import DroidInputError
from droid_rl.stats._validation import check_alpha
from droid_rl.validation import finite_vector

__all__ = ["AssumptionCheck", "homoscedasticity", "normality"]


@dataclass(frozen=True)
class AssumptionCheck:
    """Result of one assumption test.

    Attributes:
        test: "shapiro-wilk" or "levene".
        statistic: W (Shapiro–Wilk, in (0, 1]) or Levene's W (an F statistic).
        p_value: p-value of the test's null hypothesis (normal data / equal variances).
        alpha: significance level used for ``rejected``.
    """

    test: str
    statistic: float
    p_value: float
    alpha: float

    @property
    def rejected(self) -> bool:
        """True when the assumption is rejected (p < alpha)."""
        return bool(self.p_value < self.alpha)


def normality(x: np.ndarray, *, alpha: float = 0.05) -> AssumptionCheck:
    """Shapiro–Wilk test that ``x`` [n] (n >= 3) comes from a normal distribution.

    Returns:
        :class:`AssumptionCheck` with W and its p-value; ``rejected`` means "not normal".
    """
    alpha = check_alpha(alpha)
    arr = finite_vector(x, "x", min_len=3)
    if np.ptp(arr) == 0:
        raise DroidInputError(
            "x: expected values that are not all equal (Shapiro–Wilk is undefined)"
        )
    res = stats.shapiro(arr)
    return AssumptionCheck("shapiro-wilk", float(res.statistic), float(res.pvalue), alpha)


def homoscedasticity(
    groups: Sequence[np.ndarray], *, center: str = "median", alpha: float = 0.05
) -> AssumptionCheck:
    """Levene test that the groups have equal variances.

    Args:
        groups: at least 2 samples, each of shape [n_g] with n_g >= 2 (e.g. one metric's values
            per method).
        center: "median" (scipy's default, the Brown–Forsythe variant, robust to non-normal data),
            "mean" (Levene's original) or "trimmed".
        alpha: significance level for ``rejected``.

    Returns:
        :class:`AssumptionCheck` with Levene's statistic and p-value; ``rejected`` means
        "variances differ".
    """
    alpha = check_alpha(alpha)
    if center not in ("median", "mean", "trimmed"):
        raise DroidInputError(f"center: expected 'median', 'mean' or 'trimmed', got {center!r}")
    if isinstance(groups, np.ndarray):
        # Iterating a 2-D array would silently take rows; a results table has methods as columns.
        raise DroidInputError(
            "groups: expected a sequence of 1-D samples, got an ndarray "
            "(for a [n_blocks, n_methods] table pass list(table.T))"
        )
    samples = [finite_vector(g, f"groups[{i}]", min_len=2) for i, g in enumerate(groups)]
    if len(samples) < 2:
        raise DroidInputError(f"groups: expected at least 2 groups, got {len(samples)}")
    res = stats.levene(*samples, center=center)
    if not np.isfinite(res.statistic):
        raise DroidInputError("groups: every group is constant; Levene's test is undefined")
    return AssumptionCheck("levene", float(res.statistic), float(res.pvalue), alpha)
