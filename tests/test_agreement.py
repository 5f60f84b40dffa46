"""droid_rl.protocol.agreement: whether two runs tell the same story, and benchmarks/device_seed.py,
which checks one unit run on a device against a reference report."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from droid_rl import protocol
from droid_rl.errors import DroidInputError
from droid_rl.methods import PAPER_METHODS
from droid_rl.protocol.agreement import agreement
from droid_rl.protocol.experiments import EXP1, EXP2

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("kl", "frechet", "hausdorff", "log_likelihood", "true_return")  # CartPole's


def synthetic(seeds=(0,), n_demos: int = 30, seed: int = 0, config: dict | None = None) -> dict:
    """A results.json content for CartPole Experiments 1-2: DROID clearly best on KL (lower is
    better), every method alike (noise only) on the other metrics."""
    rng = np.random.default_rng(seed)
    records = []
    for s in seeds:
        for experiment in (EXP1, EXP2):
            for d in range(n_demos):
                for m in PAPER_METHODS:
                    for metric in METRICS:
                        value = rng.normal(1.0, 0.1)
                        if metric == "kl":
                            value += 0.0 if m == "droid" else 1.0 + 0.2 * PAPER_METHODS.index(m)
                        records.append({"domain": "cartpole", "seed": s, "experiment": experiment,
                                        "method": m, "demonstration": d, "demonstrator": d % 4,
                                        "metric": metric, "value": float(value)})
    return {"config": dict(config or {"cartpole_iterations": 1000}), "records": records}


def test_a_run_agrees_with_itself_and_with_its_own_seeds_of_a_larger_report():
    one = synthetic()
    check = agreement(one, one)
    assert check["agree"] and check["cells"] == [["cartpole", 0]]
    # 3 baselines x 5 metrics x 2 experiments; DROID wins KL against each baseline
    assert len(check["verdicts"]) == 30
    assert check["tallies"]["cartpole"]["reference"] == {"win": 6, "tie": 24, "loss": 0}
    assert check["validity"] == {"cartpole": {"0": {"reference": None, "other": None}}}

    both = synthetic(seeds=(0, 1))
    seed0 = dict(both, records=[r for r in both["records"] if r["seed"] == 0])
    sub = agreement(both, seed0)
    assert sub["agree"] and sub["cells"] == [["cartpole", 0]]
    assert all(r["reference_n"] == 30 for r in sub["means"])


def test_a_mean_moved_past_its_standard_error_is_named():
    ref = synthetic()
    moved = json.loads(json.dumps(ref))
    for r in moved["records"]:
        if r["method"] == "msrd" and r["metric"] == "true_return" and r["experiment"] == EXP2:
            r["value"] += 0.2  # the sample s.d. is 0.1 over 30 demonstrations: s.e. of the difference ~0.026
    check = agreement(ref, moved)
    outside = [r for r in check["means"] if not r["within"]]
    assert [(r["experiment"], r["method"], r["metric"]) for r in outside] == [(EXP2, "msrd", "true_return")]
    assert outside[0]["difference"] == pytest.approx(0.2)
    assert not check["means_within_se"] and not check["agree"]

    # a missing record changes n: not the same cell, whatever the mean
    fewer = json.loads(json.dumps(ref))
    fewer["records"] = [r for r in fewer["records"]
                        if not (r["method"] == "avril_batch" and r["metric"] == "kl" and r["demonstration"] == 0
                                and r["experiment"] == EXP1)]
    rows = [r for r in agreement(ref, fewer)["means"] if not r["within"]]
    assert [(r["method"], r["metric"], r["reference_n"], r["other_n"]) for r in rows] == [("avril_batch", "kl", 30, 29)]

    # a metric with no finite value in either run is equally undefined in both; in one run only, not
    def undefined(run):
        out = json.loads(json.dumps(run))
        for r in out["records"]:
            if r["method"] == "msrd" and r["metric"] == "frechet":
                r["value"] = float("nan")
        return out
    assert agreement(undefined(ref), undefined(ref))["means_within_se"]
    rows = [r for r in agreement(ref, undefined(ref))["means"] if not r["within"]]
    assert {(r["method"], r["metric"], r["other_n"]) for r in rows} == {("msrd", "frechet", 0)}


def test_a_flipped_verdict_is_named_with_both_p_values():
    ref = synthetic()
    flipped = json.loads(json.dumps(ref))
    for r in flipped["records"]:
        if r["metric"] == "kl" and r["experiment"] == EXP1:
            r["value"] = -r["value"]  # DROID now has the largest (worst) KL of every demonstration
    check = agreement(ref, flipped)
    differ = [r for r in check["verdicts"] if r["reference"] != r["other"]]
    assert {(r["experiment"], r["metric"], r["reference"], r["other"]) for r in differ} == {(EXP1, "kl", "win", "loss")}
    assert len(differ) == 3 and all(r["reference_p"] < 0.05 and r["other_p"] < 0.05 for r in differ)
    assert not check["same_verdicts"] and not check["agree"]
    assert check["tallies"]["cartpole"]["other"]["loss"] == 3


def test_config_differences_are_reported_not_judged():
    ref, other = synthetic(config={"cartpole_iterations": 1000, "device": "cpu"}), synthetic(
        config={"cartpole_iterations": 3, "device": "cuda"})
    check = agreement(ref, other)
    assert check["config_differences"] == {"cartpole_iterations": [1000, 3]} and check["agree"]


@pytest.mark.parametrize("bad", [{}, {"records": []}, {"records": [{"domain": "cartpole"}]}, [1, 2]])
def test_a_run_without_records_is_named(bad):
    with pytest.raises(DroidInputError, match="other"):
        agreement(synthetic(), bad)


def test_runs_without_a_common_cell_are_refused():
    with pytest.raises(DroidInputError, match="share no"):
        agreement(synthetic(seeds=(0,)), synthetic(seeds=(1,)))


@pytest.mark.slow
def test_device_seed_checks_a_unit_against_a_reference_report(tmp_path, capsys):
    """The script on the CPU, tiny sizes, against a report of the same unit: the same seed trains
    the same networks, so everything agrees; against a run of another size, config_differences
    names the field."""
    # the agreement reads the paper's records alone, so the pieces beyond them are left off
    sizes = ["--cartpole-train", "8", "--cartpole-heldout", "8", "--cartpole-max-steps", "20",
             "--cartpole-iterations", "2", "--cartpole-cql-iterations", "2", "--permutations", "149",
             "--no-shaping-recovery", "--no-exp4"]
    reference = tmp_path / "reference"
    protocol.main(["--domains", "cartpole", "--seeds", "0", "--no-progress", "--out", str(reference), *sizes])
    spec = importlib.util.spec_from_file_location("device_seed", ROOT / "benchmarks" / "device_seed.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    capsys.readouterr()
    out = tmp_path / "device"
    summary = script.main(["--device", "cpu", "--domain", "cartpole", "--seed", "0", "--reference",
                           str(reference / "results.json"), "--out", str(out), "--", *sizes])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last == summary and summary["agree"] and summary["verdicts_differ"] == 0
    assert summary["n_means"] > 0 and summary["wall_s"] > 0 and summary["device_name"] == "cpu"
    saved = json.loads((out / "agreement.json").read_text())
    assert saved["agree"] and saved["config_differences"] == {} and saved["cells"] == [["cartpole", 0]]
