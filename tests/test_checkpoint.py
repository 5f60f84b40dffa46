"""Checkpoints: atomic files, corruption detection, fallback, and bitwise resume after SIGKILL.

The resume tests run training in a real subprocess, kill it with ``SIGKILL`` at a random
iteration while it trains, resume it in a second subprocess and compare the final parameters with
an uninterrupted run (in this process) using ``torch.equal``: on CPU a resumed run must be
*bitwise* the run that never stopped.
"""

from __future__ import annotations

import importlib.util
import io
import json
import os
import random
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import raw_demos
from droid_rl.checkpoint import (
    CHECKPOINT_FORMAT,
    Checkpointer,
    CheckpointWarning,
    capture_rng_state,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from droid_rl.data import make_demonstrations, make_replay_buffer, save_demonstrations
from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.methods import build_loss
from droid_rl.training import TrainingConfig, train_offline

ROOT = Path(__file__).resolve().parents[1]

# The child program. The parent imports the same file to run the uninterrupted reference, so both
# sides execute exactly the same training code.
CHILD = r'''
"""Train a tiny CartPole-sized DROID or CQL model with checkpoints; print one line per step."""
import sys
import time

import torch

torch.set_num_threads(1)  # the same as the test process (conftest): same float reductions

import droid_rl.downstream as downstream
from droid_rl.data import load_demonstrations, make_replay_buffer
from droid_rl.methods import build_loss
from droid_rl.training import TrainingConfig, train_offline

ITERATIONS = 48
INTERVAL = 7  # not a divisor of ITERATIONS: the last checkpoint is the final one


def run(mode, data, ckpt, delay=0.0, emit=None):
    """Train; returns the final loss state dict (online and target parameters for CQL)."""
    demos, _ = load_demonstrations(data)
    seen = []

    def tick(step):
        if emit is not None:
            if not seen:
                emit(f"first {step}")
            emit(f"step {step}")
        seen.append(step)
        if delay:
            time.sleep(delay)

    if mode == "droid":
        torch.manual_seed(0)
        loss = build_loss("droid", n_demonstrators=2, obs_dim=4, n_actions=2, hidden=(16, 16))
        training = TrainingConfig(iterations=ITERATIONS, lr=1e-2, batch_size=16, seed=0)
        train_offline(loss, demos, training=training, progress=False,
                      checkpoint_dir=ckpt, checkpoint_interval=INTERVAL,
                      callback=lambda step, losses: tick(step), config={"seed": 0})
        return loss.state_dict()

    # CQL: train_cql itself, with its SoftUpdate target network. train_cql has no callback argument
    # of its own, so its call of train_offline is wrapped to report the steps and hand us the loss.
    grabbed = {}
    inner = downstream.train_offline

    def reporting_train_offline(loss_module, *args, callback=None, **kwargs):
        grabbed["loss"] = loss_module

        def report(step, losses):
            callback(step, losses)  # the SoftUpdate step
            tick(step)

        return inner(loss_module, *args, callback=report, **kwargs)

    downstream.train_offline = reporting_train_offline
    policy = downstream.train_cql(demos, n_actions=2, iterations=ITERATIONS, batch_size=16, n_atoms=11,
                                  hidden=(16, 16), lr=1e-2, tau=0.1, seed=0,
                                  checkpoint_dir=ckpt, checkpoint_interval=INTERVAL)
    downstream.train_offline = inner
    state = dict(policy.actor.state_dict())
    state.update({f"loss.{k}": v for k, v in grabbed["loss"].state_dict().items()})
    return state


if __name__ == "__main__":
    mode, data, ckpt, out, delay = sys.argv[1:6]
    state = run(mode, data, ckpt, float(delay), emit=lambda line: print(line, flush=True))
    torch.save(state, out)
    print("done", flush=True)
'''


def _child_module(tmp_path: Path):
    path = tmp_path / "resume_child.py"
    path.write_text(CHILD)
    spec = importlib.util.spec_from_file_location("resume_child", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return path, module


def _cartpole_sized_data(tmp_path: Path) -> Path:
    """Synthetic CartPole-shaped demonstrations (4-d states, 2 actions, 2 demonstrators, rewards)."""
    raw = raw_demos((3, 3), steps=10, obs_dim=4, n_actions=2, seed=3)
    raw["next/reward"] = np.random.default_rng(3).normal(size=len(raw["action"])).astype(np.float32)
    return save_demonstrations(make_demonstrations(raw, n_actions=2), tmp_path / "data", n_actions=2)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["OMP_NUM_THREADS"] = "1"
    return env


@pytest.mark.parametrize("mode", ["droid", "cql"])
@pytest.mark.slow
def test_sigkill_at_a_random_iteration_then_resume_is_bitwise_identical(tmp_path, mode, record_property):
    """A real process killed with SIGKILL mid-training and resumed ends bitwise equal to one never killed."""
    script, child = _child_module(tmp_path)
    data = _cartpole_sized_data(tmp_path)
    ckpt = tmp_path / "ckpt"
    # a fresh random iteration each run, after the first checkpoint (so there is one to resume from)
    kill_at = random.Random().randint(child.INTERVAL, child.ITERATIONS - 6)

    proc = subprocess.Popen(
        [sys.executable, str(script), mode, str(data), str(ckpt), str(tmp_path / "killed.pt"), "0.03"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp_path,
    )
    try:
        for line in proc.stdout:
            if line.strip() == f"step {kill_at}":
                os.kill(proc.pid, signal.SIGKILL)
                break
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == -signal.SIGKILL, f"child was not killed (rc {rc}): {proc.stderr.read()[-2000:]}"
    assert not (tmp_path / "killed.pt").exists()
    saved = sorted(int(p.name[5:14]) for p in ckpt.glob("ckpt-*.pt"))
    assert saved and max(saved) < child.ITERATIONS, f"kill at {kill_at} did not interrupt training: {saved}"
    resume_from = max(saved)

    done = subprocess.run(
        [sys.executable, str(script), mode, str(data), str(ckpt), str(tmp_path / "resumed.pt"), "0"],
        capture_output=True, text=True, env=_env(), cwd=tmp_path, timeout=120, check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    first = int(next(line for line in done.stdout.splitlines() if line.startswith("first ")).split()[1])
    # it resumed where the last checkpoint left it, not from scratch
    assert first == resume_from > 0

    reference = child.run(mode, str(data), str(tmp_path / "reference_ckpt"))
    resumed = torch.load(tmp_path / "resumed.pt", weights_only=True)
    assert resumed.keys() == reference.keys()
    if mode == "cql":
        assert any(k.startswith("loss.target_") for k in resumed)  # the target network is compared too
    different = [k for k in reference if not torch.equal(reference[k], resumed[k])]
    assert not different, f"{mode}: killed at step {kill_at}, resumed from {resume_from}; differ: {different}"
    record_property("kill_at", kill_at)
    record_property("resumed_from", resume_from)
    print(f"\n[resume {mode}] SIGKILL after step {kill_at}, resumed from iteration {resume_from}: "
          f"{len(reference)} tensors bitwise equal")


# --------------------------------------------------------------------------------------------------
# in-process checkpoint behaviour
# --------------------------------------------------------------------------------------------------


@pytest.fixture
def demos():
    return make_demonstrations(raw_demos((3, 3), steps=6, obs_dim=4, n_actions=2, seed=5), n_actions=2)


#: _train's settings, for 20 steps
_TRAINING_20 = TrainingConfig(iterations=20, lr=1e-2, batch_size=8, seed=1)


def _train(demos, iterations, ckpt=None, *, interval=5, hidden=(8,), config=None, resume=True, method="droid"):
    torch.manual_seed(0)
    loss = build_loss(method, n_demonstrators=2, obs_dim=4, n_actions=2, hidden=hidden)
    training = TrainingConfig(iterations=iterations, lr=1e-2, batch_size=8, seed=1)
    history = train_offline(loss, demos, training=training, progress=False, log_interval=3,
                            checkpoint_dir=ckpt, checkpoint_interval=interval, config=config, resume=resume)
    return loss, history


def _equal_states(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_checkpoints_are_kept_two_at_a_time_and_hold_the_documented_entries(tmp_path, demos):
    _train(demos, 17, tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    # every 5 iterations and at the end; the newest and the previous good one are kept
    assert names == ["ckpt-000000015.pt", "ckpt-000000017.pt"]
    state = load_checkpoint(tmp_path / names[-1])
    assert state["format"] == CHECKPOINT_FORMAT and state["iteration"] == 17
    assert {"model", "optimizer", "rng", "config", "history", "state_objects"} <= state.keys()
    assert {"torch", "numpy", "python", "replay_buffer"} <= state["rng"].keys()
    assert state["optimizer"]["state"][0]["step"] == 17  # Adam's step counter
    assert state["config"]["build"]["method"]["name"] == "droid"


def test_resume_after_a_clean_stop_matches_one_run_and_a_finished_run_is_a_no_op(tmp_path, demos):
    reference, ref_history = _train(demos, 23)
    _train(demos, 23, tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    again, history = _train(demos, 23, tmp_path)  # complete: loads the final checkpoint, trains nothing
    assert _equal_states(again, reference) and history == ref_history
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


@pytest.mark.parametrize("damage", ["truncate", "flip a payload byte", "empty", "garbage"])
def test_damaged_latest_checkpoint_falls_back_to_the_previous_good_one(tmp_path, demos, damage):
    reference, _ = _train(demos, 30)
    _train(demos, 20, tmp_path)  # ckpt 15 and 20
    latest = tmp_path / "ckpt-000000020.pt"
    raw = latest.read_bytes()
    if damage == "truncate":
        latest.write_bytes(raw[: len(raw) // 2])
    elif damage == "flip a payload byte":
        latest.write_bytes(raw[:-100] + bytes([raw[-100] ^ 0x01]) + raw[-99:])
    elif damage == "empty":
        latest.write_bytes(b"")
    else:
        latest.write_bytes(os.urandom(len(raw)))
    with pytest.raises(CheckpointError, match="path"):
        load_checkpoint(latest)
    with pytest.warns(CheckpointWarning, match="ckpt-000000020"):
        resumed, _ = _train(demos, 30, tmp_path)
    # continued from 15, not from the damaged 20 and not from scratch, and ended like a clean run
    assert _equal_states(resumed, reference)


def test_all_checkpoints_damaged_raises_and_leaves_the_model_untouched(tmp_path, demos):
    _train(demos, 10, tmp_path)
    for p in tmp_path.glob("ckpt-*.pt"):
        p.write_bytes(p.read_bytes()[:-1])
    torch.manual_seed(0)
    loss = build_loss("droid", n_demonstrators=2, obs_dim=4, n_actions=2, hidden=(8,))
    fresh = {k: v.clone() for k, v in loss.state_dict().items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CheckpointWarning)
        with pytest.raises(CheckpointError, match="checkpoint_dir: no valid checkpoint"):
            train_offline(loss, demos, training=_TRAINING_20, progress=False,
                          checkpoint_dir=tmp_path, checkpoint_interval=5)
    assert all(torch.equal(v, fresh[k]) for k, v in loss.state_dict().items())


def test_checkpoint_of_another_model_or_config_is_refused_without_touching_the_model(tmp_path, demos):
    _train(demos, 10, tmp_path, hidden=(8,))
    torch.manual_seed(0)
    other = build_loss("droid", n_demonstrators=2, obs_dim=4, n_actions=2, hidden=(6,))
    fresh = {k: v.clone() for k, v in other.state_dict().items()}
    with pytest.raises(CheckpointError, match="config"):
        train_offline(other, demos, training=_TRAINING_20, progress=False,
                      checkpoint_dir=tmp_path)
    assert all(torch.equal(v, fresh[k]) for k, v in other.state_dict().items())
    with pytest.raises(CheckpointError, match="config"):
        _train(demos, 20, tmp_path, config={"seed": 99})
    with pytest.raises(CheckpointError, match="iterations"):
        _train(demos, 5, tmp_path)  # the checkpoint is already past the requested length


def test_model_mismatch_with_matching_config_is_refused_before_loading(tmp_path, demos):
    """Even a checkpoint whose config matches is checked tensor by tensor before anything is copied."""
    _train(demos, 10, tmp_path)
    path = tmp_path / "ckpt-000000010.pt"
    state = load_checkpoint(path)
    key = next(iter(state["model"]))
    state["model"][key] = torch.zeros(3)
    save_checkpoint(path, {k: v for k, v in state.items() if k != "format"})
    (tmp_path / "ckpt-000000005.pt").unlink()
    torch.manual_seed(0)
    loss = build_loss("droid", n_demonstrators=2, obs_dim=4, n_actions=2, hidden=(8,))
    fresh = {k: v.clone() for k, v in loss.state_dict().items()}
    with pytest.raises(CheckpointError, match="model"):
        train_offline(loss, demos, training=_TRAINING_20, progress=False,
                      checkpoint_dir=tmp_path, checkpoint_interval=5)
    assert all(torch.equal(v, fresh[k]) for k, v in loss.state_dict().items())


def test_resume_false_never_overwrites_an_existing_run(tmp_path, demos):
    _train(demos, 10, tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(CheckpointError, match="checkpoint_dir"):
        _train(demos, 10, tmp_path, resume=False)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_pickled_code_in_a_checksummed_checkpoint_is_not_executed(tmp_path):
    """A file with a *valid* header around a pickle of arbitrary objects is still refused."""
    body = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "evil": Checkpointer(tmp_path)}, body)
    import hashlib

    data = body.getvalue()
    path = tmp_path / "ckpt-000000001.pt"
    path.write_bytes(b"DROID-RL-CHECKPOINT/1\nsha256=%s size=%d\n" % (hashlib.sha256(data).hexdigest().encode(), len(data)) + data)
    with pytest.raises(CheckpointError, match="unreadable payload"):
        load_checkpoint(path)


def test_failed_write_leaves_the_old_checkpoint_and_no_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / "ckpt-000000001.pt"
    save_checkpoint(path, {"iteration": 1, "x": torch.ones(2)})
    before = path.read_bytes()

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(CheckpointError, match="path"):
        save_checkpoint(path, {"iteration": 1, "x": torch.zeros(2)})
    monkeypatch.undo()
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == [path.name]
    with pytest.raises(ConfigError, match=r"state\['x'\]"):  # not plain data: refused before writing
        save_checkpoint(path, {"iteration": 1, "x": np.ones(2)})
    assert path.read_bytes() == before


def test_stale_temporary_file_of_a_killed_write_is_ignored_and_cleaned(tmp_path, demos):
    tmp_path.joinpath(".tmp-ckpt-000000005.pt.999999").write_bytes(b"half a checkpoint")
    assert Checkpointer(tmp_path).load_latest() is None  # not mistaken for a checkpoint
    _train(demos, 5, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt-000000005.pt"]


def test_rng_state_round_trip_covers_torch_numpy_python_and_the_buffer(demos):
    buffer = make_replay_buffer(demos, batch_size=4, seed=3)
    state = capture_rng_state(buffer)

    def draws():
        return (torch.rand(3), np.random.rand(3), random.random(), buffer.sample()["action"].clone())

    first = draws()
    restore_rng_state(state, buffer)
    second = draws()
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert first[2] == second[2] and torch.equal(first[3], second[3])
    with pytest.raises(CheckpointError, match="replay_buffer"):
        restore_rng_state(state, make_replay_buffer(demos, batch_size=4))  # buffer without own generator


def test_bad_checkpoint_arguments_raise_config_error(tmp_path, demos):
    with pytest.raises(ConfigError, match="checkpoint_interval"):
        _train(demos, 5, tmp_path, interval=0)
    with pytest.raises(ConfigError, match="config"):
        _train(demos, 5, tmp_path, config={"out": Path("x")})
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match="checkpoint_dir"):
        _train(demos, 5, tmp_path / "file")


def test_checkpoint_overhead_is_small_for_small_runs(tmp_path, demos):
    """One save of a CartPole-sized DROID model is cheap; at the default interval it is noise."""
    loss, _ = _train(demos, 1, None, hidden=(64, 64))
    buffer = make_replay_buffer(demos, batch_size=8, seed=1)
    opt = torch.optim.Adam(loss.parameters())
    total_loss = sum(v for k, v in loss(buffer.sample()).items() if k.startswith("loss_"))
    total_loss.backward()
    opt.step()
    ck = Checkpointer(tmp_path, interval=100)
    state = {"model": loss.state_dict(), "optimizer": opt.state_dict(), "rng": capture_rng_state(buffer),
             "config": {}, "history": [], "state_objects": {}}
    t = time.perf_counter()
    for i in range(1, 6):
        ck.save(i, state)
    per_save = (time.perf_counter() - t) / 5
    t = time.perf_counter()
    _train(demos, 50, None, hidden=(64, 64))
    per_step = (time.perf_counter() - t) / 50
    print(f"\n[checkpoint overhead] {per_save * 1e3:.1f} ms per save, {per_step * 1e3:.1f} ms per step: "
          f"{100 * per_save / (100 * per_step):.1f}% at interval 100")
    # generous bounds (shared CI cores): a save costs less than 25 training steps
    assert per_save < 0.5 and per_save < 25 * per_step
    # the json-able summary the reliability note quotes
    (tmp_path / "overhead.json").write_text(json.dumps({"per_save_s": per_save, "per_step_s": per_step}))
