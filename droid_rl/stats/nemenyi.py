"""Post-hoc Nemenyi test of a reference method (DROID) against each baseline (supplement §3).

p-values come from :func:`scikit_posthocs.posthoc_nemenyi_friedman`. Its convention, which the
signed statistic here follows: with mean ranks R̄ over n blocks and k methods,

    z = (R̄_i − R̄_j) / sqrt(k (k + 1) / (6 n)),     p = P(Q_{k,∞} >= sqrt(2) |z|),

where Q_{k,∞} is the studentized range distribution (``scipy.stats.studentized_range``) with k
groups and infinite degrees of freedom — Demšar's (2006) critical difference
CD = q_α sqrt(k (k + 1) / (6 n)) with q_α = Q⁻¹(1 − α) / sqrt(2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scikit_posthocs
from scipy import stats

from droid_rl.errors import DroidInputError
from droid_rl.stats._validation import check_alpha, check_block_table

__all__ = ["NemenyiComparison", "nemenyi_vs"]


@dataclass(frozen=True)
class NemenyiComparison:
    """The Nemenyi comparison of the reference method with one baseline.

    Attributes:
        reference: the reference method (e.g. "DROID").
        baseline: the baseline it is compared with.
        statistic: signed z = ± (R̄_ref − R̄_base) / sqrt(k (k + 1) / (6 n)); POSITIVE when the
            reference has the better mean rank for this metric (lower ranks when lower values are
            better, higher ranks when ``higher_is_better``). |statistic| · sqrt(2) is the
            studentized-range q whose upper tail gives ``p_value``.
        p_value: the Nemenyi p-value from scikit-posthocs (family of all k(k−1)/2 pairs).
        mean_rank_reference: R̄_ref (rank 1 = smallest value in a block).
        mean_rank_baseline: R̄_base.
        alpha: significance level.
    """

    reference: str
    baseline: str
    statistic: float
    p_value: float
    mean_rank_reference: float
    mean_rank_baseline: float
    alpha: float

    @property
    def significant(self) -> bool:
        """True when p < alpha."""
        return bool(self.p_value < self.alpha)

    @property
    def reference_better(self) -> bool:
        """True when the reference has the better mean rank (statistic > 0)."""
        return bool(self.statistic > 0)


def nemenyi_vs(
    table: np.ndarray,
    method_names: Sequence[str],
    *,
    higher_is_better: bool,
    reference: str = "DROID",
    alpha: float = 0.05,
) -> dict[str, NemenyiComparison]:
    """Nemenyi post-hoc comparisons of ``reference`` against every other method.

    Args:
        table: metric values, shape [n_blocks, n_methods]; rows are demonstrations (n >= 3),
            columns methods (k >= 2); finite.
        method_names: the k method names, in column order; must contain ``reference``.
        higher_is_better: the metric's direction (True for log-likelihood, False for distances and
            KL divergences); only the sign of the statistic depends on it. Required so that a sign
            is never guessed.
        reference: the method compared with the others.
        alpha: significance level.

    Returns:
        baseline name -> :class:`NemenyiComparison`, baselines in column order.
    """
    alpha = check_alpha(alpha)
    if not isinstance(higher_is_better, (bool, np.bool_)):
        raise DroidInputError(f"higher_is_better: expected a bool, got {higher_is_better!r}")
    values, names = check_block_table(table, method_names, min_methods=2)
    if reference not in names:
        raise DroidInputError(f"reference: expected one of method_names {names}, got {reference!r}")
    n_blocks, k = values.shape
    p_matrix = np.asarray(scikit_posthocs.posthoc_nemenyi_friedman(values), dtype=float)
    # Same ranking as scikit-posthocs (average ranks within each block), for the signed statistic.
    ranks = stats.rankdata(values, axis=1, method="average").mean(axis=0)
    scale = np.sqrt(k * (k + 1.0) / (6.0 * n_blocks))
    ref = names.index(reference)
    sign = 1.0 if higher_is_better else -1.0
    out: dict[str, NemenyiComparison] = {}
    for j, name in enumerate(names):
        if j == ref:
            continue
        out[name] = NemenyiComparison(
            reference=reference,
            baseline=name,
            statistic=float(sign * (ranks[ref] - ranks[j]) / scale),
            p_value=float(p_matrix[ref, j]),
            mean_rank_reference=float(ranks[ref]),
            mean_rank_baseline=float(ranks[j]),
            alpha=alpha,
        )
    return out
