"""The Lunar Lander domain plugin (droid_rl/protocol/domains/lunarlander.py, docs/domains.md): its
rollouts replay a pilot episode's start, its true reward relabels transitions, it runs every
experiment of the protocol through its plugin alone, and registering it changes no other run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from droid_rl.data import TransitionRewardRelabel, relabel_rewards
from droid_rl.evaluation.episodic_shaping import episodic_recovery, recovery_episodes
from droid_rl.evaluation.lunarlander import ENV_ID, transitions
from droid_rl.evaluation.reference import LunarLanderCeiling
from droid_rl.evaluation.rollout import rollout_lockstep
from droid_rl.protocol import main, parse_args
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import default_domains, domain_names, get_domain

SIZES = dict(lunarlander_train=8, lunarlander_heldout=8, lunarlander_max_steps=60,
             lunarlander_cql_coverage_episodes=4)


@pytest.fixture(scope="module")
def data():
    config = ProtocolConfig.paper(domains=("lunarlander",), **SIZES)
    return config, get_domain("lunarlander").prepare(0, config)


def test_a_rollout_starts_where_its_pilot_episode_started(data):
    _, d = data
    held = d["heldout"]
    episodes = np.unique(held["episode"].numpy())[:3]
    first = {int(e): held["observation"][held["episode"] == e][0].numpy() for e in episodes}
    ceiling = LunarLanderCeiling()
    rollouts = rollout_lockstep(ENV_ID, ceiling.act, [{} for _ in episodes], [0] * len(episodes),
                                max_steps=5, demonstrator_kwarg="reward_pilot",
                                seeds=[d["reset_seed"][int(e)] for e in episodes])
    for e, r in zip(episodes, rollouts):
        assert np.array_equal(r.observations[0], first[int(e)])
        assert r.info.get("outcome") in ("flying", "landed", "crashed", "rest_off_pad",
                                         "out_of_bounds")
    # another reset seed starts elsewhere
    other = rollout_lockstep(ENV_ID, ceiling.act, [{}], [0], max_steps=1,
                             demonstrator_kwarg="reward_pilot",
                             seeds=[d["reset_seed"][int(episodes[0])] + 1])
    assert not np.array_equal(other[0].observations[0], first[int(episodes[0])])


def test_the_true_reward_relabels_each_transition_with_its_outcome():
    from envs.lunarlander import true_reward

    domain = get_domain("lunarlander")
    config = ProtocolConfig.paper(domains=("lunarlander",), lunarlander_train=8,
                                  lunarlander_heldout=8, lunarlander_cql_coverage_episodes=4)
    demos = domain.generate(0, config)["downstream"]  # whole episodes: landings and crashes
    obs, action, nxt, done = transitions(demos)
    assert done.any()
    relabelled = relabel_rewards(demos, domain.true_reward(2))
    want = true_reward(obs, action, nxt, done, 2)
    assert np.allclose(relabelled[("next", "reward")].numpy().reshape(-1), want, atol=1e-4)
    negated = relabel_rewards(demos, domain.negated_true_reward(2))
    assert torch.equal(negated[("next", "reward")], -relabelled[("next", "reward")])
    assert not np.allclose(want, true_reward(obs, action, nxt, done, 0))  # the pilots differ
    with pytest.raises(ValueError, match="reward_fn: expected a \\[B\\]"):
        relabel_rewards(demos, TransitionRewardRelabel(lambda s, a, s2, t: np.zeros((len(s), 4))))


def test_the_recovery_reads_held_out_episodes_and_rollouts_and_is_shaping_blind(data):
    from envs.lunarlander import true_reward

    _, d = data
    x, pilots = d["features"]  # the heterogeneity test's: mean and s.d. of 8 dimensions per episode
    assert x.shape == (16, 16) and np.bincount(pilots).tolist() == [4, 4, 4, 4]
    episodes, ids = recovery_episodes(d)
    assert len(np.unique(ids)) == len(np.unique(d["heldout"]["episode"].numpy())) + 4

    def true(s, a, s2, t):
        return true_reward(s, a, s2, t, 1)

    def shaped(s, a, s2, t):
        return true(s, a, s2, t) + 0.99 * (~t) * 3.0 * s2[:, 1] - 3.0 * s[:, 1]

    same = episodic_recovery(shaped, true, episodes, ids, gamma=0.99)
    assert same["epic"] == pytest.approx(0.0, abs=1e-6)
    other = episodic_recovery(lambda *t: true_reward(*t, 3), true, episodes, ids, gamma=0.99)
    assert other["epic"] > 0.01


def test_it_is_a_default_domain_and_leaves_a_sweep_without_it_as_it_was():
    assert default_domains() == ("cartpole", "mars", "lunarlander") == domain_names()
    assert parse_args(["--seeds", "0"]).domains == ("cartpole", "mars", "lunarlander")
    config = parse_args(["--seeds", "0", "--domains", "cartpole", "mars"])
    assert not [k for k in config.as_dict() if k.startswith("lunarlander_")]
    assert "lunarlander_max_steps" in parse_args(["--domains", "lunarlander"]).as_dict()
    assert parse_args(["--domains", "lunarlander", "--lunarlander-train", "9"]).mode() == \
        "full with overrides (lunarlander_train)"


def test_its_experiment_3_support_is_the_datas_returns_and_the_others_keep_theirs(capsys):
    """Lunar Lander's C51 support spans the data's returns-to-go (its rewards' bound is tens of
    times wider: docs/findings/calibration.md); CartPole's and Mars's stay the rewards' bound,
    so their kept runs are unchanged; the flag sets it and names its choices."""
    config = parse_args(["--domains", "cartpole", "mars", "lunarlander"])
    assert [get_domain(d).cql_support(config) for d in config.domains] == \
        ["reward_bound", "reward_bound", "data_returns"]
    assert config.as_dict()["lunarlander_cql_support"] == "data_returns"
    other = parse_args(["--domains", "lunarlander", "--lunarlander-cql-support", "reward_bound"])
    assert get_domain("lunarlander").cql_support(other) == "reward_bound"
    with pytest.raises(SystemExit):
        parse_args(["--domains", "lunarlander", "--lunarlander-cql-support", "tight"])
    assert "--lunarlander-cql-support: invalid choice: 'tight'" in capsys.readouterr().err


@pytest.mark.slow
def test_every_experiment_runs_on_lunar_lander_through_its_plugin(tmp_path):
    """The pieces the benchmark's tiny run leaves off (the shaping-invariant recovery, Experiment
    4) on Lunar Lander alone; its anchors are checked with every default domain's
    (tests/test_benchmark.py)."""
    argv = ["--out", str(tmp_path), "--domains", "lunarlander", "--seeds", "0", "--no-progress",
            "--lunarlander-iterations", "3", "--lunarlander-cql-iterations", "2",
            "--permutations", "149"]
    for key, value in SIZES.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    results = main(argv)
    records = results["records"]
    assert {r["experiment"] for r in records} == set(results["experiments"])
    assert {"landed", "crashed"} <= {r["metric"] for r in records}
    assert results["metrics"]["lunarlander"]["landed"]["label"] == "Landing Rate"
    assert {r["method"] for r in results["reward_recovery"]} >= {"droid", "msrd"}
    assert "lunarlander" in results["experiment3_validity"]
    assert results["shaping_recovery"]["lunarlander"]["entrants"]
    assert results["experiment4"]["lunarlander"]["folds"] == {"0": [[0], [1], [2], [3]]}
    assert results["q_reward_row"]["records"]
    assert json.loads((tmp_path / "results.json").read_text())["config"]["domains"] == ["lunarlander"]
    report = (tmp_path / "report.md").read_text()
    assert "## Lunar Lander" in report and "Landing Rate" in report
