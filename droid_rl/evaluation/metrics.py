"""Domain-free evaluation metrics (docs/protocol.md): numpy arrays in, Python floats out.

Trajectory metrics (CartPole):
    :func:`frechet_distance`, :func:`hausdorff_distance`, :func:`kde_kl_divergence`,
    :func:`average_log_likelihood`.
Waypoint metrics (Mars path planning):
    :func:`midpoint_distance`, :func:`final_distance` (plus the two above: Hausdorff between
    waypoint sets and the log-likelihood of the expert's waypoints).
Reward recovery lives in :mod:`droid_rl.evaluation.reward_metrics`; its names are importable from
here too, where the evaluation of each domain has always imported them.

Distances are Euclidean and carry the unit of the coordinates they are given (CartPole state
units, metres or grid cells on Mars); KL divergences and log-likelihoods are in nats.
Every function validates its input and raises :class:`~droid_rl.errors.DroidInputError` naming the
argument and the expected form.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from scipy import linalg, special
from scipy.spatial.distance import cdist, directed_hausdorff

from droid_rl.errors import DroidInputError
from droid_rl.evaluation.reward_metrics import (
    RewardSamples,
    epic_canonicalize,
    epic_distance,
    evaluate_reward_samples,
    independent_coverage,
    reward_correlation,
)
from droid_rl.validation import finite_vector

__all__ = [
    "RewardSamples",
    "average_log_likelihood",
    "epic_canonicalize",
    "epic_distance",
    "evaluate_reward_samples",
    "final_distance",
    "frechet_distance",
    "hausdorff_distance",
    "independent_coverage",
    "kde_kl_divergence",
    "midpoint_distance",
    "reward_correlation",
]



# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------


def _points(x: object, name: str, *, min_points: int = 1) -> np.ndarray:
    """``x`` as a finite float array [n, d]; a 1-D array [n] is read as n points in 1-D."""
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DroidInputError(
            f"{name}: expected a numeric array of shape [n, d], got {x!r}"
        ) from exc
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise DroidInputError(f"{name}: expected shape [n, d] (or [n]), got shape {arr.shape}")
    if arr.shape[0] < min_points or arr.shape[1] < 1:
        raise DroidInputError(
            f"{name}: expected at least {min_points} point(s) of dimension >= 1, "
            f"got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise DroidInputError(f"{name}: expected finite values, found NaN or inf")
    return arr


def _same_dim(p: np.ndarray, q: np.ndarray, p_name: str, q_name: str) -> None:
    if p.shape[1] != q.shape[1]:
        raise DroidInputError(
            f"{p_name} and {q_name}: expected the same point dimension d, "
            f"got {p.shape[1]} and {q.shape[1]}"
        )


# --------------------------------------------------------------------------------------------
# trajectory metrics
# --------------------------------------------------------------------------------------------


def frechet_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Discrete Fréchet distance between two polygonal curves (Eiter & Mannila, 1994).

    The smallest, over all monotone couplings of the two point sequences that start at
    ``(p[0], q[0])`` and end at ``(p[-1], q[-1])``, of the largest Euclidean distance between
    coupled points. Unlike Hausdorff it respects the order of the points (the timing of a motion).

    Args:
        p: trajectory, shape [n, d] (or [n] for 1-D points), finite.
        q: trajectory, shape [m, d] (or [m]), same d as ``p``.

    Returns:
        The distance, in the unit of the coordinates; 0 for identical trajectories.

    Complexity: O(n·m) time and memory; the dynamic programme runs along anti-diagonals, whose
    cells depend only on the two previous anti-diagonals, so each one is a single numpy step.
    """
    p = _points(p, "p")
    q = _points(q, "q")
    _same_dim(p, q, "p", "q")
    n, m = p.shape[0], q.shape[0]
    dist = cdist(p, q)
    # ca[i + 1, j + 1] is the coupling distance of the prefixes p[:i+1], q[:j+1]; the padded border
    # is +inf (no coupling) except ca[0, 0] = 0, which seeds ca[1, 1] = dist[0, 0].
    ca = np.full((n + 1, m + 1), np.inf)
    ca[0, 0] = 0.0
    for s in range(n + m - 1):
        i = np.arange(max(0, s - m + 1), min(n - 1, s) + 1)
        j = s - i
        best_prev = np.minimum(np.minimum(ca[i, j + 1], ca[i + 1, j]), ca[i, j])
        ca[i + 1, j + 1] = np.maximum(dist[i, j], best_prev)
    return float(ca[n, m])


