"""Rollouts in a user's environment scored against held-out demonstrations
(droid_rl.evaluation.env_rollouts, docs/own_data.md#rollouts-in-your-environment).

The demonstrations are recorded here on gymnasium's CartPole-v1 by two deterministic heuristic
operators, so that a policy identical to an operator replays its episodes exactly.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from cartpole_recording import record_episode

from droid_rl.data import (
    load_demonstration_set,
    make_demonstrations,
    save_demonstrations,
    split_demonstration_set,
)
from droid_rl.errors import ConfigError, DemonstrationError, DroidInputError
from droid_rl.evaluation.env_rollouts import (
    TRAJECTORY_METRICS,
    rollout_episode,
    score_rollouts,
)

STEPS = 100  # the recordings' episode cap


def by_angle(obs: np.ndarray) -> int:
    """Push the way the pole leans (falls within a few dozen steps)."""
    return int(obs[2] > 0)


def centring(obs: np.ndarray) -> int:
    """Balance the pole and keep the cart near 0 (survives the 100 steps)."""
    x, x_dot, theta, theta_dot = obs
    return int(10 * theta + 2 * theta_dot + 0.5 * x + x_dot > 0)


OPERATORS = (by_angle, centring)  # demonstrator k acts with OPERATORS[k]


def as_act(rules):
    """``act(observations [k, 4], demonstrators [k]) -> [k]``: demonstrator ``i`` acts by
    ``rules[i]``."""

    def act(obs, who):
        return np.array([rules[int(w)](o) for o, w in zip(obs, who)])

    return act


def record(n_episodes: int, seed: int):
    """Schema arrays of ``n_episodes`` CartPole-v1 episodes per operator, env rewards included,
    and each episode's reset seed."""
    env = gym.make("CartPole-v1", max_episode_steps=STEPS)
    rng = np.random.default_rng(seed)
    parts, seeds = [], {}
    for d, rule in enumerate(OPERATORS):
        for _ in range(n_episodes):
            e = len(parts)
            seeds[e] = int(rng.integers(2**31))
            part = record_episode(env, seeds[e], rule, demonstrator=d, episode=e)
            part["next/reward"] = part["next/reward"][:, None]
            parts.append(part)
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return make_demonstrations(arrays, n_actions=2), seeds


@pytest.fixture(scope="module")
def recorded():
    return record(4, seed=3)


@pytest.fixture(scope="module")
def heldout(recorded, tmp_path_factory):
    """The held-out part of the recording read back as a user's data set: 2 episodes per
    operator, each with its reset seed."""
    demos, seeds = recorded
    folder = tmp_path_factory.mktemp("rollouts") / "operators"
    save_demonstrations(demos, folder, n_actions=2,
                        metadata={"reset_seeds": seeds, "demonstrators": ["angle", "centre"]})
    dset = load_demonstration_set(folder)
    assert dset.reset_seeds == seeds
    split = split_demonstration_set(dset, seed=0, train_fraction=0.5)
    assert [len(split.heldout.episodes(d)) for d in range(2)] == [2, 2]
    return split.heldout


def _episode(dset, e):
    d = dset.demos
    return d[d["episode"] == e]


def test_the_operators_own_policy_replays_every_held_out_demonstration(heldout):
    scores = score_rollouts(as_act(OPERATORS), "CartPole-v1", heldout, max_steps=STEPS)
    assert scores.mode == "paired"
    assert [r.episode for r in scores.episodes] == heldout.episodes().tolist()
    for row, rollout in zip(scores.episodes, scores.rollouts):
        demo = _episode(heldout, row.episode)
        assert row.demonstrator == int(demo["demonstrator"][0])
        assert row.reset_seed == heldout.reset_seeds[row.episode]
        assert (row.frechet, row.hausdorff, row.kl) == (0.0, 0.0, 0.0)
        assert row.length == len(demo) and row.env_return == row.demonstration_return
        assert row.env_return == float(demo["next", "reward"].sum())
        assert row.terminated == bool(demo["next", "terminated"][-1])
        assert torch.equal(torch.as_tensor(rollout.actions), demo["action"])
        assert not row.not_computable
    assert not scores.not_computable
    assert [p.demonstrator for p in scores.demonstrators] == [0, 1]
    for p in scores.demonstrators:
        assert p.kl == 0.0 and p.n_rollouts == 2 and p.mean_env_return == p.mean_demonstration_return
        assert p.n_rollout_states == p.n_demonstration_states == sum(
            r.length + 1 for r in scores.episodes if r.demonstrator == p.demonstrator)
    # the two operators really differ: by_angle falls before the cap, centring does not
    assert max(r.length for r in scores.episodes if r.demonstrator == 0) < STEPS
    assert all(r.length == STEPS for r in scores.episodes if r.demonstrator == 1)


