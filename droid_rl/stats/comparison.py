"""One metric of one experiment: the Friedman test followed by Nemenyi post-hoc comparisons.

This is the unit a supplement Table 2/3 cell column is made of; :func:`droid_rl.stats.apa_table`
renders a mapping of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from droid_rl.stats.friedman import FriedmanResult, friedman
from droid_rl.stats.nemenyi import NemenyiComparison, nemenyi_vs

__all__ = ["MetricComparison", "compare_methods"]


@dataclass(frozen=True)
class MetricComparison:
    """Friedman test and post-hoc comparisons of the reference against each baseline.

    Attributes:
        friedman: the omnibus test.
        posthoc: baseline -> Nemenyi comparison. Always computed; it is to be *reported* only when
            ``friedman.significant`` (the paper's protocol: no post-hoc analysis otherwise, which
            :func:`~droid_rl.stats.apa_table` shows as "N/A").
        reference: the reference method.
        higher_is_better: the metric's direction, which fixed the sign of the post-hoc statistics.
    """

    friedman: FriedmanResult
    posthoc: dict[str, NemenyiComparison]
    reference: str
    higher_is_better: bool

    @property
    def n_blocks(self) -> int:
        """Number of blocks (demonstrations)."""
        return self.friedman.n_blocks


def compare_methods(
    table: np.ndarray,
    method_names: Sequence[str],
    *,
    higher_is_better: bool,
    reference: str = "DROID",
    alpha: float = 0.05,
) -> MetricComparison:
    """Run the Friedman test and the Nemenyi post-hoc tests of ``reference`` vs each baseline.

    Args:
        table: metric values [n_blocks, n_methods], demonstrations as rows (n >= 3), methods as
            columns (k >= 3); finite.
        method_names: the k method names in column order, containing ``reference``.
        higher_is_better: the metric's direction (sign convention of the post-hoc statistic).
        reference: the method compared with the others ("DROID").
        alpha: significance level of both tests.

    Returns:
        :class:`MetricComparison`.
    """
    omnibus = friedman(table, method_names, alpha=alpha)
    posthoc = nemenyi_vs(
        table, method_names, higher_is_better=higher_is_better, reference=reference, alpha=alpha
    )
    return MetricComparison(omnibus, posthoc, reference, bool(higher_is_better))