def hausdorff_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Undirected Hausdorff distance: the larger of the two directed Hausdorff distances.

    ``max(h(p, q), h(q, p))`` with ``h(a, b) = max_i min_j ||a_i - b_j||`` computed by
    :func:`scipy.spatial.distance.directed_hausdorff` (exact; its internal shuffle only affects
    speed).
    Order-free: it compares the two point *sets* (trajectory states, or Mars waypoints).

    Args:
        p: points, shape [n, d] (or [n]).
        q: points, shape [m, d] (or [m]), same d.

    Returns:
        The distance, in the unit of the coordinates; 0 when the sets coincide.
    """
    p = _points(p, "p")
    q = _points(q, "q")
    _same_dim(p, q, "p", "q")
    forward = directed_hausdorff(p, q, seed=0)[0]
    backward = directed_hausdorff(q, p, seed=0)[0]
    return float(max(forward, backward))


def _whiten_pooled(p: np.ndarray, q: np.ndarray, rel_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Project both sample sets onto the pooled principal directions with non-zero variance, scaled
    to unit pooled variance. Returns arrays [n, r] and [m, r] with r <= d (r may be 0)."""
    pooled = np.vstack([p, q])
    centre = pooled.mean(axis=0)
    cov = np.atleast_2d(np.cov(pooled, rowvar=False))
    eigval, eigvec = linalg.eigh(cov)
    keep = eigval > rel_tol * max(float(eigval.max()), 0.0)
    keep &= eigval > 0.0
    basis = eigvec[:, keep] / np.sqrt(eigval[keep])
    return (p - centre) @ basis, (q - centre) @ basis


def _log_kde(x: np.ndarray, samples: np.ndarray, h: float) -> np.ndarray:
    """``log`` of an isotropic Gaussian KDE of ``samples`` [n, r] at ``x`` [k, r], up to the
    normalising constant ``-(r/2) log(2 pi h^2)`` (which cancels in a ratio with the same h)."""
    d2 = cdist(x, samples, "sqeuclidean")
    return special.logsumexp(-d2 / (2 * h * h), axis=1) - math.log(len(samples))


def kde_kl_divergence(
    p_states: np.ndarray,
    q_states: np.ndarray,
    *,
    bw_method: str | float = "scott",
) -> float:
    """KL(P || Q) between the state distributions of two trajectories, by Gaussian KDE.

    Both sample sets are smoothed with the *same* isotropic Gaussian kernel in the pooled, whitened
    coordinates, and the divergence is the resubstitution estimate over P's samples::

        KL(P || Q) ≈ mean_i [ log p̂(x_i) − log q̂(x_i) ],   x_i = p_states[i].

    Why one shared kernel: with a bandwidth per set (``gaussian_kde``'s default), a rollout that is
    tight and displaced from the expert gives a Gaussian-tail ``log q̂`` that grows with the
    squared distance over *its own* spread — thousands of nats that mostly measure how steady the
    rollout is. A shared kernel compares the two sets at one resolution.

    1. Both sets are expressed in the principal directions of the pooled samples, whitened to unit
       pooled variance; directions with zero pooled variance (relative tolerance 1e-12) are
       dropped (both sets are the same constant there, contributing exactly 0). If nothing is
       left, both trajectories are the same single state and the result is 0.0.
    2. The kernel's standard deviation is Scott's rule for the pooled set,
       ``h = (n + m) ** (-1 / (r + 4))`` in those unit-variance coordinates (``bw_method="scott"``),
       or the given positive factor. Degenerate sets (few points, a constant direction in one
       set only) need no special handling: no per-set covariance is estimated.

    The estimate is not clipped: for two samples of nearly the same distribution it can be
    slightly negative, which keeps the ordering information the Friedman test ranks on.

    Args:
        p_states: states visited by trajectory P, shape [n, d] (or [n]); n >= 2.
        q_states: states visited by trajectory Q, shape [m, d] (or [m]); m >= 2, same d.
        bw_method: ``"scott"`` or a positive kernel standard deviation in pooled standard deviations.

    Returns:
        The KL divergence estimate in nats (finite); exactly 0.0 when the two sets are identical.
    """
    p = _points(p_states, "p_states", min_points=2)
    q = _points(q_states, "q_states", min_points=2)
    _same_dim(p, q, "p_states", "q_states")
    valid_factor = (
        isinstance(bw_method, (int, float))
        and not isinstance(bw_method, bool)
        and math.isfinite(bw_method)
        and bw_method > 0
    )
    if not (bw_method == "scott" or valid_factor):
        raise DroidInputError(f"bw_method: expected 'scott' or a positive float, got {bw_method!r}")
    pw, qw = _whiten_pooled(p, q, rel_tol=1e-12)
    r = pw.shape[1]
    if r == 0:
        return 0.0
    h = (len(pw) + len(qw)) ** (-1.0 / (r + 4)) if bw_method == "scott" else float(bw_method)
    return float(np.mean(_log_kde(pw, pw, h) - _log_kde(pw, qw, h)))


