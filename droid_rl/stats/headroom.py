"""How much room a metric leaves between the floor and the ceiling, and how much a method closes.

The protocol's tables carry two reference rows (docs/protocol.md): the demonstrators' own
soft-optimal policies (ceiling) and a uniform-random policy (floor), scored on the same
demonstrations. For each metric:

- the **gap closed** by a method is ``(method - floor) / (ceiling - floor)`` of the metric means:
  0 at the floor, 1 at the ceiling, in either direction of "better" (the ratio is the same whether
  lower or higher is better);
- the metric is **too close to separate methods** when the ceiling is not significantly better
  than the floor on it: a one-sided paired Wilcoxon signed-rank test over the demonstrations at
  ``alpha``. If even the policies that generated the data cannot be told from random on a metric,
  the rank tests between methods, which all lie between them, have nothing to find there.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import wilcoxon

from droid_rl.errors import DroidInputError

__all__ = ["gap_closed", "greater_p_value", "separates"]


def _paired(a, b, name_a: str, name_b: str) -> tuple[np.ndarray, np.ndarray]:
    x, y = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (a, b))
    if x.size == 0 or x.size != y.size:
        raise DroidInputError(f"{name_a}, {name_b}: expected paired non-empty arrays, got {x.size} and {y.size} values")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise DroidInputError(f"{name_a}, {name_b}: expected finite values")
    return x, y


def greater_p_value(diff: np.ndarray) -> float:
    """One-sided Wilcoxon signed-rank p-value that the paired differences ``diff [n]`` are
    positive. Zero differences stay in the ranks (``zsplit``); all-zero differences carry no
    evidence at all (p = 1, where scipy would warn)."""
    if np.all(diff == 0):
        return 1.0
    return float(wilcoxon(diff, zero_method="zsplit", alternative="greater").pvalue)


def gap_closed(method: float, ceiling: float, floor: float) -> float:
    """Share of the floor-to-ceiling gap that ``method`` closes (metric means); NaN without a gap."""
    gap = float(ceiling) - float(floor)
    return float("nan") if gap == 0 or not np.isfinite(gap) else (float(method) - float(floor)) / gap


def separates(ceiling: object, floor: object, *, higher_is_better: bool, alpha: float = 0.05) -> dict:
    """Whether the ceiling is significantly better than the floor on one metric.

    Args:
        ceiling, floor: ``[n]`` the metric per demonstration (paired), for the two reference rows.
        higher_is_better: the metric's direction.
        alpha: significance level.

    Returns:
        ``{"separates": bool, "p_value": float, "ceiling": mean, "floor": mean}``.
    """
    c, f = _paired(ceiling, floor, "ceiling", "floor")
    diff = (c - f) if higher_is_better else (f - c)
    p = greater_p_value(diff)
    return {"separates": bool(p < alpha), "p_value": p, "ceiling": float(c.mean()), "floor": float(f.mean())}
