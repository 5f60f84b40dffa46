"""Experiment 3 pooled over the seeds whose validity check passes (droid_rl.protocol.analysis
.experiment3_pool, analyse, and the report's wording), on synthetic records: 3, 2, 1 and 0 valid
seeds of three."""

from __future__ import annotations

import numpy as np
import pytest

from droid_rl.methods import PAPER_METHODS
from droid_rl.protocol import ProtocolConfig
from droid_rl.protocol.analysis import (
    Experiment3Pool,
    analyse,
    block_table,
    experiment3_pool,
)
from droid_rl.protocol.experiments import EXP1, EXP2, EXP3, NEGATED_REWARD, TRUE_REWARD
from droid_rl.protocol.report import droid_verdicts, results_of, summary_lines
from droid_rl.protocol.report_checks import validity_lines
from droid_rl.protocol.results import UnitOutput

SEEDS = (0, 1, 2)
N_DEMOS = 12
METRICS = ("kl", "frechet", "hausdorff", "log_likelihood", "true_return")  # CartPole's tested ones


def _check(valid: bool) -> dict:
    return {"valid": valid}


@pytest.mark.parametrize("n_valid, seeds, left_out, counts", [
    (3, (0, 1, 2), (), True),
    (2, (1, 2), (0,), True),
    (1, (2,), (0, 1), False),
    (0, (0, 1, 2), (0, 1, 2), False),  # none passes: every seed shown, nothing counted
])
def test_the_pooling_rule_on_three_seeds(n_valid, seeds, left_out, counts):
    checks = {s: _check(s >= 3 - n_valid) for s in SEEDS}
    assert experiment3_pool(checks) == Experiment3Pool(seeds=seeds, left_out=left_out,
                                                       counts=counts)


@pytest.mark.parametrize("n_seeds, n_valid, counts", [
    (1, 1, True), (1, 0, False), (2, 1, False), (2, 2, True), (4, 2, False), (4, 3, True),
    (6, 4, True), (6, 3, False),
])
def test_the_pooling_rule_asks_two_thirds_of_the_seeds(n_seeds, n_valid, counts):
    checks = {s: _check(s < n_valid) for s in range(n_seeds)}
    pool = experiment3_pool(checks)
    assert pool.counts == counts
    assert pool.seeds == (tuple(range(n_valid)) if n_valid else tuple(range(n_seeds)))


def _runs(invalid: set[int]) -> list[dict]:
    """One CartPole unit output per seed. Experiments 1-2: noise. Experiment 3: on a valid seed the
    true reward's CQL policy earns 450 (the demonstrators 470) against 50 for the negated reward's,
    and DROID's reward is clearly the best on every metric; on an invalid seed the true reward's
    policy is no better than the negated one's and DROID is clearly the worst."""
    rng = np.random.default_rng(0)
    runs = []
    for seed in SEEDS:
        bad = seed in invalid
        records = []

        def add(experiment, method, demo, metric, value, seed=seed, records=records):
            records.append({"domain": "cartpole", "seed": seed, "experiment": experiment,
                            "method": method, "demonstration": demo, "demonstrator": demo % 4,
                            "metric": metric, "value": float(value)})

        for demo in range(N_DEMOS):
            for experiment in (EXP1, EXP2):
                for m in PAPER_METHODS:
                    for metric in METRICS:
                        add(experiment, m, demo, metric, rng.normal(1.0, 0.1))
            true = rng.normal(450.0, 5.0)
            add(EXP3, TRUE_REWARD, demo, "true_return", true)
            add(EXP3, TRUE_REWARD, demo, "expert_true_return", 470.0)
            add(EXP3, NEGATED_REWARD, demo, "true_return", true + 1 if bad else rng.normal(50, 5))
            add(EXP3, NEGATED_REWARD, demo, "expert_true_return", 470.0)
            for m in PAPER_METHODS:
                for metric in METRICS:
                    better = 2.0 if metric in ("log_likelihood", "true_return") else -2.0
                    shift = (-better if bad else better) if m == "droid" else 0.0
                    add(EXP3, m, demo, metric, rng.normal(1.0, 0.1) + shift)
        features = (rng.normal(size=(N_DEMOS, 4)), np.arange(N_DEMOS) % 4)
        runs.append(UnitOutput(records=records, recovery=[], features=features, curves=[],
                               seconds=0.0, cached_jobs=0, jobs=0, stage_seconds={}))
    return runs


CONFIG = ProtocolConfig.quick(domains=("cartpole",), seeds=SEEDS, permutations=149)


@pytest.mark.parametrize("invalid", [set(), {0}, {0, 1}])
def test_experiment3_tests_pool_the_valid_seeds_and_the_report_names_the_rest(invalid):
    runs = _runs(invalid)
    stats = analyse("cartpole", runs, CONFIG)
    valid = [s for s in SEEDS if s not in invalid]
    assert ({s: c["valid"] for s, c in stats.validity.items()}
            == {s: s not in invalid for s in SEEDS})
    pool = stats.experiment3_pool
    assert pool.seeds == tuple(valid) and pool.left_out == tuple(sorted(invalid))
    assert stats.experiment3_valid == (len(valid) >= 2)
    # Experiment 3's blocks are the valid seeds' demonstrations; Experiments 1-2 keep every seed
    for metric in METRICS:
        assert len(stats.tables[(EXP3, "paper")][metric]) == len(valid) * N_DEMOS
        assert len(stats.tables[(EXP1, "paper")][metric]) == len(SEEDS) * N_DEMOS
    assert {r["seed"] for r in stats.records if r["experiment"] == EXP3} == set(valid)
    table, _ = block_table(stats.records, "cartpole", EXP3, "kl", list(PAPER_METHODS))
    assert len(table) == len(valid) * N_DEMOS
    # the left-out seeds' reversed rewards do not enter: DROID wins Experiment 3 everywhere
    exp3 = [v for v in droid_verdicts("cartpole", stats) if v["experiment"] == EXP3]
    assert exp3 and all(v["verdict"] == "win" for v in exp3)
    assert all(v["counted"] == (len(valid) >= 2) for v in exp3)

    lines = "\n".join(validity_lines({"cartpole": stats}))
    summary = "\n".join(summary_lines("cartpole", stats))
    # a CartPole-only report states CartPole's absolute criterion and not Mars's
    assert "90 % of the demonstrators' own true return (CartPole)." in lines
    assert "Mars" not in lines
    if not invalid:
        assert "CartPole: Experiment 3 pools every seed (0, 1, 2)." in lines
        assert "left out" not in lines
    else:
        for seed in invalid:  # each left-out seed, with its check's figures
            c = stats.validity[seed]
            assert f"seed {seed} (true return {c['true_return_mean']:.3f} against " in lines
            assert (f"p {c['p_value']:.3g}; the true reward's policy is not significantly "
                    "better") in lines
        assert f"pools seeds {', '.join(map(str, valid))}" in lines
    assert ("Experiment 3 is invalid on CartPole" in summary) == (len(valid) < 2)
    if len(valid) == 1:
        assert "does not count (fewer than two thirds of the seeds pass)" in lines
    pooled = results_of(CONFIG, {"cartpole": runs}, {"cartpole": stats})["experiment3_pool"]
    assert pooled == {"cartpole": {"seeds": tuple(valid), "left_out": tuple(sorted(invalid)),
                                   "counts": len(valid) >= 2}}
