"""Reward recovery that potential shaping cannot move (docs/protocol.md "Reward recovery") and
experiment 3's Q-implied reward row: the episodic figures' invariance and their mechanism, the
domains' recovery of each reward source, and the protocol's extra jobs, which add records and
change none of the paper's."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from droid_rl.evaluation.episodic_shaping import (
    episode_returns,
    episodic_recovery,
    recovery_episodes,
)
from droid_rl.protocol import jobs, main, parse_args
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import DROID_Q, EXP3

GAMMA = 0.99


@pytest.fixture(scope="module")
def episodes():
    """Tiny CartPole held-out episodes and perturbed rollouts (which fail: terminal steps), and
    their episode ids, as the recovery reads them."""
    config = ProtocolConfig.paper(cartpole_train=8, cartpole_heldout=8, cartpole_max_steps=60,
                                  cartpole_cql_coverage_episodes=8,
                                  cartpole_cql_random_action_share=0.6)
    return recovery_episodes(get_domain("cartpole").prepare(0, config))


def _true(i: int):
    from envs.cartpole import true_reward

    return lambda s, a, s2, d: true_reward(s, i)[np.arange(len(s)), a]


def _potential(s: np.ndarray) -> np.ndarray:
    return 3.0 * s[:, 0] - 5.0 * s[:, 2] ** 2 + np.sin(4.0 * s[:, 3])


def _shaped(reward, gamma: float):
    """``reward + γ (1 − d) Φ(s') − Φ(s)``: a potential-shaped copy."""
    return lambda s, a, s2, d: reward(s, a, s2, d) + gamma * (~d) * _potential(s2) - _potential(s)


def test_epic_cannot_tell_a_shaped_reward_from_the_truth_and_tells_others(episodes):
    demos, ids = episodes
    true = _true(0)
    same = episodic_recovery(_shaped(true, GAMMA), true, demos, ids, gamma=GAMMA)
    assert same["epic"] == pytest.approx(0.0, abs=1e-6)
    scaled = episodic_recovery(lambda *t: 4.0 * true(*t), true, demos, ids, gamma=GAMMA)
    assert scaled["epic"] == pytest.approx(0.0, abs=1e-6)
    assert scaled["return_r"] == pytest.approx(1.0, abs=1e-9)
    negated = episodic_recovery(lambda *t: -true(*t), true, demos, ids, gamma=GAMMA)
    assert negated["epic"] == pytest.approx(1.0, abs=1e-6)
    assert negated["return_r"] == pytest.approx(-1.0, abs=1e-9)
    other = episodic_recovery(_true(2), true, demos, ids, gamma=GAMMA)
    assert 0.01 < other["epic"] < 1.0


def test_episode_returns_telescope_under_shaping_to_the_end_states_potentials(episodes):
    """Over an episode an undiscounted shaping adds exactly ``(1 − d_T) Φ(s_T') − Φ(s_0)``: what
    the episode-return r can still see of a potential (docs/protocol.md "Reward recovery")."""
    demos, ids = episodes
    true = _true(1)
    g = episode_returns(true, demos, ids)
    g_shaped = episode_returns(_shaped(true, 1.0), demos, ids)
    obs, nxt = demos["observation"].numpy(), demos[("next", "observation")].numpy()
    done = demos[("next", "terminated")].numpy().reshape(-1)
    expected = []
    for e in np.unique(ids):
        rows = np.flatnonzero(ids == e)  # an episode's transitions, in step order
        assert np.allclose(nxt[rows[:-1]], obs[rows[1:]])
        first, last = rows[0], rows[-1]
        expected.append((not done[last]) * _potential(nxt[last:last + 1])[0]
                        - _potential(obs[first:first + 1])[0])
    assert np.allclose(g_shaped - g, expected, atol=1e-6)
    assert done.any()  # the terminal step's potential is dropped, as the shaping drops it


@pytest.fixture(scope="module")
def cartpole_unit():
    """A tiny CartPole unit's data (held-out episodes and perturbed rollouts) and three trained
    models: DROID, IQ-Learn and BC."""
    config = ProtocolConfig.paper(cartpole_train=8, cartpole_heldout=8, cartpole_max_steps=30,
                                  cartpole_cql_coverage_episodes=4)
    data = get_domain("cartpole").prepare(0, config)
    models = {name: jobs.train_method(name, data["net"], data["train"], iterations=5,
                                      batch_size=64, seed=0)
              for name in ("droid", "iq_learn", "bc")}
    return config, data, models


def test_cartpole_recovers_each_reward_of_a_method_on_held_out_and_rollout_episodes(cartpole_unit):
    config, data, models = cartpole_unit
    assert [models[m].reward_sources for m in ("droid", "iq_learn", "bc")] == [
        ("posterior", "q"), ("q",), ()]
    domain = get_domain("cartpole")
    _, ids = recovery_episodes(data)
    # the held-out episodes and the four perturbed rollouts, numbered apart
    assert len(np.unique(ids)) == len(np.unique(data["heldout"]["episode"].numpy())) + 4
    rows = domain.shaping_recovery(models["droid"], data, seed=0, config=config)
    assert {(r["source"], r["metric"]) for r in rows} == {
        (s, m) for s in ("posterior", "q") for m in domain.shaping_metrics}
    assert sorted({r["demonstration"] for r in rows}) == [0, 1, 2, 3]
    assert all(r["demonstration"] == r["demonstrator"] for r in rows)
    epic = [r["value"] for r in rows if r["metric"] == "epic"]
    assert all(0.0 <= v <= 1.0 for v in epic)
    # the two sources are two rewards: their figures differ
    head = [r["value"] for r in rows if r["source"] == "posterior"]
    q = [r["value"] for r in rows if r["source"] == "q"]
    assert not np.allclose(head, q)
    # IQ-Learn's one reward is its Q-implied one; behavioural cloning has none
    assert {r["source"] for r in domain.shaping_recovery(models["iq_learn"], data, seed=0,
                                                         config=config)} == {"q"}
    assert domain.shaping_recovery(models["bc"], data, seed=0, config=config) == []


def test_a_units_recovery_jobs_cover_every_method_with_a_reward(cartpole_unit):
    config, _, _ = cartpole_unit
    (unit,) = jobs.build_graph(config.replace(domains=("cartpole",), seeds=(0,)))
    assert unit.recoveries == tuple(m for m in unit.methods if m not in ("bc", "bc_pooled"))
    assert [r for r in unit.cql_runs if r[0] == DROID_Q] == [(DROID_Q, i) for i in range(4)]
    (off,) = jobs.build_graph(config.replace(domains=("cartpole",), seeds=(0,),
                                             shaping_recovery=False, q_reward_row=False))
    assert off.recoveries == () and all(r[0] != DROID_Q for r in off.cql_runs)
    assert off.methods == unit.methods
    assert off.cql_runs == tuple(r for r in unit.cql_runs if r[0] != DROID_Q)
    # no Experiment 3, no row; a data set without a true reward, no recovery jobs
    (no_cql,) = jobs.build_graph(config.replace(domains=("cartpole",), seeds=(0,), no_cql=True))
    assert no_cql.cql_runs == () and no_cql.recoveries == unit.recoveries


TINY = ["--domains", "cartpole", "--seeds", "0", "--no-progress", "--cartpole-train", "8",
        "--cartpole-heldout", "8", "--cartpole-max-steps", "30", "--cartpole-iterations", "3",
        "--cartpole-cql-iterations", "2", "--permutations", "149", "--anchors"]


@pytest.mark.slow
def test_the_pieces_beyond_the_paper_add_jobs_and_change_none(tmp_path, monkeypatch):
    """A sweep with the shaping-invariant recovery and the Q-implied reward row writes the very
    records, reward recovery and anchors of one without them (results.json's other entries are
    theirs), beside its own two entries; a cache written without them is read back, so turning
    them on trains no method again."""
    cache = tmp_path / "cache"
    off = main([*TINY, "--out", str(tmp_path / "off"), "--cache", str(cache),
                "--no-shaping-recovery", "--no-q-reward-row", "--no-exp4"])
    assert "shaping_recovery" not in off and "q_reward_row" not in off
    assert "shaping_recovery" not in off["config"]

    from droid_rl.protocol import jobs as jobs_module

    trained = []
    real = jobs_module.train_method
    monkeypatch.setattr(jobs_module, "train_method", lambda *a, **k: trained.append(a[0]) or real(*a, **k))
    on = main([*TINY, "--out", str(tmp_path / "on"), "--cache", str(cache), "--no-exp4"])
    assert trained == []  # every method read back from the cache
    for key in ("records", "reward_recovery", "heterogeneity", "experiment3_validity", "anchors"):
        assert json.dumps(on[key]) == json.dumps(off[key]), key  # NaN != NaN: compare the text
    assert on["config"] == {**off["config"], "shaping_recovery": True, "q_reward_row": True}
    assert "experiment4" not in on
    row = on["q_reward_row"]["records"]
    assert row and {r["method"] for r in row} == {DROID_Q}
    assert {r["experiment"] for r in row} == {EXP3}
    assert sorted({r["demonstrator"] for r in row}) == [0, 1, 2, 3]
    assert DROID_Q not in {r["method"] for r in on["records"]}
    shaping = on["shaping_recovery"]["cartpole"]
    assert ["droid", "q"] in shaping["entrants"] and ["iq_learn", "q"] in shaping["entrants"]
    assert ["bc", "posterior"] not in shaping["entrants"]
    assert {"DROID (head)", "DROID (r_Q)"} == set(shaping["comparisons"])
    report = (tmp_path / "on" / "report.md").read_text()
    assert "## Reward recovery that shaping cannot move" in report
    assert "## Which reward to hand on" in report
    assert "## Reward recovery that shaping cannot move" not in (tmp_path / "off" / "report.md").read_text()
    # the same again from the cache's unit file: byte for byte
    again = main([*TINY, "--out", str(tmp_path / "again"), "--cache", str(cache), "--no-exp4"])
    assert trained == []
    assert json.dumps(again) == json.dumps(on)
    assert (tmp_path / "again" / "results.json").read_bytes() == (tmp_path / "on" / "results.json").read_bytes()


def test_the_flags_turn_the_pieces_off_and_leave_the_config_as_before():
    on, off = parse_args(TINY), parse_args([*TINY, "--no-shaping-recovery", "--no-q-reward-row"])
    assert on.shaping_recovery and on.q_reward_row
    assert not (off.shaping_recovery or off.q_reward_row)
    assert "shaping_recovery" not in off.as_dict() and "q_reward_row" not in off.as_dict()
    assert on.as_dict()["shaping_recovery"] is True and on.as_dict()["q_reward_row"] is True
    with pytest.raises(ValueError, match="--q-reward-row: expected true or false"):
        ProtocolConfig.paper(q_reward_row="yes")


def test_the_q_reward_row_relabels_with_droids_q_implied_reward(cartpole_unit):
    """Experiment 3's row writes DROID's r_Q (transition_reward(source="q")) into the downstream
    data; DROID's own row writes its head's mean."""
    config, data, models = cartpole_unit
    from droid_rl.protocol.cache import JobSpec
    from droid_rl.protocol.q_reward_row import cql_model_name
    from droid_rl.protocol.results import MethodResult

    assert cql_model_name(DROID_Q) == "droid" and cql_model_name("msrd") == "msrd"
    method = MethodResult(records=[], model=models["droid"])
    domain = get_domain("cartpole")
    q_row = jobs._relabelled(domain, JobSpec("cql", "cartpole", 0, DROID_Q, 1), data, method, config)
    head = jobs._relabelled(domain, JobSpec("cql", "cartpole", 0, "droid", 1), data, method, config)
    d = data["downstream"]
    args = (d["observation"].numpy(), d["action"].numpy(), d[("next", "observation")].numpy(),
            d[("next", "terminated")].numpy().reshape(-1), 1)
    r_q = models["droid"].transition_reward(*args, source="q")
    r_head = models["droid"].transition_reward(*args, source="posterior")
    assert torch.allclose(q_row[("next", "reward")].reshape(-1), torch.as_tensor(r_q), atol=1e-6)
    assert torch.allclose(head[("next", "reward")].reshape(-1), torch.as_tensor(r_head), atol=1e-6)
    assert not np.allclose(r_q, r_head)

