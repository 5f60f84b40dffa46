"""Tests of the heterogeneous Lunar Lander domain (envs.lunarlander)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import scipy.stats
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers droid/HeteroLunarLander-v0)
from envs.cartpole import generate_demonstrations as cartpole_demonstrations
from envs.errors import EnvInputError
from envs.lunarlander import (
    N_PILOTS,
    SCHEMA_KEYS,
    HeteroLunarLanderEnv,
    action_probabilities,
    coverage_dataset,
    generate_demonstrations,
    true_reward,
)
from envs.lunarlander.measure import fly, reward_matrix
from envs.lunarlander.pilots import LANDING_BONUS, landed, potential, sample_actions

ENV_ID = "droid/HeteroLunarLander-v0"


@pytest.fixture(scope="module")
def small_data() -> dict:
    # 8 train / 4 held-out episodes of <= 120 steps: every schema check, in about 0.2 s.
    return generate_demonstrations(n_train=8, n_heldout=4, seed=3, max_steps=120)


@pytest.fixture(scope="module")
def flown() -> dict[str, np.ndarray]:
    """20 full episodes per pilot from common reset seeds (about 1.5 s)."""
    return fly(20, seed=0)[0]


def _all(data: dict) -> dict[str, np.ndarray]:
    return {k: np.concatenate([data["train"][k], data["heldout"][k]]) for k in SCHEMA_KEYS}


# --- environment -----------------------------------------------------------------------------


@pytest.mark.parametrize("reward_pilot", [None, 3])
def test_check_env_passes(reward_pilot):
    check_env(HeteroLunarLanderEnv(reward_pilot=reward_pilot), skip_render_check=True)


def test_registered_with_the_time_limit():
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 1000
    assert env.action_space.n == 4 and env.observation_space.shape == (8,)


def test_seeded_resets_and_episodes_repeat_bitwise():
    def episode(seed: int) -> np.ndarray:
        env = HeteroLunarLanderEnv()
        obs = [env.reset(seed=seed)[0]]
        actions = np.random.default_rng(0).integers(0, 4, size=60)
        for a in actions:
            obs.append(env.step(int(a))[0])
        return np.stack(obs)

    first, again, other = episode(11), episode(11), episode(12)
    assert first.tobytes() == again.tobytes()
    assert not np.array_equal(first[0], other[0])


def test_pilot_reward_is_true_reward_and_outcome_is_named():
    env = HeteroLunarLanderEnv(reward_pilot=1)
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(1)
    for _ in range(1000):  # LunarLander-v3's time limit
        a = int(sample_actions(action_probabilities(obs[None], 1), rng)[0])
        nxt, r, term, _, info = env.step(a)
        expected = true_reward(obs[None], np.array([a]), nxt[None], np.array([term]), 1)[0]
        assert r == expected
        assert r == info["task_reward"] + info["strategy_reward"]
        obs = nxt
        if term:
            break
    assert term and info["outcome"] in {"landed", "rest_off_pad", "crashed", "out_of_bounds"}
    env.reset(seed=4, options={"pilot": None})
    assert "task_reward" not in env.step(0)[4]


def test_bad_inputs_raise_env_input_error():
    with pytest.raises(EnvInputError, match="pilot"):
        HeteroLunarLanderEnv(reward_pilot=N_PILOTS)
    with pytest.raises(EnvInputError, match="reset options"):
        HeteroLunarLanderEnv().reset(options={"initial_state": [0] * 8})
    with pytest.raises(EnvInputError, match="shape"):
        action_probabilities(np.zeros((3, 7)), 0)
    with pytest.raises(EnvInputError, match="n_demonstrators"):
        generate_demonstrations(n_demonstrators=5)


# --- pilots and rewards -----------------------------------------------------------------------


def test_action_probabilities_are_distributions_and_sampling_follows_them(small_data):
    obs = _all(small_data)["observation"]
    for pilot in range(N_PILOTS):
        probs = action_probabilities(obs, pilot)
        assert probs.shape == (obs.shape[0], 4)
        np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    # Sampling: 3 states, 4000 draws each; a chi-square goodness-of-fit test per state.
    rng = np.random.default_rng(5)
    picks = obs[[10, 200, 400]]
    probs = action_probabilities(picks, 2)
    for p in probs:
        draws = sample_actions(np.repeat(p[None], 4000, axis=0), rng)
        counts = np.bincount(draws, minlength=4)
        keep = p * 4000 >= 5  # the chi-square approximation needs expected counts >= 5
        assert counts[~keep].sum() <= 10
        if keep.sum() >= 2:
            expected = p[keep] * 4000 * counts[keep].sum() / (p[keep] * 4000).sum()
            assert scipy.stats.chisquare(counts[keep], expected).pvalue > 1e-3
    # The pilots really are stochastic: the most likely action is not a sure thing on average.
    assert 0.6 < action_probabilities(obs, 0).max(axis=1).mean() < 0.99


def test_total_reward_is_task_plus_strategy(small_data):
    d = _all(small_data)
    args = (d["observation"], d["action"], d["next/observation"], d["next/terminated"])
    task = true_reward(*args, 0, part="task")
    for pilot in range(N_PILOTS):
        total = true_reward(*args, pilot)
        strat = true_reward(*args, pilot, part="strategy")
        np.testing.assert_allclose(total, task + strat, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(true_reward(*args, pilot, part="task"), task)
    per_row = true_reward(*args, d["demonstrator"])
    own = np.select([d["demonstrator"] == i for i in range(N_PILOTS)],
                    [true_reward(*args, i) for i in range(N_PILOTS)])
    np.testing.assert_array_equal(per_row, own)


def test_landing_earns_the_bonus(flown):
    end = flown["next/terminated"][:, 0]
    down = landed(flown["next/observation"], end)
    assert down.sum() >= 0.8 * 4 * 20  # the pilots land most of the time
    args = (flown["observation"], flown["action"], flown["next/observation"], end)
    task = true_reward(*args, 0, part="task")
    shaping = potential(flown["next/observation"]) - potential(flown["observation"])
    assert np.all(task[down] - shaping[down] >= LANDING_BONUS - 0.3)


def test_each_pilot_scores_best_on_its_own_reward(flown):
    mean, _ = reward_matrix(flown)
    assert np.array_equal(mean.argmax(axis=1), np.arange(N_PILOTS)), np.round(mean, 1)


# --- data -------------------------------------------------------------------------------------


def test_generator_repeats_bitwise_and_differs_across_seeds(small_data):
    again = generate_demonstrations(n_train=8, n_heldout=4, seed=3, max_steps=120)
    other = generate_demonstrations(n_train=8, n_heldout=4, seed=4, max_steps=120)
    for split in ("train", "heldout"):
        for k in SCHEMA_KEYS:
            assert small_data[split][k].tobytes() == again[split][k].tobytes(), (split, k)
    assert small_data["reset_seed"] == again["reset_seed"]
    assert small_data["reset_seed"] != other["reset_seed"]
    assert not np.array_equal(small_data["train"]["observation"][:50],
                              other["train"]["observation"][:50])


def test_schema_matches_cartpole(small_data):
    cart = cartpole_demonstrations(n_train=4, n_heldout=4, seed=0, max_steps=5)["train"]
    for split in ("train", "heldout"):
        arrays = small_data[split]
        assert tuple(arrays) == SCHEMA_KEYS == tuple(cart)
        t = arrays["step"].shape[0]
        for k in SCHEMA_KEYS:
            assert arrays[k].dtype == cart[k].dtype, k
            assert arrays[k].shape[0] == t and arrays[k].ndim == cart[k].ndim, k
        assert arrays["observation"].shape == (t, 8)
    d = _all(small_data)
    assert set(np.unique(d["demonstrator"])) == set(range(N_PILOTS))
    # Round robin, and each episode's steps consecutive from 0.
    for e in np.unique(d["episode"]):
        m = d["episode"] == e
        assert np.array_equal(d["step"][m], np.arange(m.sum()))
        assert np.all(d["demonstrator"][m] == e % N_PILOTS)
        assert d["next/done"][m][-1, 0] and not d["next/done"][m][:-1].any()


def test_reset_seed_replays_an_episode_bitwise(small_data):
    d = small_data["train"]
    for e in (0, 3):
        m = d["episode"] == e
        env = HeteroLunarLanderEnv()
        obs, _ = env.reset(seed=small_data["reset_seed"][e])
        assert obs.tobytes() == d["observation"][m][0].tobytes()
        replayed = [env.step(int(a))[0] for a in d["action"][m]]
        assert np.stack(replayed).tobytes() == d["next/observation"][m].tobytes()


def test_coverage_follows_the_demonstrations_with_more_failures(small_data):
    demos = small_data["train"]
    full = coverage_dataset(demos, n_episodes=8, n_demonstrators=4, seed=9, max_steps=300,
                            random_action_share=0.5)
    extra = {k: v[demos["step"].size:] for k, v in full.items()}
    assert extra["episode"].min() == demos["episode"].max() + 1
    assert set(np.unique(extra["demonstrator"])) == set(range(N_PILOTS))
    # Half the actions random: each episode's actions are far from the pilots' own choice.
    probs = action_probabilities(extra["observation"], extra["demonstrator"])
    own = probs[np.arange(probs.shape[0]), extra["action"]]
    demo_probs = action_probabilities(demos["observation"], demos["demonstrator"])
    demo_own = demo_probs[np.arange(demo_probs.shape[0]), demos["action"]]
    assert own.mean() < demo_own.mean() - 0.1
