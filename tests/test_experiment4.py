"""Experiment 4, a new demonstrator (docs/protocol.md "Experiment 4"): the folds and their data,
which methods have a zero-shot policy, and the protocol's Experiment 4 jobs, which add records
apart from the paper's and change none of them."""

from __future__ import annotations

import json

import pytest
import torch

from droid_rl.protocol import jobs, main
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiment4 import EXP4, SHOTS, fold_data, zero_shot_reason


@pytest.fixture(scope="module")
def cartpole():
    config = ProtocolConfig.paper(cartpole_train=24, cartpole_heldout=8, cartpole_max_steps=20,
                                  cartpole_cql_coverage_episodes=0)
    return config, get_domain("cartpole").prepare(0, config)


def test_a_fold_trains_on_the_others_and_cuts_the_new_demonstrators_episodes(cartpole):
    config, data = cartpole
    domain = get_domain("cartpole")
    assert domain.exp4_folds(0, config) == [(0,), (1,), (2,), (3,)]
    fd = fold_data(domain, data, (2,), seed=0)
    # the others' training transitions only, renumbered 0..2
    assert fd["member"] == {0: 0, 1: 1, 3: 2}
    assert set(fd["train"]["demonstrator"].tolist()) == {0, 1, 2}
    kept = data["train"][data["train"]["demonstrator"] != 2]
    assert torch.equal(fd["train"]["observation"], kept["observation"])
    assert fd["net"]["n_demonstrators"] == 3
    new = fd["new"][2]
    # 8 episodes of demonstrator 2 in both splits: k = 1 and 3 leave test episodes, 10 does not
    assert len(new["order"]) == 8 and sorted(new["shots"]) == [1, 3]
    shots = {k: set(td["episode"].tolist()) for k, td in new["shots"].items()}
    assert shots[1] == {new["order"][0]} and shots[3] == set(new["order"][:3])
    test = set(new["test"]["episode"].tolist())
    assert test == set(new["order"][3:]) and not test & shots[3]
    assert set(new["test"]["demonstrator"].tolist()) == {2}
    # the order is drawn from the seed
    assert fold_data(domain, data, (2,), seed=0)["new"][2]["order"] == new["order"]
    assert fold_data(domain, data, (2,), seed=1)["new"][2]["order"] != new["order"]
    assert SHOTS == (1, 3, 10)


def test_mars_holds_out_two_planners_drawn_by_the_seed():
    mars = get_domain("mars")
    config = ProtocolConfig.paper()
    folds = {s: mars.exp4_folds(s, config) for s in range(6)}
    assert all(len(f) == 1 and len(f[0]) == 2 and len(set(f[0])) == 2 for f in folds.values())
    assert all(0 <= i < 8 for f in folds.values() for i in f[0])
    assert len({f[0] for f in folds.values()}) > 1  # the seed picks them
    assert mars.exp4_folds(3, config) == folds[3]
    assert mars.exp4_folds(0, ProtocolConfig.paper(mars_planners=2)) == []


def test_only_a_task_policy_or_a_pooled_one_is_scored_with_no_data():
    for m in ("droid", "avril_batch", "bc_pooled", "ablation_1", "ablation_6"):
        assert zero_shot_reason(m) is None, m
    for m in ("avril_single", "msrd", "bc", "iq_learn", "ablation_4", "ablation_5"):
        assert "no task policy" in zero_shot_reason(m), m


TINY = ["--domains", "cartpole", "--seeds", "0", "--no-progress", "--cartpole-train", "16",
        "--cartpole-heldout", "8", "--cartpole-max-steps", "20", "--cartpole-iterations", "3",
        "--no-cql", "--permutations", "149", "--anchors", "--no-shaping-recovery"]


