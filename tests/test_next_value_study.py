"""The next-value study runs each reading on the protocol's data, and the readings differ."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_next_value_study_trains_each_reading(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("next_value", ROOT / "studies" / "next_value.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    from droid_rl.protocol import ProtocolConfig

    small = ProtocolConfig.quick(cartpole_train=8, cartpole_heldout=8, cartpole_max_steps=30, cartpole_iterations=20)
    monkeypatch.setattr(study.ProtocolConfig, "quick", classmethod(lambda cls, **kw: small.replace(**kw)))
    rows = study.main(["--domains", "cartpole", "--seeds", "0", "--quick", "--out", str(tmp_path)])
    assert [r["reading"] for r in rows] == list(study.READINGS)
    # the three readings train different models on the same data
    assert len({r["policy_transferability/log_likelihood"] for r in rows}) == 3
    assert (tmp_path / "next_value.json").exists()
    # started again: every run is already there, so nothing trains and the rows are kept
    monkeypatch.setattr(study, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained")))
    assert study.main(["--domains", "cartpole", "--seeds", "0", "--quick", "--out", str(tmp_path)]) == rows
    # other sizes are refused, not mixed into the same file
    monkeypatch.setattr(study.ProtocolConfig, "quick",
                        classmethod(lambda cls, **kw: small.replace(cartpole_iterations=21, **kw)))
    with pytest.raises(SystemExit, match="other sizes"):
        study.main(["--domains", "cartpole", "--seeds", "0", "--quick", "--out", str(tmp_path)])
