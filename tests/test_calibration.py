"""The downstream calibration study: its choice rule and a tiny end-to-end run."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from droid_rl.protocol import jobs

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def calibrate():
    spec = importlib.util.spec_from_file_location("calibrate_downstream", ROOT / "studies" / "calibrate_downstream.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(seed, w, valid, achieved, it=1000, lr=1e-4):
    return {"seed": seed, "cql_weight": w, "reward_scale": "none", "lr": lr, "iterations": it, "coverage": "yes",
            "valid": valid, "achieved": achieved}


@pytest.mark.slow
def test_choice_prefers_settings_valid_on_every_seed_then_the_best_criterion(calibrate):
    grid = [dict(cql_weight=w, reward_scale="none", lr=1e-4, iterations=1000, coverage="yes") for w in (0.1, 1.0, 3.0)]
    rows = [_row(0, 0.1, True, 0.95), _row(1, 0.1, True, 0.93),
            _row(0, 1.0, True, 0.99), _row(1, 1.0, False, 0.99),   # best criterion, but invalid on seed 1
            _row(0, 3.0, True, 0.97), _row(1, 3.0, True, 0.97)]
    choice = calibrate.choose(rows, grid)
    assert choice["cql_weight"] == 3.0 and choice["passes_everywhere"]
    rows = [dict(r, valid=False) for r in rows]
    choice = calibrate.choose(rows, grid)
    assert choice["cql_weight"] == 1.0 and not choice["passes_everywhere"]


@pytest.mark.slow
def test_tiny_calibration_writes_its_table(calibrate, tmp_path):
    out = calibrate.main(["--domain", "cartpole", "--seeds", "3", "--train", "8", "--heldout", "8",
                          "--max-steps", "40", "--iterations", "20", "--cql-weights", "1", "--reward-scales", "none",
                          "--lrs", "1e-3", "--coverage-episodes", "8", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "cartpole.json").read_text())
    assert saved["choice"] == out["choice"] and len(saved["rows"]) == 1
    assert saved["rows"][0]["n"] == 8  # one pair per held-out episode
    assert saved["sizes"]["coverage_episodes"] == 8 and saved["sizes"]["random_action_share"] == 0.3
    assert "| 3 | 1 | none |" in (tmp_path / "cartpole.md").read_text()


@pytest.mark.slow
def test_lunar_lander_calibration_runs_the_protocols_anchor_jobs(calibrate, tmp_path, monkeypatch, capsys):
    """The study's CQL runs are the protocol's anchor jobs (cached under the sweep's own names, so a
    stopped study picks them up), and a size flag of another domain is refused."""
    argv = ["--domain", "lunarlander", "--seeds", "3", "--train", "8", "--heldout", "8",
            "--max-steps", "40", "--iterations", "5", "--cql-weights", "0.1", "--reward-scales", "max",
            "--lrs", "1e-3", "--coverage-episodes", "4", "--cache", str(tmp_path / "cache"),
            "--out", str(tmp_path / "a")]
    first = calibrate.main(argv)
    (row,) = first["rows"]
    assert row["n"] == 8 and first["sizes"]["max_steps"] == 40
    assert row["means"]["true_reward"]["true_return"] == pytest.approx(row["true_return_mean"])
    assert 0 <= row["means"]["negated_true_reward"]["landed"] <= 1
    # per pilot (2 held-out episodes each), the pilots' means average to the reward's mean
    per = row["per_demonstrator"]["true_reward"]
    assert sorted(per) == ["0", "1", "2", "3"]
    assert np.mean([per[i]["length"] for i in per]) == pytest.approx(row["means"]["true_reward"]["length"])
    assert all(1 <= per[i]["length"] <= 40 for i in per)
    kept = sorted(p.name.rsplit("-", 1)[0] for p in (tmp_path / "cache" / "lunarlander" / "seed3").glob("*.pt"))
    assert kept == [f"cql-{name}-{i}" for name in ("negated_true_reward", "true_reward") for i in range(4)]

    def no_training(*args, **kwargs):
        raise AssertionError("the cached runs were trained again")

    monkeypatch.setattr(jobs, "cql_group_job", no_training)
    again = calibrate.main([*argv[:-1], str(tmp_path / "b")])
    assert again["rows"] == first["rows"]
    with pytest.raises(SystemExit):
        calibrate.parse_args(["--domain", "mars", "--train", "8"])
    # the rows name the support they ran with; a domain without the setting refuses the flag
    assert row["support"] == "data_returns"
    assert calibrate.parse_args(["--domain", "lunarlander", "--support", "reward_bound"]).support == "reward_bound"
    with pytest.raises(SystemExit):
        calibrate.parse_args(["--domain", "cartpole", "--support", "data_returns"])
    assert "--support: not a setting of --domain cartpole" in capsys.readouterr().err


def test_headroom_study_scores_ceiling_above_floor(tmp_path):
    spec = importlib.util.spec_from_file_location("headroom", ROOT / "studies" / "headroom.py")
    headroom = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(headroom)
    out = headroom.main(["--domains", "cartpole", "--cartpole-train", "8", "--cartpole-heldout", "8",
                         "--cartpole-max-steps", "80", "--out", str(tmp_path)])
    held = out["cartpole"]["0"]["heldout"]
    assert held["true_return"]["separates"] and held["true_return"]["ceiling"] > held["true_return"]["floor"]
    assert held["log_likelihood"]["floor"] == pytest.approx(-0.6931, abs=1e-4)
    assert "| cartpole | 0 | heldout | true_return |" in (tmp_path / "headroom.md").read_text()
