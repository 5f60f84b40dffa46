"""The downstream calibration study: its choice rule and a tiny end-to-end run."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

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
