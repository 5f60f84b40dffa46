"""droid_rl.evaluation.shaping: path-return metrics of a Mars reward that potential shaping cannot
move (docs/findings/reward_shaping.md), on tiny held-out sols: invariance to shaping and scaling,
sensitivity to any other change, and the Q-implied reward's Bellman identity."""

from __future__ import annotations

import pytest

from droid_rl.evaluation import shaping


@pytest.fixture(scope="module")
def shaping_paths():
    """Tiny held-out Mars sols with 6 sampled midpoints each."""
    return shaping.sol_paths(*shaping_paths_inputs(), 6, seed=0)


def test_return_correlation_is_invariant_to_shaping_but_not_to_other_changes(shaping_paths):
    """A potential-shaped true reward (potential: distance to the goal, 0 at the terminal state) has
    a lower step r but a return r of 1 and the same demonstrated-path rank; a reward that differs
    otherwise does not reach 1."""
    import numpy as np

    from droid_rl.evaluation.metrics import reward_correlation
    from envs.mars.planners import true_reward

    paths = shaping_paths
    assert len(paths) >= 2 and all(p["f1"].shape == (6, 4096, p["f0"].shape[-1]) for p in paths)
    c = 0.5  # nats per metre, large next to the rewards' scale

    def true(s, f):
        return true_reward(f, s, 0)

    def shaped(s, f):
        # Φ(s) = c · distance to the goal (state[7]). After step 0 the rover stands at the chosen
        # waypoint a, at goal_distance_pct(a) · d_ref / 100 from the goal, with d_ref = s0's
        # distance.
        step, dist = s[:, 6:7], s[:, 7:8]
        phi_next = np.where(step == 0, c * f[..., 1] * dist / 100.0, 0.0)
        return true(s, f) + phi_next - c * dist

    def other_planner(s, f):
        return true_reward(f, s, 1)

    def corr(a, b):
        return shaping.return_correlation(
            shaping.reward_returns(a), shaping.reward_returns(b), paths
        )

    assert corr(true, true) == pytest.approx(1.0, abs=1e-9)
    assert corr(shaped, true) == pytest.approx(1.0, abs=1e-6)
    s0 = np.stack([p["s0"] for p in paths])
    f0 = np.stack([p["f0"] for p in paths])
    assert (
        reward_correlation(shaped(s0, f0).ravel(), true(s0, f0).ravel()) < 0.9
    )  # shaping hurts step r
    assert corr(lambda s, f: 3.0 * true(s, f) + 7.0, true) == pytest.approx(1.0, abs=1e-9)
    assert corr(other_planner, true) < 0.99
    assert corr(lambda s, f: -true(s, f), true) == pytest.approx(-1.0, abs=1e-9)
    # the demonstrated path's rank: the same under shaping, reversed under negation
    own = [p for p in paths if p["planner"] == 0]
    assert own
    rank = shaping.demonstrated_rank(shaping.reward_returns(true), own)
    assert shaping.demonstrated_rank(shaping.reward_returns(shaped), own) == pytest.approx(
        rank, abs=1e-3
    )
    assert shaping.demonstrated_rank(
        shaping.reward_returns(lambda s, f: -true(s, f)), own
    ) == pytest.approx(1.0 - rank, abs=0.02)
    assert rank > 0.9  # a near-optimal planner drives paths its own reward ranks high
    assert np.isnan(shaping.demonstrated_rank(shaping.reward_returns(true), []))


def test_q_implied_returns_follow_the_bellman_identity(shaping_paths):
    """``q_returns``: Q(s0, m) − E_π Q(s1(m), ·) + Q(s1(m), w), checked entry by entry on one
    path, and unchanged (up to one constant per sol) by adding any per-state constant to Q, as the
    policy is."""
    import numpy as np

    from envs.mars.planners import true_reward

    paths = shaping_paths

    def q(s, f):  # any function of (state, action features) serves as a Q here
        return true_reward(f, s, 0) + 0.1 * f[..., 2]

    def q_shifted(s, f):
        return q(s, f) + 3.0 * s[:, 7:8] - 2.0 * s[:, 6:7]

    path = paths[0]
    sampled, demo = shaping.q_returns(q)(path)
    q0, q1 = q(path["s0"][None], path["f0"][None])[0], q(path["s1"], path["f1"])
    k, w = 2, 1234
    pi = np.exp(q1[k] - q1[k].max())
    pi /= pi.sum()
    assert sampled[k, w] == pytest.approx(
        q0[path["m"][k]] - (pi * q1[k]).sum() + q1[k, w], rel=1e-6
    )
    s, f, a = path["demo_states"], path["demo_features"], path["demo_actions"]
    qd1 = q(s[1][None], f[1][None])[0]
    pd = np.exp(qd1 - qd1.max())
    pd /= pd.sum()
    assert demo == pytest.approx(
        q(s[0][None], f[0][None])[0][a[0]] - (pd * qd1).sum() + qd1[a[1]], rel=1e-6
    )

    ret, ret_shifted = shaping.q_returns(q), shaping.q_returns(q_shifted)
    assert shaping.return_correlation(ret_shifted, ret, paths) == pytest.approx(1.0, abs=1e-6)
    assert shaping.demonstrated_rank(ret_shifted, paths) == pytest.approx(
        shaping.demonstrated_rank(ret, paths), abs=1e-3
    )


