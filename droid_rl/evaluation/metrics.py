"""Domain-free evaluation metrics (docs/protocol.md): numpy arrays in, Python floats out.

Trajectory metrics (CartPole):
    :func:`frechet_distance`, :func:`hausdorff_distance`, :func:`kde_kl_divergence`,
    :func:`average_log_likelihood`.
Waypoint metrics (Mars path planning):
    :func:`midpoint_distance`, :func:`final_distance` (plus the two above: Hausdorff between
    waypoint sets and the log-likelihood of the expert's waypoints).
Reward recovery (ground truth is known in our domains):
    :func:`reward_correlation` and the EPIC pseudometric (:func:`epic_distance`,
    :func:`epic_canonicalize`, :func:`evaluate_reward_samples`, :func:`independent_coverage`).

Distances are Euclidean and carry the unit of the coordinates they are given (CartPole state
units, metres or grid cells on Mars); KL divergences and log-likelihoods are in nats.
Every function validates its input and raises :class:`~droid_rl.errors.DroidInputError` naming the
argument and the expected form.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import linalg, special, stats
from scipy.spatial.distance import cdist, directed_hausdorff

from droid_rl.errors import DroidInputError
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

# A reward function for EPIC, batched:
# (states [B, ...], actions [B, ...], next_states [B, ...]) -> rewards [B].
RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
# (states [N, ...], actions [N, ...], next_states [N, ...]); discrete actions may be [N].
Transitions = tuple[np.ndarray, np.ndarray, np.ndarray]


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


# --------------------------------------------------------------------------------------------
# reward recovery
# --------------------------------------------------------------------------------------------


def reward_correlation(
    learned: np.ndarray,
    true: np.ndarray,
    method: Literal["pearson", "spearman"] = "pearson",
) -> float:
    """Correlation between learned and true rewards evaluated at the same (state, action) points.

    Args:
        learned: learned reward values, shape [n], n >= 2, finite.
        true: true reward values at the same points, shape [n].
        method: "pearson" (linear) or "spearman" (rank).

    Returns:
        The correlation coefficient in [-1, 1]. NaN when either input is constant: a correlation
        is undefined then (a constant learned reward recovers nothing; a constant true reward leaves
        nothing to recover), and NaN keeps that visible instead of inventing a 0. No warning is
        issued.
    """
    if method not in ("pearson", "spearman"):
        raise DroidInputError(f"method: expected 'pearson' or 'spearman', got {method!r}")
    x = finite_vector(learned, "learned", min_len=2)
    y = finite_vector(true, "true", min_len=2)
    if x.shape != y.shape:
        raise DroidInputError(
            f"learned and true: expected the same shape [n], got {x.shape} and {y.shape}"
        )
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    with warnings.catch_warnings():
        # Near-constant inputs can still trip scipy's precision warning; we report the value.
        warnings.simplefilter("ignore")
        if method == "pearson":
            result = stats.pearsonr(x, y).statistic
        else:
            result = stats.spearmanr(x, y).statistic
    return float(np.clip(result, -1.0, 1.0))


@dataclass(frozen=True)
class RewardSamples:
    """One reward function evaluated wherever the EPIC canonicalisation needs it.

    With a batch of N transitions (s_i, a_i, s'_i) ~ D_T and M coverage triples (S_j, A_j, S'_j)
    whose components are drawn *independently* from D_S, D_A and D_S (see
    :func:`independent_coverage`):

    Attributes:
        batch: R(s_i, a_i, s'_i), shape [N].
        next_coverage: R(s'_i, A_j, S'_j), shape [N, M] — for E[R(s', A, S')].
        current_coverage: R(s_i, A_j, S'_j), shape [N, M] — for E[R(s, A, S')].
        coverage: R(S_j, A_j, S'_j), shape [M] — for E[R(S, A, S')].
    """

    batch: np.ndarray
    next_coverage: np.ndarray
    current_coverage: np.ndarray
    coverage: np.ndarray

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("batch", "next_coverage", "current_coverage", "coverage"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(arr)):
                raise DroidInputError(
                    f"RewardSamples.{name}: expected finite values, found NaN or inf"
                )
            arrays[name] = arr
            object.__setattr__(self, name, arr)
        b, nc, cc, c = (
            arrays[k] for k in ("batch", "next_coverage", "current_coverage", "coverage")
        )
        if b.ndim != 1 or b.shape[0] < 2:
            raise DroidInputError(
                f"RewardSamples.batch: expected shape [N] with N >= 2, got {b.shape}"
            )
        if c.ndim != 1 or c.shape[0] < 1:
            raise DroidInputError(
                f"RewardSamples.coverage: expected shape [M] with M >= 1, got {c.shape}"
            )
        expected = (b.shape[0], c.shape[0])
        for name, arr in (("next_coverage", nc), ("current_coverage", cc)):
            if arr.shape != expected:
                raise DroidInputError(
                    f"RewardSamples.{name}: expected shape [N, M] = {list(expected)}, "
                    f"got {arr.shape}"
                )


def _check_gamma(gamma: float) -> float:
    if not isinstance(gamma, (int, float)) or not (0.0 <= gamma <= 1.0):
        raise DroidInputError(f"gamma: expected a discount factor in [0, 1], got {gamma!r}")
    return float(gamma)


def epic_canonicalize(samples: RewardSamples, *, gamma: float) -> np.ndarray:
    """EPIC canonically shaped reward on the batch (Gleave et al., 2021, Definition 4.1).

    ``C(R)(s, a, s') = R(s, a, s') + γ E[R(s', A, S')] − E[R(s, A, S')] − γ E[R(S, A, S')]``
    with the expectations replaced by averages over the coverage samples. Potential shaping
    R + γΦ(s') − Φ(s) changes C(R) by a constant only, which the Pearson distance ignores.

    Args:
        samples: the reward evaluated as described in :class:`RewardSamples`.
        gamma: discount factor in [0, 1].

    Returns:
        The canonical rewards on the batch, shape [N].
    """
    g = _check_gamma(gamma)
    return (
        samples.batch
        + g * samples.next_coverage.mean(axis=1)
        - samples.current_coverage.mean(axis=1)
        - g * samples.coverage.mean()
    )


def _batched(x: np.ndarray, name: str, length: int | None = None) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim < 1 or arr.shape[0] < 1:
        raise DroidInputError(
            f"{name}: expected an array with a leading batch axis, got shape {arr.shape}"
        )
    if length is not None and arr.shape[0] != length:
        raise DroidInputError(f"{name}: expected leading dimension {length}, got shape {arr.shape}")
    return arr


def _call_reward(
    reward_fn: RewardFn, s: np.ndarray, a: np.ndarray, s2: np.ndarray, name: str
) -> np.ndarray:
    out = np.asarray(reward_fn(s, a, s2), dtype=float)
    if out.shape != (s.shape[0],):
        raise DroidInputError(
            f"{name}: expected the reward function to return shape [B] = [{s.shape[0]}], "
            f"got {out.shape}"
        )
    return out


def evaluate_reward_samples(
    reward_fn: RewardFn, transitions: Transitions, coverage: Transitions
) -> RewardSamples:
    """Evaluate a batched reward function where EPIC needs it.

    Args:
        reward_fn: ``reward_fn(states [B, ...], actions [B, ...], next_states [B, ...]) -> [B]``.
        transitions: (states [N, ...], actions [N, ...], next_states [N, ...]) drawn from D_T,
            e.g. the held-out demonstrations' transitions.
        coverage: (states [M, ...], actions [M, ...], next_states [M, ...]) with the three
            components drawn independently (S ~ D_S, A ~ D_A, S' ~ D_S); see
            :func:`independent_coverage`.

    Returns:
        The :class:`RewardSamples`. ``reward_fn`` is called on batches of N·M rows, so memory grows
        with N·M (e.g. N = 1000 transitions and M = 256 coverage samples).
    """
    s, a, s2 = (_batched(x, f"transitions[{i}]") for i, x in enumerate(transitions))
    n = s.shape[0]
    a = _batched(a, "transitions[1]", n)
    s2 = _batched(s2, "transitions[2]", n)
    cs, ca, cs2 = (_batched(x, f"coverage[{i}]") for i, x in enumerate(coverage))
    m = cs.shape[0]
    ca = _batched(ca, "coverage[1]", m)
    cs2 = _batched(cs2, "coverage[2]", m)

    batch = _call_reward(reward_fn, s, a, s2, "reward_fn")
    tiled_a = np.tile(ca, (n,) + (1,) * (ca.ndim - 1))
    tiled_s2 = np.tile(cs2, (n,) + (1,) * (cs2.ndim - 1))
    next_cov = _call_reward(reward_fn, np.repeat(s2, m, axis=0), tiled_a, tiled_s2, "reward_fn")
    curr_cov = _call_reward(reward_fn, np.repeat(s, m, axis=0), tiled_a, tiled_s2, "reward_fn")
    cov = _call_reward(reward_fn, cs, ca, cs2, "reward_fn")
    return RewardSamples(batch, next_cov.reshape(n, m), curr_cov.reshape(n, m), cov)


def independent_coverage(
    states: np.ndarray,
    actions: np.ndarray,
    next_states: np.ndarray | None = None,
    *,
    n_samples: int = 256,
    seed: int = 0,
) -> Transitions:
    """Coverage triples (S, A, S') with independently drawn components, for EPIC.

    Resamples, with replacement and independently for each component, the states (for S and for
    S'; from ``next_states`` too when given, as D_S is the pooled state distribution) and the
    actions: the product of the empirical marginals, Gleave et al.'s default coverage distribution.

    Args:
        states: states [N, ...]; actions: actions [N', ...]; next_states: optional [N'', ...].
        n_samples: M, the number of triples (>= 1).
        seed: seed of the resampling.

    Returns:
        (S [M, ...], A [M, ...], S' [M, ...]).
    """
    if not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise DroidInputError(f"n_samples: expected an integer >= 1, got {n_samples!r}")
    pool = _batched(states, "states")
    if next_states is not None:
        nxt = _batched(next_states, "next_states")
        if nxt.shape[1:] != pool.shape[1:]:
            raise DroidInputError(
                f"next_states: expected the state shape {pool.shape[1:]}, got {nxt.shape[1:]}"
            )
        pool = np.concatenate([pool, nxt], axis=0)
    acts = _batched(actions, "actions")
    rng = np.random.default_rng(seed)
    s_idx = rng.integers(0, pool.shape[0], n_samples)
    a_idx = rng.integers(0, acts.shape[0], n_samples)
    s2_idx = rng.integers(0, pool.shape[0], n_samples)
    return pool[s_idx], acts[a_idx], pool[s2_idx]


def epic_distance(
    learned: RewardSamples | RewardFn,
    true: RewardSamples | RewardFn,
    *,
    gamma: float,
    transitions: Transitions | None = None,
    coverage: Transitions | None = None,
) -> float:
    """EPIC pseudometric between two rewards (Gleave et al., 2021).

    ``D_EPIC = sqrt((1 − ρ) / 2)`` where ρ is the Pearson correlation, over the batch
    transitions, of the two canonically shaped rewards (:func:`epic_canonicalize`). It is 0 for
    rewards that differ only by potential shaping and positive rescaling, and 1 for a negated
    reward.

    Two ways to call it:

    * array-based — ``learned`` and ``true`` are :class:`RewardSamples` evaluated on the same
      batch and the same coverage samples (``transitions``/``coverage`` must then be None);
    * function-based — ``learned`` and ``true`` are batched reward functions
      ``f(states [B, ...], actions [B, ...], next_states [B, ...]) -> [B]`` and ``transitions``
      (the batch, N) and ``coverage`` (M independent triples, :func:`independent_coverage`) are
      given;
      they are evaluated with :func:`evaluate_reward_samples`.

    Args:
        learned: the learned reward (samples or function).
        true: the reference reward (samples or function).
        gamma: discount factor in [0, 1].
        transitions: the batch (function-based use only).
        coverage: the coverage triples (function-based use only).

    Returns:
        The distance in [0, 1]; NaN when either canonical reward is constant over the batch (e.g. a
        constant reward), where the Pearson correlation is undefined.
    """
    arrays_given = isinstance(learned, RewardSamples), isinstance(true, RewardSamples)
    if all(arrays_given):
        if transitions is not None or coverage is not None:
            raise DroidInputError(
                "transitions/coverage: expected None when learned and true are RewardSamples"
            )
        lhs, rhs = learned, true
    elif not any(arrays_given) and callable(learned) and callable(true):
        if transitions is None or coverage is None:
            raise DroidInputError(
                "transitions and coverage: expected (states, actions, next_states) tuples when "
                "learned and true are reward functions"
            )
        lhs = evaluate_reward_samples(learned, transitions, coverage)
        rhs = evaluate_reward_samples(true, transitions, coverage)
    else:
        raise DroidInputError(
            "learned and true: expected both RewardSamples or both reward functions "
            f"(got {type(learned).__name__} and {type(true).__name__})"
        )
    if lhs.batch.shape != rhs.batch.shape or lhs.coverage.shape != rhs.coverage.shape:
        raise DroidInputError(
            "learned and true: expected RewardSamples on the same N transitions and M coverage "
            "samples, "
            f"got N={lhs.batch.shape[0]}, M={lhs.coverage.shape[0]} and N={rhs.batch.shape[0]}, "
            f"M={rhs.coverage.shape[0]}"
        )
    c_learned = epic_canonicalize(lhs, gamma=gamma)
    c_true = epic_canonicalize(rhs, gamma=gamma)

    def _is_constant(c: np.ndarray, raw: RewardSamples) -> bool:
        # Relative test: canonicalising a constant reward leaves rounding noise, not exact zeros.
        scale = max(float(np.max(np.abs(c))), float(np.max(np.abs(raw.batch))), 1e-300)
        return float(np.std(c)) <= 1e-12 * scale

    if _is_constant(c_learned, lhs) or _is_constant(c_true, rhs):
        return float("nan")
    rho = float(np.clip(np.corrcoef(c_learned, c_true)[0, 1], -1.0, 1.0))
    return float(math.sqrt(max(0.0, (1.0 - rho) / 2.0)))