@pytest.mark.slow
def test_experiment4_adds_its_jobs_and_changes_none(tmp_path, monkeypatch):
    """A sweep with Experiment 4 writes the records of one without it, beside its own entry:
    zero-shot rows for the methods with a task or pooled policy only, few-shot rows for the paper's
    methods and the anchors, the reference rows on the same test episodes; read back from its unit
    file it is byte for byte the same."""
    cache = tmp_path / "cache"
    off = main([*TINY, "--out", str(tmp_path / "off"), "--cache", str(cache), "--no-exp4"])
    assert "experiment4" not in off and "exp4" not in off["config"]
    on = main([*TINY, "--out", str(tmp_path / "on"), "--cache", str(cache)])
    for key in ("records", "reward_recovery", "anchors"):
        assert json.dumps(on[key]) == json.dumps(off[key]), key
    assert on["config"] == {**off["config"], "exp4": True}
    e4 = on["experiment4"]["cartpole"]
    assert e4["folds"] == {"0": [[0], [1], [2], [3]]}
    assert e4["shots"] == [0, 1, 3]  # 6 episodes each: k = 10 leaves no test episode
    assert e4["entrants"]["0"] == ["avril_batch", "bc_pooled", "droid"]
    assert e4["entrants"]["1"] == ["avril_batch", "avril_single", "msrd", "bc", "bc_pooled",
                                   "iq_learn", "droid"]
    assert {n["what"] for n in e4["not_computable"]} == {
        f"zero-shot policy of {m}" for m in ("AVRIL Single", "MSRD", "BC", "IQ-Learn")}
    records = e4["records"]
    assert {r["experiment"] for r in records} == {EXP4}
    assert not [r for r in on["records"] if r["experiment"] == EXP4]
    # every k of a demonstrator is scored on the same test episodes, as the reference rows are
    ll = [r for r in records if r["metric"] == "log_likelihood"]
    by_k = {k: {(r["demonstrator"], r["demonstration"]) for r in ll
                if r["shots"] == k and r["method"] == "droid"} for k in (0, 1, 3)}
    ceiling = {(r["demonstrator"], r["demonstration"]) for r in ll if r["method"] == "ceiling"}
    assert by_k[0] == by_k[1] == by_k[3] == ceiling and len(ceiling) == 4 * 3
    assert {r["demonstrator"] for r in ll} == {0, 1, 2, 3}
    assert "0" in e4["comparisons"] and "log_likelihood" in e4["comparisons"]["1"]
    report = (tmp_path / "on" / "report.md").read_text()
    assert "## Experiment 4: a new demonstrator" in report
    assert (tmp_path / "on" / "figures" / "cartpole_experiment4.png").stat().st_size > 0
    timings = json.loads((tmp_path / "on" / "timings.json").read_text())
    assert {"cartpole: experiment 4: folds", "cartpole: experiment 4: adaptations"} <= set(timings)

    def no_training(units, config):
        raise AssertionError("the unit file should cover this run")

    from droid_rl.protocol import backends

    monkeypatch.setattr(backends, "run_local", no_training)
    again = main([*TINY, "--out", str(tmp_path / "again"), "--cache", str(cache)])
    assert json.dumps(again) == json.dumps(on)


def test_a_unit_has_its_experiment4_jobs_only_with_the_flag():
    config = ProtocolConfig.paper(domains=("cartpole", "mars"), seeds=(0,))
    cart, mars = jobs.build_graph(config)
    assert cart.exp4_folds == 4 and mars.exp4_folds == 1
    assert len(cart.fold_specs()) == 4 * len(cart.methods)
    assert [s.name for s in mars.adapt_specs()] == [
        m for m in mars.methods if not m.startswith("ablation")]
    assert {s.kind for s in cart.exp4_specs()} == {"fold", "adapt", "exp4_reference"}
    off = jobs.build_graph(config.replace(exp4=False))
    assert all(u.exp4_folds == 0 and not u.exp4_specs() for u in off)
    assert [(u.methods, u.cql_runs) for u in off] == [(u.methods, u.cql_runs) for u in (cart, mars)]
    assert [u.recoveries for u in off] == [u.recoveries for u in (cart, mars)]
