"""The droid/MarsPathPlanning-v0 environment: checkers, episodes, rewards, bad input, rendering."""

import numpy as np
import pytest

import envs  # noqa: F401  (registers the environments)
from envs.errors import EnvInputError
from envs.mars import (
    FEATURE_NAMES,
    MarsPathPlanningEnv,
    Terrain,
    TerrainParams,
    action_features,
    build_grid,
    generate_sols,
    generate_terrain,
    render_paths,
    true_reward,
)

SMALL = TerrainParams(shape=(64, 64), cell_size=1.0)


def test_gymnasium_check_env():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    env = gym.make("droid/MarsPathPlanning-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.n == 4096
    assert env.observation_space["action_features"].shape == (4096, len(FEATURE_NAMES))
    assert env.observation_space["observation"].shape == (9,)
    assert env.spec.max_episode_steps == 2


def test_torchrl_check_env_specs():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv("droid/MarsPathPlanning-v0")
    check_env_specs(env, seed=0)


def test_episode_is_start_mid_end_and_terminates():
    env = MarsPathPlanningEnv(terrain_params=SMALL, reward_planner=2)
    obs, _info = env.reset(seed=4)
    assert obs["observation"][6] == 0 and obs["action_features"].dtype == np.float32
    goal_action = env.grid.nearest_action(env.goal)
    mid = env.grid.nearest_action((env.start + env.goal) / 2)
    # The reward is the planner's ground truth of the chosen action in the current state.
    r_expect = true_reward(obs["action_features"], obs["observation"], 2)[mid]
    obs, r, term, trunc, _info = env.step(mid)
    assert r == pytest.approx(float(r_expect), rel=1e-5) and not term and not trunc
    assert obs["observation"][6] == 1 and np.allclose(obs["observation"][:2], env.grid.xy[mid])
    obs, r, term, trunc, _info = env.step(goal_action)
    assert term and not trunc and obs["observation"][6] == 2
    assert np.allclose(obs["observation"][:2], env.grid.xy[goal_action])
    with pytest.raises(RuntimeError):
        env.step(0)
    # Without a planner the reward is 0.
    env0 = MarsPathPlanningEnv(terrain_params=SMALL)
    env0.reset(seed=1)
    assert env0.step(5)[1] == 0.0


def test_reset_with_terrain_start_goal_and_sol():
    t = generate_terrain(0, SMALL)
    env = MarsPathPlanningEnv()
    obs, _ = env.reset(options={"terrain": t, "start": (10.5, 10.5), "goal": (50.5, 40.5)})
    assert env.terrain is t  # used as given (no occlusion asked for)
    assert np.allclose(obs["observation"][[0, 1, 3, 4]], [10.5, 10.5, 50.5, 40.5])
    f = action_features(t, (10.5, 10.5), (50.5, 40.5), grid=build_grid(t))
    np.testing.assert_array_equal(obs["action_features"], f)
    obs, _ = env.reset(options={"terrain": t, "start": (10.5, 10.5), "goal": (50.5, 40.5),
                                "occlude": True})
    assert env.terrain.unknown_fraction > 0
    sols = generate_sols(n_sols=4, n_planners=2, seed=0, terrain_params=SMALL)
    env = MarsPathPlanningEnv(dataset=sols)
    obs, info = env.reset(options={"sol": 2})
    assert info["sol"] == 2 and np.allclose(obs["observation"][:2], sols.sol(2).start)


@pytest.mark.parametrize("options", [
    {"start": (-1.0, 5.0), "goal": (30.0, 30.0)},  # start outside
    {"start": (5.0, 5.0), "goal": (30.0, 300.0)},  # goal outside
    {"start": (5.0, 5.0), "goal": (5.0, 5.0)},  # start == goal
    {"start": "here", "goal": (5.0, 5.0)},
    {"terrain": np.zeros((64, 64))},  # not a Terrain
    {"sol": 0},  # no dataset
    {"bogus": 1},
    {"planner": 42},
])
def test_bad_reset_options_raise(options):
    env = MarsPathPlanningEnv(terrain_params=SMALL)
    opts = dict(options)
    if "start" in opts and "terrain" not in opts:
        opts["terrain"] = generate_terrain(0, SMALL)
    with pytest.raises(EnvInputError):
        env.reset(seed=0, options=opts)


def test_bad_actions_and_sol_ids_raise():
    sols = generate_sols(n_sols=4, n_planners=2, seed=0, terrain_params=SMALL)
    env = MarsPathPlanningEnv(dataset=sols)
    for bad in (99, -1, "1", 1.5):
        with pytest.raises(EnvInputError):
            env.reset(options={"sol": bad})
    env.reset(options={"sol": 1})
    for bad in (-1, 4096, 2.5, None, np.array([1, 2])):
        with pytest.raises(EnvInputError):
            env.step(bad)
    env.step(np.int64(7))  # numpy integers are fine


def test_render_paths_writes_png(tmp_path):
    t = generate_terrain(0, SMALL)
    h = t.heights.copy()
    h[40:, 40:] = np.nan
    t = Terrain(h, 1.0)
    grid = build_grid(t)
    out = render_paths(t, grid, {"demonstrated": [(5, 5), (30, 20), (60, 60)],
                                 "candidate": [(5, 5), (10, 50), (60, 60)]}, tmp_path / "p.png")
    assert out.exists() and out.stat().st_size > 10_000
    with pytest.raises(EnvInputError):
        render_paths(t, grid, {"bad": [(1, 2, 3)]}, tmp_path / "q.png")
    env = MarsPathPlanningEnv(terrain_params=SMALL, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