def test_another_policy_is_strictly_farther_from_every_demonstration(heldout):
    swapped = score_rollouts(as_act(OPERATORS[::-1]), "CartPole-v1", heldout, max_steps=STEPS)
    for row in swapped.episodes:
        assert row.frechet > 0 and row.hausdorff > 0 and row.kl > 0
        assert row.frechet >= row.hausdorff  # Fréchet couples in order: never below Hausdorff
    assert all(p.kl > 0 for p in swapped.demonstrators)
    # the swap shows in the returns: by_angle's episodes now run to the cap under centring
    assert any(r.env_return != r.demonstration_return for r in swapped.episodes)


def test_a_learned_model_plugs_in_as_the_policy_of_each_demonstrator(heldout):
    from droid_rl.evaluation import LearnedModel
    from droid_rl.methods import build_loss

    torch.manual_seed(0)
    model = LearnedModel(build_loss("droid", n_demonstrators=2, obs_dim=4, n_actions=2))
    scores = score_rollouts(model.act, "CartPole-v1", heldout, max_steps=STEPS)
    assert scores.mode == "paired"
    for row, rollout in zip(scores.episodes, scores.rollouts):
        states = rollout.observations[:-1]
        mine = model.act(states, np.full(len(states), row.demonstrator))
        assert mine.tolist() == rollout.actions.tolist()
        assert row.frechet >= 0 and np.isfinite(row.kl)


def test_distribution_mode_marks_the_trajectory_metrics_and_ranks_policies_by_kl(recorded):
    demos, _ = recorded  # a TensorDict without reset seeds: nothing can be paired
    right = score_rollouts(as_act(OPERATORS), "CartPole-v1", demos, max_steps=STEPS, seed=7)
    left = score_rollouts(lambda o, w: np.zeros(len(o), np.int64), "CartPole-v1", demos,
                          max_steps=STEPS, seed=7)
    assert right.mode == left.mode == "distribution"
    assert set(right.not_computable) == {*TRAJECTORY_METRICS, "episode", "demonstration_return"}
    assert all("no reset seeds" in why for why in right.not_computable.values())
    for row in right.episodes:
        assert row.episode is None and row.frechet is None and row.hausdorff is None
        assert row.kl is None and row.demonstration_return is None
    # 4 rollouts per operator (as many as its episodes), resets seed + j for each operator
    assert [r.reset_seed for r in right.episodes] == [7, 8, 9, 10] * 2
    assert [p.n_rollouts for p in right.demonstrators] == [4, 4]
    for good, bad in zip(right.demonstrators, left.demonstrators):
        assert good.mean_demonstration_return == bad.mean_demonstration_return > 0
        assert np.isfinite(good.kl) and good.kl < bad.kl
        assert good.mean_env_return > bad.mean_env_return
    assert np.isfinite(right.episodes[0].env_return)


def test_distribution_mode_can_be_asked_for_with_seeds_and_paired_needs_them(heldout, recorded):
    forced = score_rollouts(as_act(OPERATORS), "CartPole-v1", heldout, max_steps=STEPS,
                            mode="distribution", rollouts_per_demonstrator=3, seed=2)
    assert forced.mode == "distribution" and len(forced.episodes) == 6
    assert all("asked for" in why for why in forced.not_computable.values())
    with pytest.raises(ConfigError, match="mode: 'paired' needs"):
        score_rollouts(as_act(OPERATORS), "CartPole-v1", recorded[0], max_steps=STEPS,
                       mode="paired")


def test_a_tensordict_with_its_seeds_scores_like_the_data_set(heldout):
    as_set = score_rollouts(as_act(OPERATORS[::-1]), "CartPole-v1", heldout, max_steps=STEPS)
    as_td = score_rollouts(as_act(OPERATORS[::-1]), lambda: gym.make("CartPole-v1"),
                           heldout.demos, reset_seeds=dict(heldout.reset_seeds), max_steps=STEPS)
    assert as_td.episodes == as_set.episodes and as_td.demonstrators == as_set.demonstrators
    only = score_rollouts(as_act(OPERATORS), "CartPole-v1", heldout, max_steps=STEPS,
                          demonstrators=[1])
    assert {r.demonstrator for r in only.episodes} == {1} and len(only.demonstrators) == 1


def test_a_seed_that_does_not_give_the_first_observation_is_refused(heldout, recorded):
    demos, seeds = recorded
    wrong = {e: s + 1 for e, s in seeds.items()}
    with pytest.raises(DemonstrationError, match=r"reset_seeds: episode 0's seed \d+ resets"):
        score_rollouts(as_act(OPERATORS), "CartPole-v1", demos, reset_seeds=wrong,
                       max_steps=STEPS)
    with pytest.raises(DemonstrationError, match=r"reset_seeds: no seed for episodes \[7\]"):
        score_rollouts(as_act(OPERATORS), "CartPole-v1", demos,
                       reset_seeds={e: s for e, s in seeds.items() if e != 7}, max_steps=STEPS)
    with pytest.raises(ConfigError, match="reset_seeds: a DemonstrationSet carries its own"):
        score_rollouts(as_act(OPERATORS), "CartPole-v1", heldout, reset_seeds=seeds,
                       max_steps=STEPS)


