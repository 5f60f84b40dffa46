"""Is Experiment 3 able to tell a reward from its negation? The validity check (docs/protocol.md).

Experiment 3 scores a learned reward by the policy that offline RL (CQL) learns from it. That only
measures the reward if the downstream learner follows its reward at all. So every run also trains
CQL, with the same data and settings, on the true reward and on the negated true reward, and
Experiment 3 counts only where

1. the true reward's policy is significantly better on true return than the negated reward's
   (one-sided Wilcoxon signed-rank test over the held-out demonstrations, paired, alpha 0.05), and
2. it is good in absolute terms: on CartPole at least 90 % of the demonstrators' own true return
   (on average over the held-out episodes); on Mars it reaches the goal (end waypoint within
   :data:`GOAL_TOLERANCE_M` of it) on at least 90 % of the held-out sols.

Where the check fails the report calls Experiment 3 invalid for that domain and seed, and its
comparisons are kept out of the win/tie/loss counts.
"""

from __future__ import annotations

import numpy as np

from droid_rl.errors import DroidInputError
from droid_rl.stats.headroom import greater_p_value

__all__ = ["GOAL_TOLERANCE_M", "experiment3_validity"]

#: A Mars path reaches the goal when its end waypoint lies within this distance of it (m). Goals
#: are grid waypoints, so a path that ends on the goal's waypoint has distance 0.
GOAL_TOLERANCE_M = 1.0


def _vector(x, name: str, n: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DroidInputError(f"{name}: expected a 1-d array of numbers") from None
    if arr.size == 0 or not np.all(np.isfinite(arr)):
        raise DroidInputError(f"{name}: expected a non-empty array of finite numbers, got {arr.size} values")
    if n is not None and arr.size != n:
        raise DroidInputError(f"{name}: expected {n} values (one per held-out demonstration), got {arr.size}")
    return arr


def experiment3_validity(
    true_return: object,
    negated_return: object,
    *,
    demonstrator_return: object | None = None,
    final_distance: object | None = None,
    alpha: float = 0.05,
    share: float = 0.9,
) -> dict:
    """The validity check of Experiment 3 for one domain and seed.

    Args:
        true_return: ``[n]`` true return of the CQL policy trained on the true reward, one per
            held-out demonstration.
        negated_return: ``[n]`` the same for the CQL policy trained on the negated true reward,
            paired with ``true_return``.
        demonstrator_return: ``[n]`` the demonstrators' own true returns (CartPole criterion).
        final_distance: ``[n]`` the true-reward policy's end-to-goal distance in metres (Mars
            criterion). Exactly one of ``demonstrator_return`` and ``final_distance`` is given.
        alpha: significance level of the one-sided Wilcoxon test.
        share: the absolute criterion's share (0.9).

    Returns:
        ``{"valid", "p_value", "significant", "absolute_ok", "criterion", "achieved", "required",
        "true_return_mean", "negated_return_mean", "n"}`` (plain Python types, for results.json).
        ``achieved`` is the share of the demonstrators' return (CartPole) or of sols on which the
        goal is reached (Mars); ``required`` the threshold it is held to.
    """
    t = _vector(true_return, "true_return")
    g = _vector(negated_return, "negated_return", t.size)
    if (demonstrator_return is None) == (final_distance is None):
        raise DroidInputError("demonstrator_return / final_distance: give exactly one of them")
    if not 0 < alpha < 1 or not 0 < share <= 1:
        raise DroidInputError(f"alpha, share: expected 0 < alpha < 1 and 0 < share <= 1, got {alpha}, {share}")
    p = greater_p_value(t - g)
    if demonstrator_return is not None:
        demo = _vector(demonstrator_return, "demonstrator_return", t.size)
        criterion = "share of the demonstrators' true return"
        # >= share of the demonstrators' mean return: demo - (1 - share) |demo| (equal to share *
        # demo for the positive returns CartPole's demonstrators earn)
        required_return = demo.mean() - (1 - share) * abs(demo.mean())
        achieved = float(t.mean() / demo.mean()) if demo.mean() != 0 else float("nan")
        absolute_ok = bool(t.mean() >= required_return)
        required = share
    else:
        dist = _vector(final_distance, "final_distance", t.size)
        criterion = "share of held-out sols with the goal reached"
        achieved = float(np.mean(dist <= GOAL_TOLERANCE_M))
        absolute_ok = bool(achieved >= share)
        required = share
    significant = bool(p < alpha)
    return {
        "valid": significant and absolute_ok,
        "p_value": p,
        "significant": significant,
        "absolute_ok": absolute_ok,
        "criterion": criterion,
        "achieved": achieved,
        "required": float(required),
        "true_return_mean": float(t.mean()),
        "negated_return_mean": float(g.mean()),
        "n": int(t.size),
    }
