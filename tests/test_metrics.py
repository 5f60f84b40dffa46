"""Metrics of droid_rl.evaluation.metrics on examples whose answers are known by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from droid_rl.errors import DroidInputError
from droid_rl.evaluation.metrics import (
    average_log_likelihood,
    final_distance,
    frechet_distance,
    hausdorff_distance,
    kde_kl_divergence,
    midpoint_distance,
)
from droid_rl.evaluation.reward_metrics import (
    RewardSamples,
    epic_canonicalize,
    epic_distance,
    evaluate_reward_samples,
    independent_coverage,
    reward_correlation,
)

# ------------------------------------------------------------------------------ Fréchet, Hausdorff


def _curve(n: int = 30, seed: int = 0) -> np.ndarray:
    """A wiggly planar curve in 3-D with z = 0, shape [n, 3]."""
    t = np.linspace(0.0, 2.0 * np.pi, n)
    rng = np.random.default_rng(seed)
    return np.column_stack([t, np.sin(t) + 0.1 * rng.standard_normal(n), np.zeros(n)])


def test_identical_trajectories_have_zero_distance() -> None:
    p = _curve()
    assert frechet_distance(p, p.copy()) == 0.0
    assert hausdorff_distance(p, p.copy()) == 0.0


@pytest.mark.parametrize("c", [0.5, 3.0])
def test_shift_perpendicular_to_the_curve_gives_the_shift(c: float) -> None:
    # Shifting along z moves every point off the z = 0 plane by exactly c, and no point of the
    # shifted curve is closer than c to any point of the original: both distances equal c.
    p = _curve()
    q = p + np.array([0.0, 0.0, c])
    assert frechet_distance(p, q) == pytest.approx(c, rel=1e-12)
    assert hausdorff_distance(p, q) == pytest.approx(c, rel=1e-12)


def test_frechet_respects_order_where_hausdorff_does_not() -> None:
    # The same three points traversed in opposite directions: as sets they coincide
    # (Hausdorff 0), but any coupling pairs the start (0,0) with (2,0) and the end likewise
    # (Fréchet 2).
    p = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    q = p[::-1]
    assert hausdorff_distance(p, q) == 0.0
    assert frechet_distance(p, q) == pytest.approx(2.0)


def test_frechet_hand_example_with_backtracking() -> None:
    # p goes 0 -> 2 -> 0 -> 2 on a line, q goes 0 -> 2. Hausdorff: same point set, 0. Fréchet: once
    # q reaches 2 it cannot come back, so p's return to 0 is coupled with q = 2 (or p's later 2 with
    # q = 0): the best coupling's worst pair is at distance 2.
    p = np.array([0.0, 2.0, 0.0, 2.0])
    q = np.array([0.0, 2.0])
    assert hausdorff_distance(p, q) == 0.0
    assert frechet_distance(p, q) == pytest.approx(2.0)


def test_frechet_hand_example_dynamic_programme() -> None:
    # p = (0, 3), q = (0, 1, 3) in 1-D. Couplings from (0,0) to (1,2):
    #   (0,0)(0,1)(1,2): max(0, 1, 0) = 1     <- best
    #   (0,0)(1,1)(1,2): max(0, 2, 0) = 2
    #   (0,0)(0,1)(0,2)(1,2): max(0, 1, 3, 0) = 3, and any path through (1,0) costs 3.
    assert frechet_distance([0.0, 3.0], [0.0, 1.0, 3.0]) == pytest.approx(1.0)
    # Directed Hausdorff: p->q is 0, q->p is 1 (the point 1 is 1 from 0).
    assert hausdorff_distance([0.0, 3.0], [0.0, 1.0, 3.0]) == pytest.approx(1.0)


def test_hausdorff_is_undirected_max() -> None:
    # p is a subset of q: p->q is 0, q->p is the distance of (5,0) to its nearest point of p, 4.
    p = np.array([[0.0, 0.0], [1.0, 0.0]])
    q = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]])
    assert hausdorff_distance(p, q) == pytest.approx(4.0)
    assert hausdorff_distance(q, p) == pytest.approx(4.0)


def test_frechet_single_points_and_one_against_many() -> None:
    assert frechet_distance([[0.0, 0.0]], [[3.0, 4.0]]) == pytest.approx(5.0)
    # One point against a sequence: every point must be coupled with it, so the max distance.
    assert frechet_distance([[0.0, 0.0]], [[1.0, 0.0], [0.0, 2.0]]) == pytest.approx(2.0)


@settings(max_examples=25, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 8), st.just(2)), elements=st.floats(-10, 10)),
    arrays(np.float64, st.tuples(st.integers(1, 8), st.just(2)), elements=st.floats(-10, 10)),
)
def test_frechet_bounds(p: np.ndarray, q: np.ndarray) -> None:
    # Fréchet >= Hausdorff (a coupling covers every point of both curves) and >= both endpoint
    # distances (they are always coupled); it is symmetric.
    f = frechet_distance(p, q)
    assert f >= hausdorff_distance(p, q) - 1e-9
    assert f >= np.linalg.norm(p[0] - q[0]) - 1e-9
    assert f >= np.linalg.norm(p[-1] - q[-1]) - 1e-9
    assert f == pytest.approx(frechet_distance(q, p))


def test_trajectory_metrics_reject_bad_input() -> None:
    with pytest.raises(DroidInputError, match="p"):
        frechet_distance(np.zeros((3, 2, 1)), np.zeros((3, 2)))
    with pytest.raises(DroidInputError, match="same point dimension"):
        frechet_distance(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(DroidInputError, match="finite"):
        hausdorff_distance([[0.0, np.nan]], [[0.0, 0.0]])
    with pytest.raises(DroidInputError, match="q"):
        hausdorff_distance([[0.0, 0.0]], np.zeros((0, 2)))


# ------------------------------------------------------------------------------------ KDE KL


def test_kl_of_identical_samples_is_zero() -> None:
    x = np.random.default_rng(1).standard_normal((200, 3))
    assert kde_kl_divergence(x, x.copy()) == 0.0


def test_kl_of_separated_distributions_is_large() -> None:
    rng = np.random.default_rng(2)
    p = rng.standard_normal((300, 2))
    q = rng.standard_normal((300, 2)) + np.array([10.0, 0.0])
    # True KL between N(0, I) and N((10, 0), I) is |Δμ|² / 2 = 50 nats. The shared-kernel estimate
    # is the KL of the two kernel-smoothed densities in pooled units (kernel width ~ pooled spread
    # / 3), so for far-apart sets it saturates below the truth; it must still stand far above the
    # estimate for two draws of one distribution.
    same = kde_kl_divergence(p, rng.standard_normal((300, 2)))
    separated = kde_kl_divergence(p, q)
    assert separated > 10.0 and separated > 20 * abs(same)


def test_kl_matches_gaussian_closed_form() -> None:
    # N(0,1) vs N(1,1): KL = 1/2 nat; KDE smoothing (Scott, n = 1500) shrinks it only slightly.
    rng = np.random.default_rng(3)
    p = rng.standard_normal(1500)
    q = rng.standard_normal(1500) + 1.0
    assert kde_kl_divergence(p, q) == pytest.approx(0.5, abs=0.12)


def test_kl_ignores_a_dimension_constant_in_both() -> None:
    # CartPole-like: a coordinate that never moves in either trajectory carries no divergence.
    rng = np.random.default_rng(4)
    p = rng.standard_normal((150, 2))
    q = rng.standard_normal((150, 2)) * 1.5 + 0.5
    const = np.full((150, 1), 7.0)
    reduced = kde_kl_divergence(p, q)
    padded = kde_kl_divergence(np.hstack([p, const]), np.hstack([q, const]))
    assert math.isfinite(padded)
    assert padded == pytest.approx(reduced, rel=1e-6)


def test_kl_degenerate_inputs_stay_finite_and_deterministic() -> None:
    rng = np.random.default_rng(5)
    q = rng.standard_normal((100, 4))
    few = rng.standard_normal((2, 4))  # fewer points than dimensions
    flat = np.column_stack([rng.standard_normal(50), np.zeros(50)])  # constant in P only
    wide = rng.standard_normal((50, 2))
    for p_states, q_states in [(few, q), (q, few), (flat, wide)]:
        value = kde_kl_divergence(p_states, q_states)
        assert math.isfinite(value)
        assert value == kde_kl_divergence(p_states, q_states)  # deterministic
    # A point mass in a direction where Q spreads has infinite true KL: the estimate is clearly > 0.
    assert kde_kl_divergence(flat, wide) > 0.5
    # Two copies of the same single state: the same distribution, KL 0.
    point = np.array([[1.0, 2.0], [1.0, 2.0]])
    assert kde_kl_divergence(point, point) == 0.0


def test_kl_rejects_bad_input() -> None:
    with pytest.raises(DroidInputError, match="p_states"):
        kde_kl_divergence(np.zeros((1, 2)), np.zeros((5, 2)))
    with pytest.raises(DroidInputError, match="finite"):
        kde_kl_divergence(np.array([[0.0], [np.nan]]), np.zeros((5, 1)))
    with pytest.raises(DroidInputError, match="bw_method"):
        kde_kl_divergence(np.zeros((5, 1)), np.zeros((5, 1)), bw_method=0.0)


def test_kl_of_a_displaced_tight_rollout_is_moderate_not_thousands_of_nats() -> None:
    # The expert wanders around x = -1; a steady rollout stays near x = 0 with a tiny spread. With a
    # per-set bandwidth the estimate explodes like (distance / rollout spread)^2; with one shared
    # kernel it stays on the scale of the separation in pooled standard deviations.
    rng = np.random.default_rng(0)
    expert = np.column_stack([-1 + 0.1 * rng.standard_normal(300), 0.05 * rng.standard_normal(300)])
    rollout = np.column_stack([0.003 * rng.standard_normal(300), 0.05 * rng.standard_normal(300)])
    value = kde_kl_divergence(expert, rollout)
    assert 1.0 < value < 100.0
    near = np.column_stack([-0.9 + 0.1 * rng.standard_normal(300), 0.05 * rng.standard_normal(300)])
    assert kde_kl_divergence(expert, near) < value  # and it still orders by distance


# ------------------------------------------------------------------------------ log-likelihood


@pytest.mark.parametrize("n_actions", [2, 5, 4096])
def test_uniform_policy_log_likelihood_is_minus_log_a(n_actions: int) -> None:
    t = 7
    actions = np.arange(t) % n_actions
    log_probs = np.full((t, n_actions), -math.log(n_actions))
    assert average_log_likelihood(log_probs, actions) == pytest.approx(-math.log(n_actions))
    probs = np.full((t, n_actions), 1.0 / n_actions)
    assert average_log_likelihood(probs, actions, kind="probs") == pytest.approx(
        -math.log(n_actions)
    )
    logits = np.full((t, n_actions), 3.7)
    assert average_log_likelihood(logits, actions, kind="logits") == pytest.approx(
        -math.log(n_actions)
    )


def test_log_likelihood_hand_example() -> None:
    probs = np.array([[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]])
    actions = np.array([0, 1, 1])
    expected = (math.log(0.5) + math.log(0.1) + math.log(0.8)) / 3
    assert average_log_likelihood(probs, actions, kind="probs") == pytest.approx(expected)
    assert average_log_likelihood(np.log(probs), actions) == pytest.approx(expected)


def test_log_likelihood_rejects_bad_input() -> None:
    lp = np.full((3, 2), -math.log(2))
    with pytest.raises(DroidInputError, match="actions"):
        average_log_likelihood(lp, np.array([0, 2, 1]))  # index out of range
    with pytest.raises(DroidInputError, match="actions"):
        average_log_likelihood(lp, np.array([0, 1]))  # wrong length
    with pytest.raises(DroidInputError, match="actions"):
        average_log_likelihood(lp, np.array([0.0, 0.5, 1.0]))  # not integers
    with pytest.raises(DroidInputError, match="logits"):
        average_log_likelihood(np.zeros((3, 2)), np.array([0, 1, 0]))  # not normalised
    with pytest.raises(DroidInputError, match="log_probs"):
        average_log_likelihood(np.array([[np.nan, 0.0]]), np.array([0]))
    with pytest.raises(DroidInputError, match="kind"):
        average_log_likelihood(lp, np.array([0, 1, 0]), kind="softmax")


# ----------------------------------------------------------------------------- Mars waypoints


def test_midpoint_and_final_distance_hand_examples() -> None:
    pred = np.array([[0.0, 0.0], [1.0, 1.0]])
    demo = np.array([[3.0, 4.0], [1.0, 1.0]])
    assert midpoint_distance(pred, demo) == pytest.approx(2.5)  # (5 + 0) / 2
    assert midpoint_distance(demo, demo) == 0.0
    assert midpoint_distance([1.0, 2.0], [4.0, 6.0]) == pytest.approx(5.0)  # one waypoint [2]
    assert final_distance([1.0, 1.0], [4.0, 5.0]) == pytest.approx(5.0)
    assert final_distance([2.0, 2.0], [2.0, 2.0]) == 0.0


def test_waypoint_metrics_reject_bad_input() -> None:
    with pytest.raises(DroidInputError, match="same shape"):
        midpoint_distance(np.zeros((2, 2)), np.zeros((3, 2)))
    with pytest.raises(DroidInputError, match="same shape"):
        final_distance([0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(DroidInputError, match="goal"):
        final_distance([0.0, 0.0], [np.nan, 0.0])


# ------------------------------------------------------------------------- reward correlation


def test_reward_correlation_known_values() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert reward_correlation(2.0 * x + 1.0, x) == pytest.approx(1.0)
    assert reward_correlation(-x, x) == pytest.approx(-1.0)
    # Spearman only sees ranks: a monotone but non-linear map is a perfect rank correlation,
    # whereas Pearson is below 1.
    assert reward_correlation(np.exp(3 * x), x, method="spearman") == pytest.approx(1.0)
    assert reward_correlation(np.exp(3 * x), x, method="pearson") < 0.95


def test_reward_correlation_constant_input_is_nan() -> None:
    assert math.isnan(reward_correlation(np.ones(4), np.arange(4.0)))
    assert math.isnan(reward_correlation(np.arange(4.0), np.ones(4), method="spearman"))


def test_reward_correlation_rejects_bad_input() -> None:
    with pytest.raises(DroidInputError, match="method"):
        reward_correlation(np.arange(3.0), np.arange(3.0), method="kendall")
    with pytest.raises(DroidInputError, match="same shape"):
        reward_correlation(np.arange(3.0), np.arange(4.0))
    with pytest.raises(DroidInputError, match="finite"):
        reward_correlation(np.array([1.0, np.nan, 2.0]), np.arange(3.0))


# ------------------------------------------------------------------------------------- EPIC

GAMMA = 0.9


def _true_reward(s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """A non-linear reward of (state [B, 2], discrete action [B], next state [B, 2])."""
    return np.sin(s[:, 0]) + 0.5 * a * s2[:, 1] - s2[:, 0] ** 2


def _potential(s: np.ndarray) -> np.ndarray:
    return 3.0 * np.cos(s[:, 0]) + s[:, 1] ** 3


@pytest.fixture(scope="module")
def epic_data() -> tuple:
    rng = np.random.default_rng(7)
    n = 200
    s = rng.standard_normal((n, 2))
    a = rng.integers(0, 3, n)
    s2 = s + 0.3 * rng.standard_normal((n, 2))
    coverage = independent_coverage(s, a, s2, n_samples=64, seed=1)
    return (s, a, s2), coverage


def test_epic_potential_shaping_gives_zero(epic_data: tuple) -> None:
    transitions, coverage = epic_data

    def shaped(s, a, s2):
        return _true_reward(s, a, s2) + GAMMA * _potential(s2) - _potential(s)

    d = epic_distance(shaped, _true_reward, gamma=GAMMA, transitions=transitions, coverage=coverage)
    assert d == pytest.approx(0.0, abs=1e-6)
    # ...whereas the raw rewards are far from perfectly correlated: shaping matters without C(R).
    raw = reward_correlation(shaped(*transitions), _true_reward(*transitions))
    assert raw < 0.9


def test_epic_positive_rescaling_gives_zero_and_negation_gives_one(epic_data: tuple) -> None:
    transitions, coverage = epic_data
    true = evaluate_reward_samples(_true_reward, transitions, coverage)
    scaled = evaluate_reward_samples(
        lambda s, a, s2: 4.0 * _true_reward(s, a, s2) + 2.0, transitions, coverage
    )
    negated = evaluate_reward_samples(
        lambda s, a, s2: -_true_reward(s, a, s2), transitions, coverage
    )
    assert epic_distance(scaled, true, gamma=GAMMA) == pytest.approx(0.0, abs=1e-6)
    assert epic_distance(negated, true, gamma=GAMMA) == pytest.approx(1.0, abs=1e-9)
    unrelated = evaluate_reward_samples(
        lambda s, a, s2: np.cos(3 * s[:, 1]) * a, transitions, coverage
    )
    assert 0.2 < epic_distance(unrelated, true, gamma=GAMMA) < 0.9


def test_epic_canonicalize_hand_example() -> None:
    # N = 2, M = 2 by hand: C = batch + γ mean(next_cov) − mean(curr_cov) − γ mean(cov).
    samples = RewardSamples(
        batch=np.array([1.0, 2.0]),
        next_coverage=np.array([[0.0, 2.0], [4.0, 4.0]]),
        current_coverage=np.array([[1.0, 1.0], [0.0, 6.0]]),
        coverage=np.array([1.0, 3.0]),
    )
    expected = np.array([1.0 + 0.5 * 1.0 - 1.0 - 0.5 * 2.0, 2.0 + 0.5 * 4.0 - 3.0 - 0.5 * 2.0])
    np.testing.assert_allclose(epic_canonicalize(samples, gamma=0.5), expected)


def test_epic_constant_reward_is_nan_and_bad_input_raises(epic_data: tuple) -> None:
    transitions, coverage = epic_data
    const = evaluate_reward_samples(
        lambda s, a, s2: np.full(s.shape[0], 2.5), transitions, coverage
    )
    true = evaluate_reward_samples(_true_reward, transitions, coverage)
    assert math.isnan(epic_distance(const, true, gamma=GAMMA))
    with pytest.raises(DroidInputError, match="gamma"):
        epic_distance(true, true, gamma=1.5)
    with pytest.raises(DroidInputError, match="transitions and coverage"):
        epic_distance(_true_reward, _true_reward, gamma=GAMMA)
    with pytest.raises(DroidInputError, match="next_coverage"):
        RewardSamples(np.zeros(3), np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(4))
    with pytest.raises(DroidInputError, match="reward function to return"):
        evaluate_reward_samples(lambda s, a, s2: np.zeros(1), transitions, coverage)