def test_sol_recovery_is_the_per_sol_figure_and_shaping_cannot_move_it(shaping_paths):
    """``sol_recovery`` on one sol: 1 and the true reward's own rank for a potential-shaped copy
    of the true reward (the potential of the test above), below 1 for another planner's reward
    (which shares the task part, so not far below) and −1 for the negated one;
    ``iter_sol_paths`` gives exactly ``sol_paths``' draws."""
    import numpy as np

    from envs.mars.planners import true_reward

    c = 0.5

    def true(s, f):
        return true_reward(f, s, 0)

    def shaped(s, f):
        step, dist = s[:, 6:7], s[:, 7:8]
        return true(s, f) + np.where(step == 0, c * f[..., 1] * dist / 100.0, 0.0) - c * dist

    truth = shaping.reward_returns(true)
    for path in shaping_paths:
        own = shaping.sol_recovery(truth, truth, path)
        moved = shaping.sol_recovery(shaping.reward_returns(shaped), truth, path)
        assert own["return_r"] == pytest.approx(1.0, abs=1e-9)
        assert moved["return_r"] == pytest.approx(1.0, abs=1e-6)
        assert moved["demo_rank"] == pytest.approx(own["demo_rank"], abs=1e-3)
        other = shaping.sol_recovery(shaping.reward_returns(lambda s, f: true_reward(f, s, 1)),
                                     truth, path)
        assert other["return_r"] < 1.0 - 1e-3
        negated = shaping.sol_recovery(shaping.reward_returns(lambda s, f: -true(s, f)), truth, path)
        assert negated["return_r"] == pytest.approx(-1.0, abs=1e-9)
    # the same sols, midpoints and states as sol_paths draws
    again = list(shaping.iter_sol_paths(*shaping_paths_inputs(), 6, seed=0))
    assert [p["sol"] for p in again] == [p["sol"] for p in shaping_paths]
    for a, b in zip(again, shaping_paths):
        assert np.array_equal(a["m"], b["m"]) and np.array_equal(a["s1"], b["s1"])


def shaping_paths_inputs():
    """The held-out demonstrations and sols of the ``shaping_paths`` fixture."""
    from droid_rl.data import make_demonstrations
    from envs.mars import generate_demonstrations, generate_sols
    from envs.mars.grid import N_ACTIONS

    sols = generate_sols(10, 2, 0)
    heldout = make_demonstrations(
        generate_demonstrations(sols)["heldout"], n_actions=N_ACTIONS, n_demonstrators=2
    )
    return heldout, sols


def test_q_returns_read_the_methods_own_next_value_and_discount(shaping_paths):
    """With a method's own reading (here the soft value) and discount, ``q_returns`` is
    ``Q(s0, m) − γ V(s1(m)) + Q(s1(m), w)`` entry by entry, and the demonstrated path's return
    likewise; without them it is the expected value at γ = 1 (the reading above)."""
    import numpy as np
    from scipy.special import logsumexp

    from envs.mars.planners import true_reward

    def q(s, f):
        return true_reward(f, s, 0) + 0.1 * f[..., 2]

    def soft(x):
        return logsumexp(x, axis=-1)

    gamma = 0.9
    path = shaping_paths[1]
    sampled, demo = shaping.q_returns(q, next_value=soft, gamma=gamma)(path)
    q0, q1 = q(path["s0"][None], path["f0"][None])[0], q(path["s1"], path["f1"])
    k, w = 3, 77
    assert sampled[k, w] == pytest.approx(q0[path["m"][k]] - gamma * soft(q1[k]) + q1[k, w], rel=1e-9)
    s, f, a = path["demo_states"], path["demo_features"], path["demo_actions"]
    qd = q(s, f)
    assert demo == pytest.approx(qd[0, a[0]] - gamma * soft(qd[1]) + qd[1, a[1]], rel=1e-9)
    plain = shaping.q_returns(q)(path)[0]
    assert not np.allclose(plain, sampled)