def test_an_env_that_does_not_fit_the_data_is_refused(heldout):
    act = as_act(OPERATORS)
    with pytest.raises(DemonstrationError, match=r"env: its action space is Discrete\(3\)"):
        score_rollouts(act, "MountainCar-v0", heldout, max_steps=STEPS)
    with pytest.raises(DemonstrationError, match="env: its observation space"):
        score_rollouts(act, "Acrobot-v1", heldout.demos, max_steps=STEPS)  # 3 actions, 6 dims
    with pytest.raises(ConfigError, match="env: 'NoSuchEnv-v0' is not a Gymnasium environment"):
        score_rollouts(act, "NoSuchEnv-v0", heldout, max_steps=STEPS)
    with pytest.raises(ConfigError, match="env: the callable returned int"):
        score_rollouts(act, lambda: 3, heldout, max_steps=STEPS)


def test_a_policy_output_that_is_not_one_action_is_refused(heldout):
    env = gym.make("CartPole-v1")
    with pytest.raises(DroidInputError, match=r"act: expected an integer action in 0..1, got 2"):
        score_rollouts(lambda o, w: np.array([2]), env, heldout, max_steps=STEPS)
    with pytest.raises(DroidInputError, match=r"act: expected 1 action .* got shape \(2,\)"):
        rollout_episode(lambda o, w: np.array([0, 1]), env, demonstrator=0, reset_seed=0,
                        max_steps=5)
    with pytest.raises(DroidInputError, match="act: expected an integer action"):
        rollout_episode(lambda o, w: np.array([0.5]), env, demonstrator=0, reset_seed=0,
                        max_steps=5)
    with pytest.raises(ConfigError, match="max_steps: expected an integer >= 1"):
        score_rollouts(as_act(OPERATORS), env, heldout, max_steps=0)
    # a tensor of one action, as a torch policy returns it, is taken
    r = rollout_episode(lambda o, w: torch.tensor([1]), env, demonstrator=0, reset_seed=0,
                        max_steps=5)
    assert r.actions.tolist() == [1] * r.length and r.observations.shape == (r.length + 1, 4)
    assert r.info["reset_seed"] == 0


# ---- studies/own_data_cartpole.py: its recording, at a tiny size --------------------------------


def _study(monkeypatch):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "studies" / "own_data_cartpole.py"
    spec = importlib.util.spec_from_file_location("own_data_cartpole", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_the_study_records_operators_that_load_back_with_their_reset_seeds(tmp_path, monkeypatch):
    pytest.importorskip("jax")  # minari.DataCollector needs minari[create]
    study = _study(monkeypatch)
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))  # restored after the test
    names = ["left", "jittery", "spin"]
    ids = study.record(root, operators=names, episodes=3, max_steps=40, seed=1)
    assert ids == [f"cartpole-operators/{n}-v0" for n in names]
    dset = load_demonstration_set(ids)
    assert dset.demonstrators == tuple(ids) and dset.env_id == "CartPole-v1"
    assert [len(dset.episodes(d)) for d in range(3)] == [3, 3, 3]
    assert sorted(dset.reset_seeds.values()) == sorted(
        100_000 + 1000 * i + k for i in range(3) for k in range(3))
    assert bool((dset.demos["step"] < 40).all()) and dset.has_rewards
    with pytest.raises(ConfigError, match="--root: cartpole-operators/left-v0 already exists"):
        study.record(root, operators=names[:2], episodes=3, max_steps=40)
    with pytest.raises(ConfigError, match="--operators: expected at least 2 distinct"):
        study.record(root, operators=["left", "nobody"], episodes=3)
    # the seeds replay: every held-out episode starts again from its first state (paired mode)
    heldout = split_demonstration_set(dset, seed=0).heldout
    rules = [study.Operator(o.rule, o.x_pref, random_share=0.0)
             for o in (study.OPERATORS[n] for n in names)]
    rng = np.random.default_rng(0)  # unused: the rules take no random action
    scores = score_rollouts(as_act([lambda obs, r=r: r.act(obs, rng) for r in rules]),
                            dset.env_spec, heldout, max_steps=40)
    assert scores.mode == "paired" and len(scores.episodes) == 3
    command = study.benchmark_command(root, ids, tmp_path / "cache", tmp_path / "report")
    assert f"MINARI_DATASETS_PATH={root}" in command
    assert f"--data {' '.join(ids)} --env CartPole-v1" in command
