"""Reward recovery (docs/protocol.md): how close a learned reward is to the true one, which our
domains know. numpy arrays in, Python floats out.

- :func:`reward_correlation`: Pearson (or Spearman) correlation of the two rewards at the same
  (state, action) points;
- the EPIC pseudometric (Gleave et al., 2021): :func:`epic_distance`, from the canonicalised
  rewards (:func:`epic_canonicalize`) of :class:`RewardSamples` evaluated by
  :func:`evaluate_reward_samples` on coverage triples drawn by :func:`independent_coverage`.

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
from scipy import stats

from droid_rl.errors import DroidInputError
from droid_rl.validation import finite_vector

__all__ = [
    "RewardSamples",
    "epic_canonicalize",
    "epic_distance",
    "evaluate_reward_samples",
    "independent_coverage",
    "reward_correlation",
]

# A reward function for EPIC, batched:
# (states [B, ...], actions [B, ...], next_states [B, ...]) -> rewards [B].
RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
# (states [N, ...], actions [N, ...], next_states [N, ...]); discrete actions may be [N].
Transitions = tuple[np.ndarray, np.ndarray, np.ndarray]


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
