"""Ceiling and floor reference policies, Experiment 3's validity check, CartPole coverage data."""

from __future__ import annotations

import numpy as np
import pytest

import envs  # noqa: F401
from droid_rl.data import make_demonstrations
from droid_rl.errors import DroidInputError
from droid_rl.evaluation.cartpole import HIGHER_IS_BETTER as CARTPOLE_HIGHER
from droid_rl.evaluation.cartpole import METRICS as CARTPOLE_METRICS
from droid_rl.evaluation.cartpole import episode_metrics
from droid_rl.evaluation.mars import HIGHER_IS_BETTER as MARS_HIGHER
from droid_rl.evaluation.mars import METRICS as MARS_METRICS
from droid_rl.evaluation.mars import sol_metrics
from droid_rl.evaluation.reference import CartPoleCeiling, MarsCeiling, UniformPolicy
from droid_rl.evaluation.validity import GOAL_TOLERANCE_M, experiment3_validity
from envs.cartpole import coverage_dataset, generate_coverage
from envs.cartpole import generate_demonstrations as cartpole_demos
from envs.cartpole.experts import planner_q
from envs.mars import generate_demonstrations as mars_demos
from envs.mars import generate_sols
from envs.mars.terrain import TerrainParams


def _means(rows, metrics):
    return {m: float(np.mean([r[m] for r in rows])) for m in metrics}


def _better(a, b, higher):
    return a > b if higher else a < b


def test_cartpole_ceiling_beats_the_floor_on_every_metric():
    data = cartpole_demos(n_train=4, n_heldout=8, n_demonstrators=4, seed=5, max_steps=60)
    demos = make_demonstrations(data["heldout"], n_actions=2)
    ceiling, floor = CartPoleCeiling(), UniformPolicy(2, seed=0)
    rows = {name: episode_metrics(p.act, p.log_probs, demos, data["initial_state"], max_steps=60)
            for name, p in {"ceiling": ceiling, "floor": floor}.items()}
    means = {k: _means(v, CARTPOLE_METRICS) for k, v in rows.items()}
    for m in CARTPOLE_METRICS:
        assert _better(means["ceiling"][m], means["floor"][m], CARTPOLE_HIGHER[m]), (m, means)
    # the ceiling's log-probabilities are the generating ones: its likelihood is the data's own
    assert means["floor"]["log_likelihood"] == pytest.approx(np.log(0.5))


def test_cartpole_ceiling_acts_greedily_on_the_experts_q():
    states = np.random.default_rng(0).uniform(-0.1, 0.1, size=(20, 4))
    who = np.arange(20) % 4
    ceiling = CartPoleCeiling()
    np.testing.assert_array_equal(ceiling.act(states, who), planner_q(states, who).argmax(-1))
    np.testing.assert_allclose(np.exp(ceiling.log_probs(states, who)).sum(-1), 1.0)


@pytest.fixture(scope="module")
def mars_small():
    sols = generate_sols(8, 2, seed=2, terrain_params=TerrainParams(shape=(96, 96), cell_size=1.0))
    data = mars_demos(sols)
    return sols, make_demonstrations(data["heldout"], n_actions=4096)


def test_mars_ceiling_beats_the_floor_on_every_metric(mars_small):
    sols, demos = mars_small
    policies = {"ceiling": MarsCeiling(sols), "floor": UniformPolicy(4096, seed=0)}
    means = {k: _means(sol_metrics(p.act, p.log_probs, demos, sols), MARS_METRICS) for k, p in policies.items()}
    for m in MARS_METRICS:
        assert _better(means["ceiling"][m], means["floor"][m], MARS_HIGHER[m]), (m, means)
    assert means["floor"]["log_likelihood"] == pytest.approx(-np.log(4096))


def test_mars_ceiling_names_an_unknown_sol(mars_small):
    sols, demos = mars_small
    state = demos["observation"][:1].numpy().copy()
    state[0, 0] += 7.0  # a start no sol has
    with pytest.raises(DroidInputError, match="state: no sol"):
        MarsCeiling(sols).act(state, np.zeros(1), demos["action_features"][:1].numpy())


# ---------------------------------------------------------------------------------------------
# Experiment 3's validity check, on constructed downstream learners
# ---------------------------------------------------------------------------------------------


def _downstream(follows_reward: bool):
    """A stand-in downstream learner: given a reward sign, the policy it would learn.

    One that follows its reward acts greedily on ``sign * Q_true`` (the demonstrators' own Q); one
    that ignores it returns the same policy whatever the reward (always push right)."""
    def learn(sign: float):
        if not follows_reward:
            return lambda obs, who: np.ones(len(obs), dtype=np.int64)
        return lambda obs, who: (sign * planner_q(obs, who)).argmax(-1)
    return learn


