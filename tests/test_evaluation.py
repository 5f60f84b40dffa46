"""Domain evaluation: a policy that replays the expert scores as the expert does."""

from __future__ import annotations

import numpy as np

import envs  # noqa: F401
from droid_rl.data import make_demonstrations
from droid_rl.evaluation.cartpole import episode_metrics
from droid_rl.evaluation.mars import path_features, sol_metrics
from envs.cartpole import generate_demonstrations as cartpole_demos
from envs.mars import generate_demonstrations as mars_demos
from envs.mars import generate_sols
from envs.mars.terrain import TerrainParams


def replay(obs_key, demos, n_actions):
    """A policy answering each demonstrated state with the demonstrated action (else action 0)."""
    table = {np.asarray(o, dtype=np.float32).tobytes(): int(a)
             for o, a in zip(demos[obs_key].numpy(), demos["action"].numpy())}

    def act(obs, *_):
        return np.array([table.get(np.asarray(o, dtype=np.float32).tobytes(), 0) for o in obs])

    def log_probs(obs, *_):
        out = np.full((len(obs), n_actions), -50.0)
        out[np.arange(len(obs)), act(obs)] = 0.0
        return out

    return act, log_probs


def test_cartpole_replaying_the_expert_gives_zero_distances():
    data = cartpole_demos(n_train=4, n_heldout=4, seed=3, max_steps=30)
    demos = make_demonstrations(data["train"], n_actions=2)
    act, log_probs = replay("observation", demos, 2)
    rows = episode_metrics(act, log_probs, demos, data["initial_state"], max_steps=30)
    assert len(rows) == 4
    for r in rows:
        assert r["frechet"] == 0.0 and r["hausdorff"] == 0.0
        assert abs(r["kl"]) < 1e-9
        assert r["log_likelihood"] == 0.0
        # the env reports rewards from float32 observations; the expert return is summed in float64
        np.testing.assert_allclose(r["true_return"], r["expert_true_return"], rtol=1e-6)


def test_cartpole_a_different_policy_is_measurably_different():
    data = cartpole_demos(n_train=4, n_heldout=4, seed=3, max_steps=30)
    demos = make_demonstrations(data["train"], n_actions=2)
    always_left = (lambda obs, who: np.zeros(len(obs), dtype=np.int64),
                   lambda obs, who: np.log(np.tile([0.9, 0.1], (len(obs), 1))))
    rows = episode_metrics(*always_left, demos, data["initial_state"], max_steps=30)
    assert all(r["frechet"] > 0.05 and r["hausdorff"] > 0.05 for r in rows)
    assert all(r["log_likelihood"] < -0.1 for r in rows)


def test_mars_replaying_the_planner_gives_its_path():
    sols = generate_sols(16, 8, seed=1, terrain_params=TerrainParams(shape=(96, 96), cell_size=1.0))
    data = mars_demos(sols)
    demos = make_demonstrations(data["heldout"], n_actions=4096)
    table = {np.asarray(o, dtype=np.float32).tobytes(): int(a)
             for o, a in zip(demos["observation"].numpy(), demos["action"].numpy())}

    def act(state, who, feats):
        return np.array([table[np.asarray(s, dtype=np.float32).tobytes()] for s in state])

    def log_probs(state, who, feats):
        out = np.full((len(state), 4096), -50.0)
        out[np.arange(len(state)), act(state, who, feats)] = 0.0
        return out

    rows = sol_metrics(act, log_probs, demos, sols)
    assert len(rows) == len(np.unique(demos["sol"].numpy()))
    for r in rows:
        assert r["midpoint_distance"] < 1e-4 and r["hausdorff"] < 1e-4
        assert r["log_likelihood"] == 0.0
        np.testing.assert_allclose(r["true_return"], r["expert_true_return"], rtol=1e-4, atol=1e-4)
    x, planners = path_features(demos)
    assert x.shape == (len(rows), 26) and set(planners) <= set(range(8))
