"""Friedman test across methods with demonstrations as blocks (supplement §3).

A wrapper of :func:`scipy.stats.friedmanchisquare` for the layout used throughout droid-rl: a
table [n_blocks, n_methods] with one row per demonstration (the block: every method is evaluated
on the same demonstration) and one column per method.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from droid_rl.errors import DroidInputError
from droid_rl.stats._validation import check_alpha, check_block_table

__all__ = ["FriedmanResult", "friedman", "mean_ranks"]


@dataclass(frozen=True)
class FriedmanResult:
    """Friedman chi-square test of "all methods have the same distribution within blocks".

    Attributes:
        statistic: the chi-square statistic (scipy's, corrected for ties).
        p_value: its p-value from the chi-square distribution with ``dof`` degrees of freedom.
        dof: degrees of freedom, n_methods − 1.
        n_blocks: number of blocks (demonstrations), the "n" of the APA tables.
        n_methods: number of methods k.
        alpha: significance level.
        mean_ranks: method name -> mean rank over blocks (rank 1 = smallest value in a block).
    """

    statistic: float
    p_value: float
    dof: int
    n_blocks: int
    n_methods: int
    alpha: float
    mean_ranks: dict[str, float] = field(default_factory=dict)

    @property
    def significant(self) -> bool:
        """True when p < alpha (the methods differ; a post-hoc test is warranted)."""
        return bool(self.p_value < self.alpha)


def mean_ranks(table: np.ndarray, method_names: Sequence[str]) -> dict[str, float]:
    """Mean within-block rank of each method (rank 1 = smallest value; ties get average ranks).

    Args:
        table: [n_blocks, n_methods], finite.
        method_names: one name per column.

    Returns:
        name -> mean rank, in column order.
    """
    values, names = check_block_table(table, method_names, min_methods=2, min_blocks=1)
    ranks = stats.rankdata(values, axis=1, method="average").mean(axis=0)
    return {name: float(r) for name, r in zip(names, ranks)}


def friedman(
    table: np.ndarray, method_names: Sequence[str], *, alpha: float = 0.05
) -> FriedmanResult:
    """Friedman test with demonstrations as blocks.

    Args:
        table: metric values, shape [n_blocks, n_methods]: rows are demonstrations (blocks, n >= 3),
            columns are methods (k >= 3, as scipy's Friedman test requires); finite.
        method_names: the k method names, in column order.
        alpha: significance level (0.05 in the paper).

    Returns:
        :class:`FriedmanResult` with the chi-square statistic, p-value and dof = k − 1.
    """
    alpha = check_alpha(alpha)
    values, names = check_block_table(table, method_names, min_methods=3)
    if np.all(np.ptp(values, axis=1) == 0):
        raise DroidInputError(
            "table: every block has all methods tied; the Friedman test is undefined"
        )
    res = stats.friedmanchisquare(*values.T)
    ranks = stats.rankdata(values, axis=1, method="average").mean(axis=0)
    n_blocks, n_methods = values.shape
    return FriedmanResult(
        statistic=float(res.statistic),
        p_value=float(res.pvalue),
        dof=n_methods - 1,
        n_blocks=n_blocks,
        n_methods=n_methods,
        alpha=alpha,
        mean_ranks={name: float(r) for name, r in zip(names, ranks)},
    )