@pytest.mark.parametrize("follows", [True, False])
def test_validity_check_passes_only_when_the_learner_follows_the_reward(follows):
    data = cartpole_demos(n_train=4, n_heldout=12, n_demonstrators=4, seed=1, max_steps=60)
    demos = make_demonstrations(data["heldout"], n_actions=2)
    learn = _downstream(follows)
    uniform = UniformPolicy(2).log_probs
    rows = {s: episode_metrics(learn(s), uniform, demos, data["initial_state"], max_steps=60)
            for s in (1.0, -1.0)}
    check = experiment3_validity([r["true_return"] for r in rows[1.0]], [r["true_return"] for r in rows[-1.0]],
                                 demonstrator_return=[r["expert_true_return"] for r in rows[1.0]])
    assert check["valid"] is follows
    assert check["significant"] is follows
    assert check["n"] == 12


def test_validity_check_mars_needs_the_goal_on_ninety_percent_of_sols():
    rng = np.random.default_rng(0)
    better, worse = rng.normal(0, 1, 20), rng.normal(-5, 1, 20)
    reached = np.zeros(20)
    assert experiment3_validity(better, worse, final_distance=reached)["valid"]
    missed = reached.copy()
    missed[:3] = GOAL_TOLERANCE_M + 0.5  # 17 of 20 = 85 % reach the goal
    check = experiment3_validity(better, worse, final_distance=missed)
    assert check["significant"] and not check["absolute_ok"] and not check["valid"]
    assert check["achieved"] == pytest.approx(0.85)


def test_validity_check_bad_input_names_the_field():
    with pytest.raises(DroidInputError, match="negated_return"):
        experiment3_validity([1.0, 2.0], [1.0], final_distance=[0.0, 0.0])
    with pytest.raises(DroidInputError, match="exactly one"):
        experiment3_validity([1.0], [0.0])
    with pytest.raises(DroidInputError, match="true_return"):
        experiment3_validity([np.nan], [0.0], final_distance=[0.0])


# ---------------------------------------------------------------------------------------------
# CartPole coverage data
# ---------------------------------------------------------------------------------------------


def test_coverage_episodes_fail_sometimes_and_are_reproducible():
    data = cartpole_demos(n_train=8, n_heldout=4, seed=0, max_steps=100)
    assert not data["train"]["next/terminated"].any()  # the experts never fail here
    cover = coverage_dataset(data["train"], 12, 4, seed=1, max_steps=100, random_action_share=0.5)
    again = coverage_dataset(data["train"], 12, 4, seed=1, max_steps=100, random_action_share=0.5)
    assert all(np.array_equal(cover[k], again[k]) for k in cover)
    n_demo = len(data["train"]["action"])
    for k in cover:  # the demonstrations come first, unchanged
        np.testing.assert_array_equal(cover[k][:n_demo], data["train"][k])
    extra_eps = np.unique(cover["episode"][n_demo:])
    assert len(extra_eps) == 12 and extra_eps.min() > data["train"]["episode"].max()
    failed = cover["next/terminated"][n_demo:, 0].sum()
    assert 0 < failed < 12  # some perturbed episodes fail, not all
    make_demonstrations(cover, n_actions=2)  # and the whole set is valid demonstration data


def test_coverage_without_random_actions_is_the_experts_own_behaviour():
    a = generate_coverage(8, 4, seed=3, max_steps=50, random_action_share=0.0)
    assert not a["next/terminated"].any()
    with pytest.raises(ValueError, match="random_action_share"):
        generate_coverage(8, 4, seed=3, random_action_share=1.5)


# ---------------------------------------------------------------------------------------------
# Headroom: gap closed and whether a metric separates ceiling from floor
# ---------------------------------------------------------------------------------------------


def test_gap_closed_is_direction_free():
    from droid_rl.stats.headroom import gap_closed

    assert gap_closed(5.0, ceiling=10.0, floor=0.0) == pytest.approx(0.5)  # higher is better
    assert gap_closed(4.0, ceiling=2.0, floor=10.0) == pytest.approx(0.75)  # lower is better
    assert np.isnan(gap_closed(1.0, ceiling=3.0, floor=3.0))


def test_separates_only_when_the_ceiling_is_reliably_better():
    from droid_rl.stats.headroom import separates

    rng = np.random.default_rng(0)
    floor = rng.normal(0, 1, 30)
    assert separates(floor + 2, floor, higher_is_better=True)["separates"]
    assert not separates(floor + 2, floor, higher_is_better=False)["separates"]  # wrong direction
    d = rng.normal(0, 1, 15)
    symmetric = np.concatenate([d, -d])  # as much better as worse: no evidence either way
    assert not separates(floor + symmetric, floor, higher_is_better=True)["separates"]
    with pytest.raises(DroidInputError, match="ceiling, floor"):
        separates([1.0, 2.0], [1.0], higher_is_better=True)
