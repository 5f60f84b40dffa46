"""Offline training: train_offline, the torchrl Trainer adapter, saved models, loggers, configs."""

from __future__ import annotations

import csv
import dataclasses
import io
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from droid_rl.data import make_demonstrations, make_replay_buffer
from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.loggers import make_logger
from droid_rl.methods import (
    ANCHORS,
    METHODS,
    build_loss,
    get_method,
    load_method,
    save_method,
)
from droid_rl.model_file import load_model, save_model
from droid_rl.trainer import make_offline_trainer
from droid_rl.training import TrainingConfig, total_loss, train_offline

OBS, ACT = 2, 2


def learnable_demos(n_episodes=8, steps=6, seed=0):
    """Two demonstrators with different deterministic strategies: demonstrator 0 plays
    ``obs[0] > 0``, demonstrator 1 plays ``obs[1] > 0``. Learnable from the data alone."""
    rng = np.random.default_rng(seed)
    rows, nxt = [], []
    for e in range(n_episodes):
        base = e * (steps + 1)
        rows += list(range(base, base + steps))
        nxt += list(range(base + 1, base + steps + 1))
    obs = rng.normal(size=(n_episodes * (steps + 1), OBS)).astype(np.float32)
    episode = np.repeat(np.arange(n_episodes), steps)
    demo = episode % 2

    def act(o, d):
        return (o[np.arange(len(d)), d] > 0).astype(np.int64)

    last = np.tile(np.arange(steps) == steps - 1, n_episodes)
    raw = {
        "observation": obs[rows], "action": act(obs[rows], demo),
        "next/observation": obs[nxt], "next/action": act(obs[nxt], demo),
        "next/terminated": last, "next/done": last,
        "demonstrator": demo, "episode": episode, "step": np.tile(np.arange(steps), n_episodes),
    }
    return make_demonstrations(raw, n_actions=ACT)


def _state(loss):
    return {k: v.clone() for k, v in loss.state_dict().items()}


