"""studies/hypotheses.py decides the confirmatory run's hypotheses by the protocol's own tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("avril_batch", "avril_single", "msrd", "droid")


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("hypotheses", ROOT / "studies" / "hypotheses.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass resolves annotations through its module
    spec.loader.exec_module(module)
    return module


def _results(droid_shift: float, exp3_shift: float, counts: bool = True, at_bound=0.0) -> dict:
    """CartPole records of 20 demonstrations, seed 3: DROID's log-likelihood (Experiments 1-2) and
    true return (Experiment 3) moved by the shifts against three exchangeable baselines (small noise about one value)."""
    from droid_rl.protocol.experiments import EXP1, EXP2, EXP3

    rng = np.random.default_rng(0)
    records = []
    for experiment, metric, shift in (
        (EXP1, "log_likelihood", droid_shift),
        (EXP2, "log_likelihood", droid_shift),
        (EXP3, "true_return", exp3_shift),
    ):
        for demo in range(20):
            base = float(rng.normal())
            for method in METHODS:
                value = base + (shift if method == "droid" else 0.1 * float(rng.normal()))
                records.append({"domain": "cartpole", "seed": 3, "experiment": experiment,
                                "method": method, "demonstration": demo, "demonstrator": demo % 2,
                                "metric": metric, "value": value})
    posterior = [{"domain": "cartpole", "seed": 3, "method": m, "reward_log_std": -0.4,
                  "reward_log_std_at_bound": at_bound, "step": 999}
                 for m in ("droid", "ablation_3", "avril_single")]
    return {"config": {"domains": ["cartpole"]}, "records": records,
            "metrics": {"cartpole": {"log_likelihood": {}, "true_return": {}}},
            "experiment3_pool": {"cartpole": {"seeds": [3], "left_out": [], "counts": counts}},
            "posterior_diagnostic": posterior}


def test_a_significant_log_likelihood_loss_breaks_h_a_and_a_win_holds_it(study):
    (h_a, h_b, _), _ = study.decide(_results(droid_shift=-1.0, exp3_shift=1.0))
    assert h_a.held is False
    # each baseline, each of Experiments 1-2
    assert len(h_a.losses) == 6 and all("log_likelihood" in cell for cell in h_a.losses)
    assert h_b.held is True and len(h_b.checked) == 3
    (h_a, _, _), _ = study.decide(_results(droid_shift=1.0, exp3_shift=1.0))
    assert h_a.held is True and len(h_a.checked) == 6


def test_h_b_reads_only_domains_where_experiment_3_counts(study):
    (_, h_b, _), _ = study.decide(_results(droid_shift=1.0, exp3_shift=-1.0))
    assert h_b.held is False and len(h_b.losses) == 3
    (_, h_b, _), _ = study.decide(_results(droid_shift=1.0, exp3_shift=-1.0, counts=False))
    assert h_b.held is None and "does not count" in h_b.note


def test_h_c_fails_on_any_bounded_method_at_five_percent(study):
    (_, _, h_c), _ = study.decide(_results(1.0, 1.0, at_bound=0.0))
    # AVRIL Single has no anchored Enhancement 1: not part of H-c
    assert h_c.held is True and len(h_c.checked) == 2
    (_, _, h_c), _ = study.decide(_results(1.0, 1.0, at_bound=0.05))
    assert h_c.held is False and len(h_c.losses) == 2
    results = _results(1.0, 1.0)
    del results["posterior_diagnostic"]
    (_, _, h_c), _ = study.decide(results)
    assert h_c.held is None


def test_the_anchors_are_context_read_from_their_own_comparisons(study):
    """The anchors' verdicts come from results.json's "anchors" section (the report's own
    Friedman test with the baselines and anchors together), log-likelihood of Experiments 1-2 only,
    and never enter a hypothesis."""
    from droid_rl.protocol.experiments import EXP1, EXP3

    results = _results(droid_shift=1.0, exp3_shift=1.0)
    (h_a, _, _), context = study.decide(results)
    assert context == []
    results["anchors"] = {"verdicts": {"cartpole": [
        {"experiment": EXP1, "method": "bc", "metric": "log_likelihood", "verdict": "loss", "counted": True},
        {"experiment": EXP1, "method": "iq_learn", "metric": "kl", "verdict": "loss", "counted": True},
        {"experiment": EXP3, "method": "iq_learn", "metric": "log_likelihood", "verdict": "win", "counted": True},
    ]}}
    (h_a2, _, _), context = study.decide(results)
    assert context == ["cartpole Diverse Demonstration Modelling log_likelihood vs BC: loss"]
    assert (h_a2.held, h_a2.losses) == (h_a.held, h_a.losses) == (True, [])
