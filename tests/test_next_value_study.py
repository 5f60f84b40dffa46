"""The next-value study runs each reading on the protocol's data, and the readings differ."""

from __future__ import annotations

import importlib.util
import json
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
    assert study.READINGS[:4] == ("expected/through", "expected/detached", "soft/through",
                                  "soft/detached")
    # {expected, soft} x {through, detached}: each reading is the config it names
    droid = study.get_method("droid")
    for reading in study.READINGS[:4]:
        cfg = study.method_of(reading)
        assert (cfg.next_action, cfg.next_value_gradient) == tuple(reading.split("/"))
        assert cfg == study.dataclasses.replace(droid, next_action=cfg.next_action,
                                                next_value_gradient=cfg.next_value_gradient)
    assert study.method_of("ablation_3") == study.get_method("ablation_3")
    # the five readings train different models on the same data, and each reports its posterior
    assert len({r["policy_transferability/log_likelihood"] for r in rows}) == 5
    for r in rows:
        assert -5 <= r["reward_log_std"] <= 5 and 0 <= r["reward_log_std_at_bound"] <= 1
    assert "| soft/detached |" in study.table(rows)
    assert (tmp_path / "next_value.json").exists()
    # started again: every run is already there, so nothing trains and the rows are kept
    monkeypatch.setattr(study, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained")))
    assert study.main(["--domains", "cartpole", "--seeds", "0", "--quick", "--out", str(tmp_path)]) == rows
    # other sizes are refused, not mixed into the same file
    monkeypatch.setattr(study.ProtocolConfig, "quick",
                        classmethod(lambda cls, **kw: small.replace(cartpole_iterations=21, **kw)))
    with pytest.raises(SystemExit, match="other sizes"):
        study.main(["--domains", "cartpole", "--seeds", "0", "--quick", "--out", str(tmp_path)])
    # a file of the earlier three-reading study is refused as well
    old = tmp_path / "old"
    old.mkdir()
    (old / "next_value.json").write_text(json.dumps({"sizes": study.sizes(small), "rows": [],
                                                     "seconds": 0.0}))
    with pytest.raises(SystemExit, match="earlier"):
        study.main(["--domains", "cartpole", "--seeds", "0", "--quick", "--out", str(old)])