def _same_state(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------------------------------
# train_offline
# --------------------------------------------------------------------------------------------------


def test_train_offline_lowers_the_loss_and_learns_the_policies():
    demos = learnable_demos()
    torch.manual_seed(0)
    loss = build_loss("droid", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(16, 16))
    with torch.no_grad():
        before = loss(demos)
    training = TrainingConfig(iterations=200, lr=1e-2, batch_size=32, seed=0)
    history = train_offline(loss, demos, training=training, progress=False, log_interval=50)
    with torch.no_grad():
        after = loss(demos)
    assert float(total_loss(after)) < float(total_loss(before)) - 1.0
    # from chance (log 2, accuracy ~1/2) to each demonstrator's own rule
    assert float(after["loss_policy"]) < 0.5 * np.log(2)
    assert float(after["policy_accuracy"]) > 0.9
    assert [row["step"] for row in history] == [0, 50, 100, 150, 199]
    assert all(set(row) >= {"step", "loss", "loss_policy", "loss_kl", "loss_bellman"} for row in history)


def test_train_offline_is_reproducible_and_depends_on_the_seeds():
    demos = learnable_demos(n_episodes=4, steps=4)

    def run(init_seed, buffer_seed):
        torch.manual_seed(init_seed)
        loss = build_loss("msrd", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(8,))
        training = TrainingConfig(iterations=15, lr=1e-2, batch_size=8, sampling="balanced",
                                  seed=buffer_seed)
        torch.manual_seed(1234 + init_seed)  # the global RNG after building must not matter either
        train_offline(loss, demos, training=training, progress=False)
        return _state(loss)

    a = run(0, 0)
    assert _same_state(a, run(0, 0))
    assert not _same_state(a, run(0, 1))  # other batches
    assert not _same_state(a, run(1, 0))  # other initialisation


def test_train_offline_counts_steps_and_uses_the_given_optimizer():
    demos = learnable_demos(n_episodes=4, steps=4)
    loss = build_loss("avril_single", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    buffer = make_replay_buffer(demos, batch_size=4, seed=0)
    calls = []
    start = _state(loss)
    train_offline(loss, buffer, training=TrainingConfig(iterations=0, batch_size=4), progress=False)
    assert _same_state(start, _state(loss))
    opt = torch.optim.SGD(loss.parameters(), lr=0.0)  # a zero step: parameters stay put
    train_offline(loss, buffer, training=TrainingConfig(iterations=6, batch_size=4), optimizer=opt,
                  progress=False,
                  callback=lambda step, losses: calls.append(step))
    assert calls == list(range(6))
    assert _same_state(start, _state(loss))


@pytest.mark.parametrize("iterations", [-1, 2.5, "10"])
def test_train_offline_refuses_bad_iterations(iterations):
    demos = learnable_demos(n_episodes=2, steps=2)
    loss = build_loss("msrd", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    with pytest.raises(ConfigError, match="iterations"):
        train_offline(loss, demos, training=TrainingConfig(iterations=iterations, batch_size=2),
                      progress=False)


def test_total_loss_sums_only_loss_entries():
    from tensordict import TensorDict

    td = TensorDict({"loss_a": torch.tensor(1.5), "loss_b": torch.tensor(-0.25),
                     "reward_mean": torch.tensor(100.0)}, [])
    assert float(total_loss(td)) == 1.25


# --------------------------------------------------------------------------------------------------
# torchrl.trainers.Trainer
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["droid", *ANCHORS])
def test_losses_run_inside_the_torchrl_trainer(name):
    from torchrl.trainers import Trainer

    demos = learnable_demos(n_episodes=4, steps=4)
    torch.manual_seed(0)
    loss = build_loss(name, n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(8,))
    buffer = make_replay_buffer(demos, batch_size=5, seed=3)
    seen = []
    loss.register_forward_pre_hook(lambda module, args: seen.append(args[0].batch_size))
    start = _state(loss)
    trainer = make_offline_trainer(loss, buffer, iterations=7, lr=1e-2)
    assert isinstance(trainer, Trainer)
    trainer.train()
    assert seen == [torch.Size([5])] * 7  # 7 optimisation steps, each on a buffer sample
    assert trainer._optim_count == 7
    end = _state(loss)
    changed = [k for k in start if not torch.equal(start[k], end[k])]
    assert changed and all(k.endswith(("weight", "bias")) for k in changed)
    assert not any(k.endswith(("_loc", "_scale")) for k in changed)  # normalisers are buffers


def test_trainer_step_is_the_train_offline_step():
    """One Trainer step and one train_offline step from the same state on the same batch agree."""
    demos = learnable_demos(n_episodes=4, steps=4)

    def fresh():
        torch.manual_seed(5)
        return build_loss("ablation_2", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(8,))

    a, b = fresh(), fresh()
    trainer = make_offline_trainer(a, make_replay_buffer(demos, batch_size=6, seed=9), iterations=3, lr=1e-2)
    trainer.train()
    train_offline(b, demos, training=TrainingConfig(iterations=3, lr=1e-2, batch_size=6, seed=9),
                  progress=False)
    assert _same_state(_state(a), _state(b))  # same objective (sum of loss_*), same Adam, same batches


def test_make_offline_trainer_refuses_negative_iterations():
    demos = learnable_demos(n_episodes=2, steps=2)
    loss = build_loss("msrd", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    with pytest.raises(ConfigError, match="iterations"):
        make_offline_trainer(loss, make_replay_buffer(demos, batch_size=2), iterations=-1)


# --------------------------------------------------------------------------------------------------
# saved models
# --------------------------------------------------------------------------------------------------


def _eval_batch():
    return learnable_demos(n_episodes=2, steps=3, seed=4)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_save_load_method_round_trip(tmp_path, name):
    torch.manual_seed(1)
    loc, scale = torch.tensor([0.5, -1.0]), torch.tensor([2.0, 0.25])
    loss = build_loss(name, n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(5,),
                      obs_loc=loc, obs_scale=scale, gamma=0.9 if name == "droid" else None)
    with torch.no_grad():  # move away from any default initialisation
        for p in loss.parameters():
            p.add_(torch.randn_like(p))
    path = save_method(tmp_path / "model.pt", loss, note="x")
    loaded = load_method(path)
    want = dataclasses.replace(get_method(name), hidden=(5,), **({"gamma": 0.9} if name == "droid" else {}))
    assert loaded.method == loss.method == want
    for switch in loss.method.loss_kwargs():  # the anchors' losses have fewer switches
        assert getattr(loaded, switch) == getattr(loss, switch), switch
    assert _same_state(_state(loss), _state(loaded))
    batch = _eval_batch()
    out, out_loaded = loss(batch), loaded(batch)
    assert set(out.keys()) == set(out_loaded.keys())
    for k in out.keys():
        assert torch.equal(out[k], out_loaded[k]), k
    # the normalisers came back with the weights
    head = loaded.value_network.module.members  # every method has a Q ensemble
    assert torch.equal(head.obs_loc, loc) and torch.equal(head.obs_scale, scale)
    # the file is plain data: it loads without executing pickled code
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == "droid-rl-model/1"
    assert payload["config"]["method"]["name"] == name
    assert payload["config"]["extra"] == {"note": "x"}
    assert all(isinstance(v, torch.Tensor) for v in payload["state_dict"].values())
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary file left


def test_save_model_load_model_round_trip(tmp_path):
    loss = build_loss("msrd", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    config = {"a": 1, "b": [1.5, "x"], "c": {"d": None}}
    save_model(tmp_path / "sub" / "m.pt", loss, config)
    got_config, state = load_model(tmp_path / "sub" / "m.pt")
    assert got_config == config
    assert _same_state(state, _state(loss))


class _Evil:
    def __reduce__(self):
        return (print, ("executed",))


def _write_bad(path: Path, kind: str, good: Path):
    if kind == "random bytes":
        path.write_bytes(np.random.default_rng(0).bytes(300))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        data = good.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "text":
        path.write_text("not a model")
    elif kind == "pickled object":
        with path.open("wb") as f:
            pickle.dump({"format": "droid-rl-model/1", "x": _Evil()}, f)
    elif kind == "torch file with code":
        torch.save({"format": "droid-rl-model/1", "config": _Evil(), "state_dict": {}}, path)
    elif kind == "wrong format":
        torch.save({"format": "other/1", "config": {}, "state_dict": {}}, path)
    elif kind == "not a dict":
        torch.save([1, 2, 3], path)


BAD_FILES = ["random bytes", "empty", "truncated", "text", "pickled object", "torch file with code",
             "wrong format", "not a dict"]


@pytest.mark.parametrize("kind", BAD_FILES)
def test_corrupt_model_file_raises_checkpoint_error(tmp_path, kind, capsys):
    good = save_method(tmp_path / "good.pt", build_loss("droid", n_demonstrators=2, obs_dim=OBS,
                                                        n_actions=ACT, hidden=(4,)))
    bad = tmp_path / "bad.pt"
    _write_bad(bad, kind, good)
    with pytest.raises(CheckpointError):
        load_model(bad)
    with pytest.raises(CheckpointError):
        load_method(bad)
    assert "executed" not in capsys.readouterr().out


def test_missing_model_file_raises_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError, match="no model file"):
        load_method(tmp_path / "none.pt")


def test_model_file_that_is_not_a_method_raises_checkpoint_error(tmp_path):
    single = build_loss("avril_single", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    droid = build_loss("droid", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    # a model saved without a method config
    save_model(tmp_path / "plain.pt", single, {"something": 1})
    with pytest.raises(CheckpointError):
        load_method(tmp_path / "plain.pt")
    # a config that does not match the weights (DROID config, AVRIL Single weights)
    save_model(tmp_path / "mismatch.pt", single, droid.build_config)
    with pytest.raises(CheckpointError):
        load_method(tmp_path / "mismatch.pt")
    # an unknown field in the method config
    config = {**droid.build_config, "method": {**droid.build_config["method"], "bogus": 1}}
    save_model(tmp_path / "bogus.pt", droid, config)
    with pytest.raises(CheckpointError):
        load_method(tmp_path / "bogus.pt")


# --------------------------------------------------------------------------------------------------
# loggers
# --------------------------------------------------------------------------------------------------


def test_csv_logger_writes_the_training_log(tmp_path):
    demos = learnable_demos(n_episodes=2, steps=3)
    loss = build_loss("msrd", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    logger = make_logger("csv", log_dir=tmp_path, exp_name="run1")
    history = train_offline(loss, demos, training=TrainingConfig(iterations=5, batch_size=4, seed=0),
                            logger=logger, log_interval=2, progress=False, desc="train")
    log = tmp_path / "run1" / "scalars" / "train" / "loss.csv"
    assert log.is_file()
    rows = list(csv.reader(io.StringIO(log.read_text())))
    assert [int(float(r[0])) for r in rows] == [0, 2, 4]
    np.testing.assert_allclose([float(r[1]) for r in rows], [h["loss"] for h in history], rtol=1e-6)
    for name in ("loss_policy", "loss_kl", "loss_bellman", "loss_reward_distillation",
                 "policy_accuracy", "reward_log_std", "reward_log_std_at_bound"):
        assert (tmp_path / "run1" / "scalars" / "train" / f"{name}.csv").is_file(), name
    # the posterior diagnostic of every logged step: the demonstrated pairs' mean log-std and the
    # share of them at the bound, logged as the history has them
    for name in ("reward_log_std", "reward_log_std_at_bound"):
        rows = list(csv.reader(io.StringIO(
            (tmp_path / "run1" / "scalars" / "train" / f"{name}.csv").read_text())))
        np.testing.assert_allclose([float(r[1]) for r in rows], [h[name] for h in history],
                                   rtol=1e-6)
    assert all(-5 <= h["reward_log_std"] <= 5 and 0 <= h["reward_log_std_at_bound"] <= 1
               for h in history)


def test_make_logger_choices():
    assert make_logger(None) is None
    assert make_logger("none") is None
    with pytest.raises(ConfigError, match="logger"):
        make_logger("tensorboardx")


# --------------------------------------------------------------------------------------------------
# bad configurations
# --------------------------------------------------------------------------------------------------


def test_bad_configs_raise_config_error():
    demos = learnable_demos(n_episodes=2, steps=2)
    with pytest.raises(ConfigError, match="method"):
        get_method("droid2")
    with pytest.raises(ConfigError, match="method"):
        build_loss("DROID", n_demonstrators=2, obs_dim=OBS, n_actions=ACT)
    with pytest.raises(ConfigError, match="sampling"):
        make_replay_buffer(demos, sampling="x")
    loss = build_loss("msrd", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(4,))
    with pytest.raises(ConfigError, match="iterations"):
        train_offline(loss, demos, training=TrainingConfig(iterations=-5, batch_size=2),
                      progress=False)
    for n in (0, -1, 1.5):
        with pytest.raises(ConfigError, match="n_demonstrators"):
            build_loss("droid", n_demonstrators=n, obs_dim=OBS, n_actions=ACT)
    # ConfigError is a ValueError for callers that do not know droid-rl's types
    assert issubclass(ConfigError, ValueError) and issubclass(CheckpointError, ValueError)
