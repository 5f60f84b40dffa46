"""Synthetic rover planners: ground-truth reward parts, soft-optimal Q, and heterogeneity."""

import numpy as np
import pytest
from scipy.special import logsumexp, softmax

from envs.errors import EnvInputError
from envs.mars import (
    FEATURE_NAMES,
    GAMMA,
    LOOKAHEAD,
    PLANNERS,
    FeatureCache,
    TerrainParams,
    action_features,
    build_grid,
    default_planners,
    demonstrate,
    generate_terrain,
    occlude,
    soft_q0,
    true_reward,
)

I = {n: i for i, n in enumerate(FEATURE_NAMES)}
P = TerrainParams(shape=(80, 80), cell_size=1.0)


def _sol(seed, start=(12.0, 14.0), goal=(66.0, 62.0)):
    full = generate_terrain(seed, P)
    g0 = build_grid(full)
    s, g = g0.xy[g0.nearest_action(start)], g0.xy[g0.nearest_action(goal)]
    t = occlude(full, s)
    return t, build_grid(t), s, g


@pytest.fixture(scope="module")
def sols():
    return [_sol(1), _sol(2, (60.0, 10.0), (15.0, 70.0)), _sol(3, (40.0, 5.0), (45.0, 75.0))]


def test_reward_parts_add_up_and_respect_step():
    rng = np.random.default_rng(0)
    f = rng.uniform(0, 50, (3, 4096, len(FEATURE_NAMES))).astype(np.float32)
    s = np.zeros((3, 9), np.float32)
    s[1, 6] = 1
    for k in range(len(PLANNERS)):
        tot = true_reward(f, s, k)
        assert tot.shape == (3, 4096)
        parts = true_reward(f, s, k, "task") + true_reward(f, s, k, "strategy")
        np.testing.assert_allclose(tot, parts, rtol=1e-5, atol=1e-4)
    task = true_reward(f, s, 0, "task")
    # Only the last decision pays for the end waypoint's distance to the goal.
    f2 = f.copy()
    f2[..., I["goal_distance_pct"]] += 10
    d = true_reward(f2, s, 0, "task") - task
    assert np.allclose(d[0], 0) and np.all(d[1] < 0)
    # Strategy weights are costs: more of any safety feature never raises the reward.
    for k in range(len(PLANNERS)):
        f3 = f + 1.0
        f3[..., :2] = f[..., :2]
        assert np.all(true_reward(f3, s, k, "strategy") <= true_reward(f, s, k, "strategy") + 1e-4)
    torch = pytest.importorskip("torch")
    tt = true_reward(torch.as_tensor(f), torch.as_tensor(s), 3)
    np.testing.assert_allclose(tt.numpy(), true_reward(f, s, 3), rtol=1e-5, atol=1e-4)


def test_bad_reward_input():
    f = np.zeros((4096, len(FEATURE_NAMES)), np.float32)
    s = np.zeros(9, np.float32)
    with pytest.raises(EnvInputError):
        true_reward(f, s, 99)
    with pytest.raises(EnvInputError):
        true_reward(f, s, 0, part="bonus")
    with pytest.raises(EnvInputError):
        true_reward(f[:, :5], s, 0)


def test_planners_are_distinct_and_more_can_be_made():
    w = np.stack([p.strategy_weights() for p in PLANNERS])
    assert len(PLANNERS) == 8 and (w >= 0).all()
    assert len({tuple(r) for r in w}) == 8
    # Each emphasises a different feature (different argmax of the weights), bar "direct".
    emph = {int(np.argmax(r)) for r in w if r.any()}
    assert len(emph) >= 5
    assert len(default_planners(11)) == 11 and default_planners(3) == PLANNERS[:3]