def average_log_likelihood(
    log_probs: np.ndarray,
    actions: np.ndarray,
    *,
    kind: Literal["log_probs", "probs", "logits"] = "log_probs",
) -> float:
    """Average log-likelihood of the expert's actions under a learned policy.

    ``mean_t log π(a_t | s_t)`` over the T steps of a demonstration.

    Args:
        log_probs: the policy at each demonstrated state, shape [T, A] over A discrete actions;
            read according to ``kind``: "log_probs" (rows log-normalised; -inf allowed for
            impossible actions), "probs" (rows in [0, 1] summing to 1) or "logits" (unnormalised,
            normalised here with a log-softmax).
        actions: the expert's action indices, shape [T], integers in [0, A).
        kind: how to read ``log_probs``.

    Returns:
        The average log-likelihood in nats (<= 0); -log A for a uniform policy; -inf if an expert
        action has probability exactly 0.
    """
    if kind not in ("log_probs", "probs", "logits"):
        raise DroidInputError(f"kind: expected 'log_probs', 'probs' or 'logits', got {kind!r}")
    try:
        table = np.asarray(log_probs, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DroidInputError(
            f"log_probs: expected a numeric array of shape [T, A], got {log_probs!r}"
        ) from exc
    if table.ndim != 2 or table.shape[0] < 1 or table.shape[1] < 1:
        raise DroidInputError(
            f"log_probs: expected shape [T, A] with T, A >= 1, got shape {table.shape}"
        )
    if np.any(np.isnan(table)) or np.any(table == np.inf):
        raise DroidInputError("log_probs: expected no NaN or +inf values")
    t_steps, n_actions = table.shape
    act = np.asarray(actions)
    if act.ndim != 1 or act.shape[0] != t_steps:
        raise DroidInputError(f"actions: expected shape [T] = [{t_steps}], got shape {act.shape}")
    if act.dtype.kind == "f":
        if not np.all(np.isfinite(act)) or np.any(act != np.round(act)):
            raise DroidInputError("actions: expected integer action indices")
        act = act.astype(np.int64)
    elif act.dtype.kind not in "iu":
        raise DroidInputError(f"actions: expected integer action indices, got dtype {act.dtype}")
    if np.any(act < 0) or np.any(act >= n_actions):
        raise DroidInputError(
            f"actions: expected indices in [0, {n_actions}), got {act.min()}..{act.max()}"
        )

    if kind == "logits":
        logp = special.log_softmax(table, axis=1)
    elif kind == "probs":
        if np.any(table < 0) or np.any(table > 1 + 1e-6):
            raise DroidInputError("log_probs: with kind='probs', expected probabilities in [0, 1]")
        if not np.allclose(table.sum(axis=1), 1.0, atol=1e-3):
            raise DroidInputError("log_probs: with kind='probs', expected each row to sum to 1")
        with np.errstate(divide="ignore"):
            logp = np.log(table)
    else:
        # A row that does not log-normalise is almost always a logits array passed by mistake.
        if not np.allclose(special.logsumexp(table, axis=1), 0.0, atol=1e-3):
            raise DroidInputError(
                "log_probs: with kind='log_probs', expected rows whose exp sums to 1 "
                "(pass kind='logits' for unnormalised scores)"
            )
        logp = table
    return float(np.mean(logp[np.arange(t_steps), act]))


# --------------------------------------------------------------------------------------------
# Mars waypoint metrics
# --------------------------------------------------------------------------------------------


def _waypoints(x: object, name: str) -> np.ndarray:
    """``x`` as finite waypoints [k, d]; a single waypoint [d] becomes [1, d]."""
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DroidInputError(
            f"{name}: expected a numeric array of shape [k, 2], got {x!r}"
        ) from exc
    if arr.ndim == 1:
        arr = arr[None, :]
    return _points(arr, name)


def midpoint_distance(pred_waypoints: np.ndarray, demo_waypoints: np.ndarray) -> float:
    """Average distance from the predicted intermediate waypoints to the demonstrated ones.

    ``mean_i ||pred[i] - demo[i]||``: the i-th predicted waypoint is compared with the i-th
    demonstrated one (the path between a sol's fixed start and goal).

    Args:
        pred_waypoints: predicted intermediate waypoints, shape [k, 2] (or [2] for one).
        demo_waypoints: the expert's intermediate waypoints, same shape.

    Returns:
        The mean Euclidean distance, in the unit of the coordinates (metres or grid cells).
    """
    pred = _waypoints(pred_waypoints, "pred_waypoints")
    demo = _waypoints(demo_waypoints, "demo_waypoints")
    if pred.shape != demo.shape:
        raise DroidInputError(
            "pred_waypoints and demo_waypoints: expected the same shape [k, 2], "
            f"got {pred.shape} and {demo.shape}"
        )
    return float(np.mean(np.linalg.norm(pred - demo, axis=1)))


def final_distance(final_waypoint: np.ndarray, goal: np.ndarray) -> float:
    """Distance from the final waypoint a path reaches to the goal.

    Args:
        final_waypoint: the last waypoint chosen by the policy, shape [2] (any [d] works).
        goal: the sol's goal point, same shape.

    Returns:
        The Euclidean distance, in the unit of the coordinates.
    """
    final = finite_vector(final_waypoint, "final_waypoint")
    target = finite_vector(goal, "goal")
    if final.shape != target.shape:
        raise DroidInputError(
            "final_waypoint and goal: expected the same shape [2], "
            f"got {final.shape} and {target.shape}"
        )
    return float(np.linalg.norm(final - target))
