"""Tests of the heterogeneous CartPole domain (envs.cartpole)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers droid/HeteroCartPole-v0)
from envs.cartpole import (
    DEFAULT_DEMONSTRATORS,
    SCHEMA_KEYS,
    TERMINATION_REWARD,
    HeteroCartPoleEnv,
    action_probabilities,
    dynamics_step,
    generate_demonstrations,
    get_demonstrator,
    initial_states,
    planner_q,
    true_reward,
)
from envs.cartpole.dataset import rollout_experts, sample_initial_states
from envs.cartpole.experts import sample_actions
from envs.errors import EnvInputError

ENV_ID = "droid/HeteroCartPole-v0"


@pytest.fixture(scope="module")
def small_data() -> dict:
    # 8 train / 4 held-out episodes of <= 30 steps: enough for every schema check, fast.
    return generate_demonstrations(n_train=8, n_heldout=4, n_demonstrators=4, seed=3, max_steps=30)


@pytest.fixture(scope="module")
def expert_stats() -> dict[int, dict[str, np.ndarray]]:
    """Per-demonstrator episode statistics of 3 expert episodes of 300 steps (6 s) each."""
    rng = np.random.default_rng(11)
    dem = np.repeat(np.arange(4), 3)
    episodes = rollout_experts(sample_initial_states(dem.size, rng), dem, rng, max_steps=300)
    stats = {}
    for d in range(4):
        eps = [ep for ep, k in zip(episodes, dem) if k == d]
        # Skip the first 2 s: the cart needs time to travel to its preferred position.
        stats[d] = {
            "length": np.array([len(ep["actions"]) - 1 for ep in eps]),
            "mean_x": np.array([ep["states"][100:, 0].mean() for ep in eps]),
            "rms_omega": np.array([np.sqrt(np.mean(ep["states"][100:, 3] ** 2)) for ep in eps]),
        }
    return stats


# --- environment -----------------------------------------------------------------------------


@pytest.mark.parametrize("demonstrator", [None, 2])
def test_gymnasium_check_env(demonstrator):
    env = HeteroCartPoleEnv(demonstrator=demonstrator)
    check_env(env, skip_render_check=True)  # raises on any API violation


def test_torchrl_check_env_specs_and_reward():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(ENV_ID, demonstrator=1)
    check_env_specs(env)
    td = env.rollout(20)
    obs = td["observation"].double().numpy()
    act = td["action"].argmax(-1).numpy() if td["action"].ndim == 2 else td["action"].numpy()
    # The reward of the torchrl rollout is demonstrator 1's ground truth at the (float32) states.
    expected = true_reward(obs, 1)[np.arange(len(act)), act]
    np.testing.assert_allclose(td["next", "reward"].numpy().ravel(), expected, atol=1e-4)


def test_truncation_after_max_episode_steps():
    env = HeteroCartPoleEnv(max_episode_steps=5)
    env.reset(seed=0)
    flags = [env.step(t % 2)[3] for t in range(5)]
    assert flags == [False, False, False, False, True]
    made = gym.make(ENV_ID)
    assert made.spec.max_episode_steps == 500 and made.unwrapped.max_episode_steps is None


def test_the_registered_time_limit_is_the_only_one():
    # gym.make's max_episode_steps replaces the registered 500; the env keeps no second limit
    env = gym.make(ENV_ID, max_episode_steps=3)
    assert env.spec.max_episode_steps == 3 and env.unwrapped.max_episode_steps is None
    env.reset(seed=0, options={"initial_state": [0.0, 0.0, 0.0, 0.0]})
    assert [env.step(t % 2)[3] for t in range(3)] == [False, False, True]


def test_reset_to_initial_state_reproduces_it():
    state = np.array([0.3, -0.2, 0.05, 0.1])
    env = HeteroCartPoleEnv()
    obs, _ = env.reset(seed=1, options={"initial_state": state})
    np.testing.assert_array_equal(env.state, state)
    np.testing.assert_array_equal(obs, state.astype(np.float32))
    # Different seeds, same start and actions: same trajectory.
    other = HeteroCartPoleEnv(initial_state=state)
    other.reset(seed=99)
    for a in [1, 0, 0, 1, 1]:
        assert np.array_equal(env.step(a)[0], other.step(a)[0])
    # Without the option the usual uniform(-0.05, 0.05) reset is back.
    obs, _ = env.reset(seed=1)
    assert np.all(np.abs(obs) <= 0.05) and not np.allclose(obs, state)


def test_dynamics_equal_gymnasium_cartpole_v1():
    rng = np.random.default_rng(0)
    states = rng.uniform(-1, 1, size=(200, 4)) * [2.0, 2.0, 0.2, 2.0]
    actions = rng.integers(0, 2, size=200)
    ref = gym.make("CartPole-v1").unwrapped
    ours = HeteroCartPoleEnv()
    ours.reset(seed=0)
    batch_next, batch_term = dynamics_step(states, actions)
    for s, a, bn, bt in zip(states, actions, batch_next, batch_term):
        ref.reset(seed=0)
        ref.state = s.copy()
        ours.reset(options={"initial_state": s})
        ref_obs, _, ref_term, _, _ = ref.step(int(a))
        obs, _, term, _, _ = ours.step(int(a))
        np.testing.assert_array_equal(obs, ref_obs)
        np.testing.assert_array_equal(ours.state, ref.state)
        np.testing.assert_array_equal(bn, ref.state)  # vectorised dynamics: bit for bit
        assert term == ref_term == bt
    assert batch_term.any() and not batch_term.all()  # both branches exercised


def test_env_reward_is_demonstrator_true_reward():
    env = HeteroCartPoleEnv()
    s = np.array([0.4, 0.1, -0.03, 0.2])
    env.reset(options={"initial_state": s})
    assert env.step(1)[1] == 1.0  # default CartPole reward
    env.reset(options={"initial_state": s, "demonstrator": 3})
    assert env.step(0)[1] == pytest.approx(true_reward(s[None], 3)[0, 0], abs=1e-12)


# --- ground-truth rewards --------------------------------------------------------------------


def test_true_reward_total_is_task_plus_strategy():
    rng = np.random.default_rng(5)
    states = rng.uniform(-1, 1, size=(64, 4)) * [2.4, 2.0, 0.25, 3.0]
    task = true_reward(states, 0, part="task")
    assert task.shape == (64, 2)
    for d in range(6):  # includes generated ids beyond the default four
        total = true_reward(states, d)
        np.testing.assert_allclose(total, task + true_reward(states, d, part="strategy"))
        np.testing.assert_array_equal(true_reward(states, d, part="task"), task)
    # Strategies do differ between demonstrators.
    assert not np.allclose(true_reward(states, 0), true_reward(states, 2))


def test_true_reward_hand_example():
    # s = (0, 0, 0, 0.5 rad/s). One Euler step: theta' = 0.02 * 0.5 = 0.01 rad, x' = 0, and at
    # theta = 0 the pole's angular acceleration is -+ (10 / 1.1) / (0.5 (4/3 - 0.1/1.1)), so
    # theta_dot' = 0.5 + 12/41 (push left) or 0.5 - 12/41 (push right).
    s = np.array([[0.0, 0.0, 0.0, 0.5]])
    theta_max = math.pi / 15  # 12 degrees
    task = 1 - (0.01 / theta_max) ** 2
    omega = np.array([0.5 + 12 / 41, 0.5 - 12 / 41])
    # Demonstrator 1 (centre): x_pref = 0, w_x = 1, w_omega = 0.5.
    np.testing.assert_allclose(true_reward(s, 1)[0], task - 0.5 * omega**2, rtol=1e-12)
    np.testing.assert_allclose(true_reward(s, 1)[0], [0.68354716, 0.97623009], atol=1e-8)
    # Demonstrator 0 (left): adds -1 * ((0 - (-1)) / 2.4)^2.
    np.testing.assert_allclose(
        true_reward(s, 0, part="strategy")[0], -(1 / 2.4) ** 2 - 0.5 * omega**2, rtol=1e-12
    )
    # Demonstrator 3 (relaxed): no oscillation penalty, weak centring.
    np.testing.assert_allclose(true_reward(s, 3, part="strategy")[0], [0.0, 0.0], atol=1e-15)
    # A transition into a terminal state (pole past 12 degrees) gets the termination reward.
    falling = np.array([[0.0, 0.0, 0.209, 1.0]])
    np.testing.assert_array_equal(true_reward(falling, 2, part="task")[0], TERMINATION_REWARD)


def test_demonstrator_specs_stable():
    assert [d.name for d in DEFAULT_DEMONSTRATORS] == ["left", "centre", "right", "relaxed"]
    assert get_demonstrator(7) == get_demonstrator(np.int64(7))
    xs = [get_demonstrator(i).x_pref for i in range(4, 12)]
    assert len(set(xs)) == len(xs) and all(-1.5 <= x <= 1.5 for x in xs)


# --- experts ---------------------------------------------------------------------------------


def test_planner_pushes_under_a_leaning_pole_and_policy_is_softmax():
    # Pole leaning and falling right: every demonstrator must push right (action 1).
    s = np.array([[0.0, 0.0, 0.1, 0.5]])
    for d in range(4):
        q = planner_q(s, d)
        assert q[0, 1] > q[0, 0]
    mild = np.array([[0.0, 0.0, 0.02, 0.2]])
    probs = action_probabilities(mild, 1, beta=20.0)
    np.testing.assert_allclose(probs.sum(-1), 1.0)
    q = planner_q(mild, 1)
    # Two-action softmax: the log-odds of pushing right are beta * (Q(s,1) - Q(s,0)).
    np.testing.assert_allclose(
        np.log(probs[0, 1] / probs[0, 0]), 20.0 * (q[0, 1] - q[0, 0]), rtol=1e-8
    )
    assert 0.9 < probs[0, 1] < 1.0
    # Sampling follows the probabilities.
    p = np.array([[0.3, 0.7]] * 20000)
    freq = sample_actions(p, np.random.default_rng(0)).mean()
    assert abs(freq - 0.7) < 0.02


def test_experts_keep_pole_up(expert_stats):
    for d in range(4):
        assert expert_stats[d]["length"].mean() >= 0.9 * 300, d


def test_demonstrators_measurably_different(expert_stats):
    mean_x = {d: expert_stats[d]["mean_x"] for d in range(4)}
    spread = max(v.std() for v in mean_x.values()) + 1e-3
    # left < centre < right, each gap far beyond the within-demonstrator spread of episode means.
    assert mean_x[1].mean() - mean_x[0].mean() > max(0.5, 5 * spread)
    assert mean_x[2].mean() - mean_x[1].mean() > max(0.5, 5 * spread)
    # The relaxed demonstrator lets the pole swing more than the centre one (same set point).
    om1, om3 = expert_stats[1]["rms_omega"], expert_stats[3]["rms_omega"]
    assert om3.min() > om1.max() and om3.mean() > 1.3 * om1.mean()


# --- data set --------------------------------------------------------------------------------


def test_schema(small_data):
    dtypes = {
        "observation": np.float32,
        "next/observation": np.float32,
        "next/terminated": np.bool_,
        "next/done": np.bool_,
    }
    seen_episodes = []
    for split, n_eps in [("train", 8), ("heldout", 4)]:
        arr = small_data[split]
        assert set(arr) == set(SCHEMA_KEYS)
        t = arr["action"].shape[0]
        for key in SCHEMA_KEYS:
            assert arr[key].dtype == dtypes.get(key, np.int64), key
            assert arr[key].shape[0] == t
        assert arr["observation"].shape == arr["next/observation"].shape == (t, 4)
        assert arr["next/terminated"].shape == arr["next/done"].shape == (t, 1)
        assert set(np.unique(arr["action"])) <= {0, 1}
        # Episodes are dealt evenly: 2 train / 1 held-out episode per demonstrator.
        eps, first = np.unique(arr["episode"], return_index=True)
        assert len(eps) == n_eps
        np.testing.assert_array_equal(
            np.bincount(arr["demonstrator"][first], minlength=4), [n_eps // 4] * 4
        )
        for e in eps:
            m = arr["episode"] == e
            steps = arr["step"][m]
            np.testing.assert_array_equal(steps, np.arange(m.sum()))
            assert len(np.unique(arr["demonstrator"][m])) == 1
            obs, nobs = arr["observation"][m], arr["next/observation"][m]
            np.testing.assert_array_equal(nobs[:-1], obs[1:])
            np.testing.assert_array_equal(arr["next/action"][m][:-1], arr["action"][m][1:])
            done = arr["next/done"][m, 0]
            assert done[-1] and not done[:-1].any()
            assert not arr["next/terminated"][m, 0][:-1].any()
            assert arr["next/terminated"][m, 0][-1] or m.sum() == 30
        seen_episodes.append(eps)
    assert not set(seen_episodes[0]) & set(seen_episodes[1])


def test_initial_states_replay_exactly(small_data):
    init = small_data["initial_state"]
    assert sorted(init) == list(range(12))
    env = HeteroCartPoleEnv()
    for split in ("train", "heldout"):
        arr = small_data[split]
        from_obs = initial_states(arr)
        for e, s in from_obs.items():
            np.testing.assert_array_equal(init[e], s)
            assert np.all(np.abs(s) <= 0.05)
        # Replaying the recorded actions from the initial state reproduces every observation.
        e = int(arr["episode"][0])
        m = arr["episode"] == e
        env.reset(options={"initial_state": init[e]})
        replay = np.stack([env.step(int(a))[0] for a in arr["action"][m]])
        np.testing.assert_array_equal(replay, arr["next/observation"][m])


def test_reproducible_with_seed(small_data):
    again = generate_demonstrations(n_train=8, n_heldout=4, n_demonstrators=4, seed=3, max_steps=30)
    other = generate_demonstrations(n_train=8, n_heldout=4, n_demonstrators=4, seed=4, max_steps=30)
    for split in ("train", "heldout"):
        for key in SCHEMA_KEYS:
            np.testing.assert_array_equal(again[split][key], small_data[split][key])
    first = small_data["train"]["observation"][0]
    assert not np.array_equal(other["train"]["observation"][0], first)


def test_fewer_demonstrators():
    data = generate_demonstrations(n_train=3, n_heldout=2, n_demonstrators=2, seed=0, max_steps=5)
    assert set(np.unique(data["train"]["demonstrator"])) == {0, 1}
    assert set(np.unique(data["heldout"]["demonstrator"])) == {0, 1}
    assert set(np.unique(data["heldout"]["episode"])) == {3, 4}


def test_terminated_episodes_in_schema():
    # beta = 0: uniformly random experts drop the pole within ~10-60 steps, exercising termination.
    from envs.cartpole.dynamics import is_terminal

    data = generate_demonstrations(n_train=2, n_heldout=2, n_demonstrators=2, seed=0,
                                   max_steps=200, beta=0.0)
    arr = data["train"]
    last = arr["next/done"][:, 0]
    assert last.sum() == 2
    np.testing.assert_array_equal(arr["next/terminated"][:, 0], last)  # all ended by falling
    np.testing.assert_array_equal(is_terminal(arr["next/observation"].astype(np.float64)), last)
    assert set(np.unique(arr["next/action"][last])) <= {0, 1}


# --- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "initial_state",
    [[0.0, 0.0, 0.0], [0.0, np.nan, 0.0, 0.0], [0.0, 0.0, np.inf, 0.0], "abcd", [9.0, 0, 0, 0]],
)
def test_bad_initial_state(initial_state):
    env = HeteroCartPoleEnv()
    with pytest.raises(EnvInputError, match="initial_state"):
        env.reset(options={"initial_state": initial_state})
    with pytest.raises(EnvInputError, match="initial_state"):
        HeteroCartPoleEnv(initial_state=initial_state)


def test_bad_inputs_raise():
    env = HeteroCartPoleEnv()
    env.reset(seed=0)
    with pytest.raises(EnvInputError, match="action"):
        env.step(2)
    with pytest.raises(EnvInputError, match="reset options"):
        env.reset(options={"start": [0, 0, 0, 0]})
    with pytest.raises(EnvInputError, match="demonstrator"):
        HeteroCartPoleEnv(demonstrator=-1)
    with pytest.raises(EnvInputError, match="demonstrator"):
        env.reset(options={"demonstrator": 1.5})
    with pytest.raises(EnvInputError, match="max_episode_steps"):
        HeteroCartPoleEnv(max_episode_steps=0)
    with pytest.raises(EnvInputError, match="states"):
        true_reward(np.zeros(4), 0)
    with pytest.raises(EnvInputError, match="states"):
        true_reward(np.full((2, 4), np.nan), 0)
    with pytest.raises(EnvInputError, match="part"):
        true_reward(np.zeros((2, 4)), 0, part="reward")
    with pytest.raises(EnvInputError, match="demonstrator"):
        true_reward(np.zeros((2, 4)), True)
    with pytest.raises(EnvInputError, match="n_train"):
        generate_demonstrations(n_train=3, n_heldout=4, n_demonstrators=4)
    with pytest.raises(EnvInputError, match="n_heldout"):
        generate_demonstrations(n_train=4, n_heldout=0, n_demonstrators=4)
    with pytest.raises(EnvInputError, match="max_steps"):
        generate_demonstrations(max_steps=0)
    with pytest.raises(EnvInputError, match="horizon"):
        planner_q(np.zeros((1, 4)), 0, horizon=0)
    assert issubclass(EnvInputError, ValueError)