def test_soft_q_is_exact_for_top_k_and_a_lower_bound_elsewhere(sols):
    t, grid, s, g = sols[0]
    cache = FeatureCache()
    sq = soft_q0(t, s, g, 1, grid=grid, top_k=6, cache=cache)
    assert sq.exact.sum() == 6
    ref = float(np.hypot(*(g - s)))
    s1 = sq.state0.copy()
    s1[6] = 1
    rng = np.random.default_rng(0)
    for m in list(np.flatnonzero(sq.exact)[:2]) + list(rng.choice(np.flatnonzero(~sq.exact), 3)):
        f1 = action_features(t, grid.xy[m], g, grid=grid, ref_distance=ref, cache=cache)
        v = logsumexp(true_reward(f1, s1, 1).astype(np.float64))
        if sq.exact[m]:
            assert sq.v1[m] == pytest.approx(v, rel=1e-9, abs=1e-9)
        else:
            assert sq.v1[m] <= v + 1e-4
    np.testing.assert_allclose(sq.q0, sq.r0 + GAMMA * sq.v1)


def test_demonstration_reaches_goal_region_and_is_reproducible(sols):
    t, grid, s, g = sols[0]
    d1 = demonstrate(t, s, g, 0, rng=3, grid=grid, top_k=8)
    d2 = demonstrate(t, s, g, 0, rng=3, grid=grid, top_k=8)
    assert np.array_equal(d1.actions, d2.actions)
    assert d1.states[:, 6].tolist() == [0, 1, 2]
    assert np.allclose(d1.waypoints[0], s)
    # The end waypoint is the planner's Boltzmann choice at step 1: near the goal.
    assert np.hypot(*(d1.waypoints[2] - g)) < 0.15 * np.hypot(*(g - s))
    probs = softmax(d1.q[1])
    assert probs[grid.nearest_action(g)] == probs.max()


def test_planners_differ_more_between_than_within(sols):
    """Chosen midpoints' path features: between-planner spread exceeds within-planner spread
    (a PERMANOVA-style pseudo-F per sol, planners as groups, Boltzmann draws as samples)."""
    cache = FeatureCache()
    cols = [I[n] for n in FEATURE_NAMES if n.startswith("seg1") or n == "turn_deg"]
    f_stats, expect = [], {}
    for j, (t, grid, s, g) in enumerate(sols):
        groups = []
        for k in range(len(PLANNERS)):
            sq = soft_q0(t, s, g, k, grid=grid, top_k=8, cache=cache)
            p = softmax(sq.q0)
            draws = np.random.default_rng(k).choice(4096, 12, p=p)
            groups.append(sq.features0[draws][:, cols])
            expect[(j, k)] = p @ sq.features0.astype(np.float64)
        x = np.concatenate(groups)
        scale = x.std(axis=0) + 1e-6
        groups = [gk / scale for gk in groups]
        grand = np.concatenate(groups).mean(axis=0)
        ssb = sum(len(gk) * np.sum((gk.mean(0) - grand) ** 2) for gk in groups)
        ssw = sum(np.sum((gk - gk.mean(0)) ** 2) for gk in groups)
        n, k = sum(len(gk) for gk in groups), len(groups)
        f_stats.append((ssb / (k - 1)) / (ssw / (n - k)))
    assert min(f_stats) > 2.0, f_stats
    # Each specialist is, in expectation, better on its own concern than the "direct" planner.
    direct = 5
    # (A segment feature as the planners weigh it: segment 1 plus half the look-ahead segment 2.)
    def cost(e, feat):
        if feat == "turn_deg":
            return e[I[feat]]
        return e[I["seg1_" + feat]] + LOOKAHEAD * e[I["seg2_" + feat]]

    for k, feat in [(0, "unknown_pct"), (1, "roughness_mean_deg"), (2, "pitch_max_deg"),
                    (3, "roll_max_deg"), (4, "turn_deg")]:
        mine = np.mean([cost(expect[(j, k)], feat) for j in range(len(sols))])
        theirs = np.mean([cost(expect[(j, direct)], feat) for j in range(len(sols))])
        assert mine < theirs, (PLANNERS[k].name, feat, mine, theirs)
