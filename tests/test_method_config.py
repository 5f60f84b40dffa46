"""One complete method config (droid_rl.methods.MethodConfig), the training config, the input
standardisation computed in one place, saved variants, and the shared validators."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from conftest import raw_demos
from droid_rl.data import make_demonstrations, make_replay_buffer
from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.methods import (
    METHODS,
    MethodConfig,
    build_loss,
    get_method,
    input_normalisation,
    load_method,
    network_inputs,
    save_method,
)
from droid_rl.model_file import save_model
from droid_rl.training import TrainingConfig, train_offline
from droid_rl.validation import (
    check_bool,
    check_choice,
    check_int,
    check_number,
    check_widths,
)

OBS, ACT, FEAT = 3, 4, 5


def _demos(features: bool = False, seed: int = 0):
    raw = raw_demos((2, 1, 2), steps=4, obs_dim=OBS, n_actions=ACT, seed=seed,
                    features=FEAT if features else None)
    return make_demonstrations(raw, n_actions=ACT)


def _state(loss):
    return {k: v.clone() for k, v in loss.state_dict().items()}


def _same_outputs(a, b, batch):
    out_a, out_b = a(batch), b(batch)
    assert set(out_a.keys()) == set(out_b.keys())
    for k in out_a.keys():
        assert torch.equal(out_a[k], out_b[k]), k


# ---- the config -------------------------------------------------------------------------------


def test_every_loss_switch_and_the_network_sizes_are_fields():
    fields = {f.name for f in dataclasses.fields(MethodConfig)}
    assert fields >= {"per_demonstrator", "reward_distillation", "policy_distillation",
                      "kl_all_actions", "kl_action_reduction", "enhancement_2", "gamma",
                      "terminal_mask", "next_action", "lmbda", "alpha", "beta",
                      "inverse_temperature", "hidden", "next_value_gradient"}
    # every preset keeps Table 1's values and anchors Enhancement 1's mean KL over the actions at
    # AVRIL's own KL of the demonstrated action
    for cfg in METHODS.values():
        assert (cfg.kl_action_reduction, cfg.lmbda, cfg.alpha, cfg.beta, cfg.inverse_temperature,
                cfg.hidden) == ("anchored", 1.0, 0.01, 0.001, 1.0, (64, 64)), cfg.name
        assert (cfg.gamma, cfg.terminal_mask, cfg.next_action) == (None, None, None), cfg.name
        assert cfg.next_value_gradient == "through", cfg.name


@pytest.mark.parametrize("field, value", [
    ("name", ""), ("per_demonstrator", "yes"), ("reward_distillation", 1), ("kl_all_actions", None),
    ("kl_action_reduction", "max"), ("enhancement_2", "true"), ("gamma", 1.5), ("gamma", -0.1),
    ("gamma", True), ("gamma", "0.9"), ("terminal_mask", 0), ("next_action", "greedy"),
    ("lmbda", -1.0), ("lmbda", math.inf), ("alpha", -0.01), ("beta", math.nan),
    ("inverse_temperature", 0.0), ("hidden", (0,)), ("hidden", "64"), ("hidden", (8, 2.5)),
    ("next_value_gradient", "stopped"), ("next_value_gradient", None),
])
def test_a_bad_field_raises_a_config_error_naming_it(field, value):
    with pytest.raises(ConfigError, match=f"^{field}: expected"):
        MethodConfig(**{"name": "x", field: value})
    # a variant is validated as well: replace() runs the same checks
    with pytest.raises(ConfigError, match=f"^{field}: expected"):
        dataclasses.replace(get_method("droid"), **{field: value})


def test_the_earlier_positional_order_still_builds_the_same_config():
    # name, per_demonstrator, reward/policy distillation, Enhancement 1, Enhancement 2, reduction
    cfg = MethodConfig("x", True, True, False, True, True, "sum", 0.5, 0.25)
    assert cfg == MethodConfig(name="x", reward_distillation=True, kl_all_actions=True,
                               enhancement_2=True, kl_action_reduction="sum", alpha=0.5, beta=0.25)


def test_distillation_without_per_demonstrator_models_is_refused():
    with pytest.raises(ConfigError, match="per_demonstrator"):
        dataclasses.replace(get_method("avril_batch"), policy_distillation=True)


def test_the_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_method("droid").gamma = 0.5


@pytest.mark.parametrize("next_action", ["demonstrated", "expected", "soft"])
def test_next_action_accepts_every_mode(next_action):
    cfg = dataclasses.replace(get_method("droid"), next_action=next_action)
    assert cfg.bellman_target() == (0.99, True, next_action)


def test_enhancement_2_sets_the_three_parts_unless_one_is_given():
    droid, abl3 = get_method("droid"), get_method("ablation_3")  # with / without Enhancement 2
    assert droid.bellman_target() == (0.99, True, "expected")
    assert abl3.bellman_target() == (1.0, False, "demonstrated")
    assert dataclasses.replace(droid, gamma=0.9).bellman_target() == (0.9, True, "expected")
    masked = dataclasses.replace(abl3, terminal_mask=True)
    assert masked.bellman_target() == (1.0, True, "demonstrated")
    assert dataclasses.replace(droid, enhancement_2=False) == dataclasses.replace(
        abl3, name="droid")  # the shorthand is the only difference between DROID and Ablation 3


def test_the_built_loss_has_every_switch_of_its_config():
    cfg = MethodConfig(name="custom", reward_distillation=True, kl_all_actions=True,
                       kl_action_reduction="sum", gamma=0.5, terminal_mask=True,
                       next_action="expected", lmbda=0.25, alpha=0.2, beta=0.3,
                       inverse_temperature=2.0, hidden=(7, 3), next_value_gradient="detached")
    loss = cfg.create(_demos(), n_actions=ACT)
    assert loss.next_value_gradient == "detached"
    for key, want in cfg.loss_kwargs().items():
        assert getattr(loss, key) == want, key
    assert (loss.reward_distillation, loss.policy_distillation) == (True, False)
    for head in (loss.reward_network.module, loss.value_network.module):
        for part in (head.members, head.task):
            if part is not None:  # weights [members, in, out]: hidden 7 then 3, then the output
                assert [layer.out_features for layer in part.mlp.layers][:-1] == [7, 3]
    assert loss.method is cfg


def test_to_dict_from_dict_round_trip_and_unknown_fields():
    cfg = dataclasses.replace(get_method("droid"), kl_action_reduction="sum", gamma=0.9, lmbda=0.5,
                              hidden=(8, 8))
    d = cfg.to_dict()
    assert d["hidden"] == [8, 8] and MethodConfig.from_dict(d) == cfg
    with pytest.raises(ConfigError, match="unknown"):
        MethodConfig.from_dict({**d, "bogus": 1})


# ---- sizes and standardisation from the data, in one place ------------------------------------


@pytest.mark.parametrize("features", [False, True])
def test_input_normalisation_is_the_hand_formula_exactly(features):
    demos = _demos(features)
    norm = input_normalisation(demos)
    obs = demos["observation"]
    assert torch.equal(norm["obs_loc"], obs.mean(0))
    assert torch.equal(norm["obs_scale"], obs.std(0).clamp_min(1e-3))
    if features:
        flat = demos["action_features"].reshape(-1, FEAT)
        assert torch.equal(norm["feature_loc"], flat.mean(0))
        assert torch.equal(norm["feature_scale"], flat.std(0).clamp_min(1e-3))
    else:
        assert set(norm) == {"obs_loc", "obs_scale"}
    # numpy arrays (the raw generator output) give the same numbers as the validated TensorDict
    raw = {"observation": obs.numpy().astype(np.float64)}
    assert torch.equal(input_normalisation(raw)["obs_scale"], norm["obs_scale"])


def test_input_normalisation_of_a_constant_column_and_of_one_row():
    obs = torch.tensor([[1.0, 2.0], [1.0, 4.0], [1.0, 6.0]])
    scale = input_normalisation({"observation": obs})["obs_scale"]
    assert torch.equal(scale, torch.tensor([1e-3, 2.0]))
    one = input_normalisation({"observation": obs[:1]})  # no spread to measure: scale 1
    assert torch.equal(one["obs_scale"], torch.ones(2)) and torch.equal(one["obs_loc"], obs[0])
    with pytest.raises(ConfigError, match="observation"):
        input_normalisation({"action": obs})


def test_network_inputs_infers_the_sizes():
    net = network_inputs(_demos(features=True))
    sizes = (net["n_demonstrators"], net["obs_dim"], net["n_actions"], net["feature_dim"])
    assert sizes == (3, OBS, ACT, FEAT)
    assert network_inputs(_demos(), n_actions=ACT)["feature_dim"] is None
    assert network_inputs(_demos(), n_actions=ACT, n_demonstrators=5)["n_demonstrators"] == 5
    with pytest.raises(ConfigError, match="^n_actions: required"):
        network_inputs(_demos())  # vector inputs: the transitions do not say how many actions exist
    with pytest.raises(ConfigError, match="^n_actions"):
        network_inputs(_demos(features=True), n_actions=ACT + 1)
    with pytest.raises(ConfigError, match="^n_demonstrators"):
        network_inputs(_demos(), n_actions=ACT, n_demonstrators=2)  # the data holds 3


@pytest.mark.parametrize("features", [False, True])
def test_create_from_demonstrations_equals_build_loss_with_the_hand_computed_inputs(features):
    demos = _demos(features)
    obs = demos["observation"]
    hand = {"obs_loc": obs.mean(0), "obs_scale": obs.std(0).clamp_min(1e-3)}
    if features:
        flat = demos["action_features"].reshape(-1, FEAT)
        hand.update(feature_loc=flat.mean(0), feature_scale=flat.std(0).clamp_min(1e-3))
    torch.manual_seed(0)
    by_hand = build_loss("droid", n_demonstrators=3, obs_dim=OBS, n_actions=ACT,
                         feature_dim=FEAT if features else None, **hand)
    torch.manual_seed(0)
    created = get_method("droid").create(demos, n_actions=None if features else ACT)
    a, b = _state(by_hand), _state(created)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert created.build_config == by_hand.build_config
    _same_outputs(by_hand, created, demos)


def test_create_refuses_sizes_given_beside_the_demonstrations():
    with pytest.raises(ConfigError, match="obs_dim"):
        get_method("droid").create(_demos(), n_actions=ACT, obs_dim=OBS)


def test_build_loss_keeps_the_preset_object_when_nothing_is_overridden():
    loss = build_loss("msrd", n_demonstrators=2, obs_dim=OBS, n_actions=ACT)
    assert loss.method is METHODS["msrd"]
    loss = build_loss("droid", n_demonstrators=2, obs_dim=OBS, n_actions=ACT, hidden=(5,),
                      gamma=0.9)
    assert loss.method == dataclasses.replace(METHODS["droid"], hidden=(5,), gamma=0.9)
    assert loss.gamma == 0.9


# ---- saved variants ---------------------------------------------------------------------------


def _perturbed(loss):
    with torch.no_grad():  # move away from the initialisation so that a rebuilt default differs
        for p in loss.parameters():
            p.add_(torch.randn_like(p))
    return loss


def test_save_load_round_trips_a_non_preset_variant_exactly(tmp_path):
    cfg = dataclasses.replace(get_method("droid"), name="droid_sum", kl_action_reduction="sum",
                              gamma=0.9, lmbda=0.5, inverse_temperature=2.0, hidden=(6, 5),
                              next_value_gradient="detached")
    demos = _demos()
    torch.manual_seed(0)
    loss = _perturbed(cfg.create(demos, n_actions=ACT))
    loaded = load_method(save_method(tmp_path / "v.pt", loss))
    assert loaded.method == cfg and loaded.method != get_method("droid")
    assert (loaded.kl_action_reduction, loaded.gamma, loaded.lmbda, loaded.inverse_temperature,
            loaded.next_value_gradient) == ("sum", 0.9, 0.5, 2.0, "detached")
    _same_outputs(loss, loaded, demos)
    # and the variant is not the preset: the preset's loss differs on the same weights
    preset = get_method("droid").create(demos, n_actions=ACT)
    assert preset.kl_action_reduction == "anchored" and preset.gamma == 0.99


@pytest.mark.parametrize("switch, value", [("kl_action_reduction", "sum"),
                                           ("next_value_gradient", "detached")])
def test_save_method_refuses_a_loss_changed_after_it_was_built(tmp_path, switch, value):
    loss = get_method("droid").create(_demos(), n_actions=ACT)
    setattr(loss, switch, value)
    with pytest.raises(ConfigError, match=switch):
        save_method(tmp_path / "m.pt", loss)
    assert not (tmp_path / "m.pt").exists()


def test_a_model_file_written_before_the_complete_config_still_loads(tmp_path):
    """The earlier format: the method dict without gamma/lmbda/... and ``hidden`` and a ``gamma``
    override among the sizes."""
    torch.manual_seed(0)
    loss = _perturbed(build_loss("droid", n_demonstrators=3, obs_dim=OBS, n_actions=ACT,
                                 hidden=(5,), gamma=0.95))
    old_fields = ("name", "per_demonstrator", "reward_distillation", "policy_distillation",
                  "kl_all_actions", "enhancement_2", "kl_action_reduction", "alpha", "beta")
    old_method = {k: v for k, v in METHODS["droid"].to_dict().items() if k in old_fields}
    old = {"method": old_method,
           "build": {"n_demonstrators": 3, "obs_dim": OBS, "n_actions": ACT, "feature_dim": None,
                     "hidden": [5], "gamma": 0.95},
           "extra": {}}
    save_model(tmp_path / "old.pt", loss, old)
    loaded = load_method(tmp_path / "old.pt")
    assert loaded.method == dataclasses.replace(METHODS["droid"], hidden=(5,), gamma=0.95)
    _same_outputs(loss, loaded, _demos())
    # an older file without a gamma override: the preset's own discount
    save_model(tmp_path / "old2.pt", loss, {**old, "build": {**old["build"], "gamma": None}})
    assert load_method(tmp_path / "old2.pt").gamma == 0.99
    save_model(tmp_path / "bad.pt", loss, {**old, "method": {**old_method, "gamma": 3.0}})
    with pytest.raises(CheckpointError, match="gamma"):
        load_method(tmp_path / "bad.pt")


# ---- the training config ----------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [
    ("iterations", -1), ("iterations", 2.0), ("lr", 0.0), ("lr", math.inf), ("batch_size", 0),
    ("batch_size", True), ("sampling", "stratified"), ("seed", -1), ("seed", "0"),
])
def test_training_config_validates_every_field(field, value):
    with pytest.raises(ConfigError, match=f"^{field}: expected"):
        TrainingConfig(**{field: value})


def _trained(**kwargs):
    torch.manual_seed(0)
    loss = get_method("msrd").create(_demos(), n_actions=ACT, **kwargs.pop("create", {}))
    history = train_offline(loss, progress=False, log_interval=1, **kwargs)
    return history, _state(loss)


def test_train_offline_draws_the_batches_its_training_config_describes():
    demos = _demos()
    training = TrainingConfig(iterations=4, lr=1e-2, batch_size=5, sampling="balanced", seed=3)
    h_cfg, s_cfg = _trained(replay_buffer=demos, training=training)
    h_buf, s_buf = _trained(replay_buffer=make_replay_buffer(demos, batch_size=5, sampling="balanced",
                                                             seed=3), training=training)
    assert h_cfg == h_buf and all(torch.equal(s_cfg[k], s_buf[k]) for k in s_cfg)
    assert len(h_cfg) == 4
    # another seed samples other batches
    h_other, _ = _trained(replay_buffer=demos, training=dataclasses.replace(training, seed=4))
    assert h_other != h_cfg


def test_train_offline_takes_its_settings_in_one_place():
    demos = _demos()
    training = TrainingConfig(iterations=2, batch_size=4)
    for setting in ({"iterations": 2}, {"lr": 1e-3}):  # no second way to give them
        with pytest.raises(TypeError, match=next(iter(setting))):
            _trained(replay_buffer=demos, training=training, **setting)
    with pytest.raises(ConfigError, match="batch_size"):
        _trained(replay_buffer=make_replay_buffer(demos, batch_size=8), training=training)
    with pytest.raises(ConfigError, match="^training"):
        _trained(replay_buffer=demos, training={"iterations": 2})
    assert len(_trained(replay_buffer=demos, training=training)[0]) == 2


def test_a_resumed_run_must_have_the_same_training_config(tmp_path):
    demos = _demos()
    training = TrainingConfig(iterations=2, batch_size=4)
    _trained(replay_buffer=demos, training=training, checkpoint_dir=tmp_path, checkpoint_interval=1)
    with pytest.raises(CheckpointError, match="sampling"):
        _trained(replay_buffer=demos, training=dataclasses.replace(training, sampling="balanced"),
                 checkpoint_dir=tmp_path)


# ---- the shared validators --------------------------------------------------------------------


def test_validators_return_plain_values_and_name_the_field():
    assert check_int("n", np.int64(3), minimum=1) == 3 and type(check_int("n", np.int64(3))) is int
    assert check_number("x", np.float32(0.5), minimum=0.0, maximum=1.0) == 0.5
    assert check_bool("b", np.bool_(True)) is True
    assert check_choice("c", "a", ("a", "b")) == "a"
    assert check_widths("h", [4, np.int64(2)]) == (4, 2)
    cases = [
        (lambda: check_int("n", True), "n: expected an integer, got True"),
        (lambda: check_int("n", 0, minimum=1), "n: expected a positive integer, got 0"),
        (lambda: check_int("n", -1, minimum=0), "n: expected an integer >= 0, got -1"),
        (lambda: check_int("n", 9, minimum=0, maximum=5),
         "n: expected an integer in [0, 5], got 9"),
        (lambda: check_number("lr", 0, minimum=0.0, min_open=True),
         "lr: expected a finite number > 0, got 0"),
        (lambda: check_number("g", 2, minimum=0, maximum=1),
         "g: expected a finite number in [0, 1], got 2"),
        (lambda: check_number("t", 0.0, minimum=0, maximum=1, min_open=True),
         "t: expected a finite number in (0, 1], got 0.0"),
        (lambda: check_number("x", math.nan), "x: expected a finite number, got nan"),
        (lambda: check_bool("b", 1), "b: expected True or False, got 1"),
        (lambda: check_choice("c", ["a"], {"a", "b"}), "c: expected"),
        (lambda: check_widths("h", 64),
         "h: expected a sequence of positive integer widths, got 64"),
    ]
    for call, message in cases:
        with pytest.raises(ConfigError) as info:
            call()
        assert str(info.value).startswith(message), str(info.value)
