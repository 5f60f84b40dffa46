"""A new demonstrator joins a trained model (droid_rl.adaptation, LearnedModel.add_demonstrator,
``droid-rl adapt``): what is frozen stays bitwise, the new member learns the new data, the
closest-demonstrator ranking, pooled methods, the model file round trip, refusals."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from droid_rl.adaptation import (
    adapt_loss,
    check_adaptable,
    closest_demonstrator,
    describe_adaptation,
    with_new_member,
)
from droid_rl.data import make_demonstrations, save_demonstrations
from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.evaluation import LearnedModel
from droid_rl.methods import METHODS, get_method, load_method, save_method
from droid_rl.training import TrainingConfig, train_offline
from envs.cartpole import generate_demonstrations


@pytest.fixture(scope="module")
def cartpole():
    data = generate_demonstrations(n_train=8, n_heldout=8, seed=0, max_steps=30)
    return (make_demonstrations(data["train"], n_actions=2),
            make_demonstrations(data["heldout"], n_actions=2))


def _trained(method, train, *, iterations=40, hidden=None):
    torch.manual_seed(0)
    loss = get_method(method).create(train, n_actions=2, hidden=hidden)
    train_offline(loss, train, progress=False,
                  training=TrainingConfig(iterations=iterations, lr=1e-3, batch_size=64, seed=0))
    return LearnedModel(loss)


def _newcomer(held, who=2, as_id=7):
    """Held-out episodes of demonstrator ``who``, relabelled with an id the model has never seen
    (the ids of the new data say nothing)."""
    new = held[held["demonstrator"] == who].clone()
    new["demonstrator"] = torch.full_like(new["demonstrator"], as_id)
    return new


def _state(model: LearnedModel) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.loss.state_dict().items()}


def _ll(model: LearnedModel, demos, member: int) -> float:
    return dict(closest_demonstrator(model, demos))[member]


@pytest.fixture(scope="module")
def droid(cartpole):
    return _trained("droid", cartpole[0])


def test_droid_trains_a_strategy_member_and_freezes_the_task_parts_and_old_members(droid, cartpole):
    new = _newcomer(cartpole[1])
    before = _state(droid)
    adapted = droid.add_demonstrator(new, iterations=60, batch_size=32, seed=0)
    n = droid.n_members
    assert (droid.n_members, adapted.n_members) == (4, 5)
    assert adapted.loss.build_config["build"]["n_demonstrators"] == 5
    # the model it started from: bitwise as it was, still 4 members
    assert droid.loss.build_config["build"]["n_demonstrators"] == 4
    after_original = droid.loss.state_dict()
    assert all(torch.equal(after_original[k], v) for k, v in before.items())
    # every task tensor and every old member's rows bitwise unchanged; the standardisation is the
    # training data's, not the new data's
    fresh = with_new_member(droid.loss, seed=0).state_dict()
    state = adapted.loss.state_dict()
    stacked = [k for k in state if ".members.mlp." in k]
    assert len(stacked) == 12  # 3 layers x (weight, bias) x (reward, Q)
    for key, value in before.items():
        if key in stacked:
            assert torch.equal(state[key][:n], value), key
            assert not torch.equal(state[key][n], fresh[key][n]), f"{key}: member {n} did not train"
        else:
            assert torch.equal(state[key], value), key
    assert torch.equal(state["value_network.module.members.obs_loc"],
                       cartpole[0]["observation"].mean(0))
    # the new member's policy moved towards the new data; the old members answer as before
    assert _ll(adapted, new, n) > _ll(LearnedModel(with_new_member(droid.loss, seed=0)), new, n) + 0.01
    obs = cartpole[1]["observation"][:50]
    for who in range(n):
        np.testing.assert_allclose(adapted.q_values(obs, who), droid.q_values(obs, who), atol=1e-6)
        np.testing.assert_allclose(adapted.reward(obs, who)[0], droid.reward(obs, who)[0], atol=1e-6)
    np.testing.assert_array_equal(adapted.task_q_values(obs), droid.task_q_values(obs))
    # an ordinary loss again: nothing is left frozen or hooked for whoever trains it next
    assert all(p.requires_grad for p in adapted.loss.parameters())
    assert all(not p._backward_hooks for p in adapted.loss.parameters())
    assert [k for k in adapted.loss.adaptation_history[-1] if k.startswith("loss_")] == [
        "loss_policy", "loss_kl", "loss_bellman", "loss_reward_distillation",
        "loss_policy_distillation"]


def test_the_new_member_starts_from_a_seeded_fresh_draw_and_leaves_the_global_rng_alone(droid):
    rng = torch.get_rng_state()
    a, b = (with_new_member(droid.loss, seed=s).state_dict() for s in (0, 1))
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(torch.equal(v, with_new_member(droid.loss, seed=0).state_dict()[k])
               for k, v in a.items())
    old = droid.loss.state_dict()
    for key in (k for k in a if ".members.mlp." in k):
        assert torch.equal(a[key][:4], old[key]) and torch.equal(b[key][:4], old[key])
        assert not torch.equal(a[key][4], b[key][4])
        # the initialiser every member was born with: nn.Linear's uniform(+-1/sqrt(fan_in))
        bound = 1 / np.sqrt(a[key].shape[1] if a[key].ndim == 3 else
                            a[key.replace("bias", "weight")].shape[1])
        assert float(a[key][4].abs().max()) <= bound


def test_adaptation_is_deterministic_under_its_seed(droid, cartpole):
    new = _newcomer(cartpole[1])
    one, two = (adapt_loss(droid.loss, new, iterations=10, seed=3).state_dict() for _ in range(2))
    assert all(torch.equal(v, two[k]) for k, v in one.items())
    other = adapt_loss(droid.loss, new, iterations=10, seed=4).state_dict()
    assert not torch.equal(other["value_network.module.members.mlp.layers.0.weight"][4],
                           one["value_network.module.members.mlp.layers.0.weight"][4])


def test_closest_demonstrator_names_the_demonstrator_whose_new_episodes_these_are(cartpole):
    train, held = cartpole
    model = _trained("bc", train, iterations=200)
    for who in range(4):  # the held-out episodes of each one, under an id the model never saw
        new = _newcomer(held, who)
        ranking = model.closest_demonstrator(new)
        assert ranking[0][0] == who, (who, ranking)
        assert sorted(m for m, _ in ranking) == [0, 1, 2, 3]
        assert [ll for _, ll in ranking] == sorted((ll for _, ll in ranking), reverse=True)
    # the numbers are the mean log-likelihood per transition under each member's policy
    new = _newcomer(held, 2)
    by_hand = [float(model.log_probs(new["observation"], m)[np.arange(len(new)),
                                                            new["action"].numpy()].mean())
               for m in range(4)]
    np.testing.assert_allclose([dict(model.closest_demonstrator(new))[m] for m in range(4)],
                               by_hand, rtol=1e-5)


@pytest.mark.parametrize("method", ["avril_single", "msrd", "ablation_6", "bc", "iq_learn"])
def test_per_demonstrator_methods_train_the_new_member_only(method, cartpole):
    train, held = cartpole
    model = _trained(method, train, iterations=20, hidden=(16,))
    new = _newcomer(held)
    before = _state(model)
    adapted = model.add_demonstrator(new, iterations=40, seed=0)
    fresh = LearnedModel(with_new_member(model.loss, seed=0))
    state = adapted.loss.state_dict()
    for key, value in before.items():
        got = state[key][:4] if ".members.mlp." in key else state[key]
        assert torch.equal(got, value), key
        if ".members.mlp." in key:  # a whole new network, or a strategy member on a task part
            assert not torch.equal(state[key][4], fresh.loss.state_dict()[key][4]), key
    assert all(torch.equal(model.loss.state_dict()[k], v) for k, v in before.items())
    assert _ll(adapted, new, 4) > _ll(fresh, new, 4)
    cfg = get_method(method)
    described = describe_adaptation(cfg)
    assert ("task Q frozen" in described) == cfg.policy_distillation
    assert ("task reward frozen" in described) == cfg.reward_distillation


@pytest.mark.parametrize("method", ["avril_batch", "bc_pooled"])
def test_a_pooled_model_is_fine_tuned_and_answers_for_the_new_id(method, cartpole):
    train, held = cartpole
    model = _trained(method, train, iterations=20, hidden=(16,))
    new = _newcomer(held)
    before = _state(model)
    adapted = model.add_demonstrator(new, iterations=40, seed=0)
    assert adapted.n_members == 1 and adapted.loss.build_config["build"]["n_demonstrators"] == 5
    state = adapted.loss.state_dict()
    params = {n for n, _ in adapted.loss.named_parameters()}
    assert all(not torch.equal(state[k], before[k]) for k in params)  # every weight fine-tuned
    assert all(torch.equal(state[k], before[k]) for k in before if k not in params)  # buffers
    assert all(torch.equal(model.loss.state_dict()[k], v) for k, v in before.items())
    assert _ll(adapted, new, 0) > _ll(model, new, 0)
    obs = held["observation"][:10]
    np.testing.assert_array_equal(adapted.q_values(obs, 4), adapted.q_values(obs, 0))
    assert len(model.closest_demonstrator(new)) == 1


def test_every_preset_can_be_adapted_and_a_loss_without_a_config_cannot(droid):
    for name, cfg in METHODS.items():
        loss = cfg.create(n_demonstrators=2, obs_dim=4, n_actions=2, hidden=(4,))
        assert check_adaptable(loss) == loss.method and loss.method.name == name
    hand_built = with_new_member(droid.loss)
    del hand_built.build_config
    with pytest.raises(ConfigError, match=r"^model: .*not built by MethodConfig"):
        LearnedModel(hand_built).add_demonstrator(_demos_like())
    changed = get_method("droid").create(n_demonstrators=2, obs_dim=4, n_actions=2, hidden=(4,))
    changed.gamma = 0.5
    with pytest.raises(ConfigError, match=r"^model: cannot be adapted: loss.gamma"):
        check_adaptable(changed)


def _demos_like():
    data = generate_demonstrations(n_train=4, n_heldout=4, seed=1, max_steps=5)
    return make_demonstrations(data["train"], n_actions=2)


def test_an_adapted_model_saves_loads_acts_and_adapts_again(droid, cartpole, tmp_path):
    new = _newcomer(cartpole[1])
    adapted = droid.add_demonstrator(new, iterations=20)
    save_method(tmp_path / "m.pt", adapted.loss)
    back = LearnedModel(load_method(tmp_path / "m.pt"))
    obs = cartpole[1]["observation"][:20]
    assert back.n_members == 5 and back.method_name == "droid"
    np.testing.assert_array_equal(back.q_values(obs, 4), adapted.q_values(obs, 4))
    np.testing.assert_array_equal(back.reward(obs, 4)[0], adapted.reward(obs, 4)[0])
    again = back.add_demonstrator(_newcomer(cartpole[1], who=0), iterations=20)
    assert again.n_members == 6 and again.act(obs, 5).shape == (20,)
    np.testing.assert_array_equal(again.loss.state_dict()["value_network.module.members.mlp.layers.0.weight"][:5],
                                  back.loss.state_dict()["value_network.module.members.mlp.layers.0.weight"])


def test_data_that_does_not_fit_the_model_is_refused(droid, cartpole):
    new = _newcomer(cartpole[1])
    kept = new.clone()
    with pytest.raises(DroidInputError, match=r"^observation: expected shape \[T, 4\]"):
        droid.add_demonstrator(_with(new, observation=torch.zeros(len(new), 5)))
    with pytest.raises(DroidInputError, match=r"^action: values must lie in 0..1"):
        droid.closest_demonstrator(_with(new, action=torch.full_like(new["action"], 2)))
    with pytest.raises(DroidInputError, match=r"^demos: the set is empty"):
        droid.add_demonstrator(new[:0])
    with pytest.raises(DroidInputError, match=r"^demos: expected"):
        droid.add_demonstrator([1, 2, 3])
    with pytest.raises(ConfigError, match=r"^iterations"):
        droid.add_demonstrator(new, iterations=0)
    # the data given is not changed, its ids included (the new member's copy has its own)
    assert all(torch.equal(new[k], kept[k]) for k in kept.keys(True, True))
    droid.add_demonstrator(new, iterations=1)
    assert all(torch.equal(new[k], kept[k]) for k in kept.keys(True, True))


def _with(td, **fields):
    out = td.clone()
    for k, v in fields.items():
        out[k] = v
    return out


# ---- droid-rl adapt ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cli_files(cartpole, tmp_path_factory):
    from droid_rl.cli import main

    root = tmp_path_factory.mktemp("adapt")
    train, held = cartpole
    names = ["ana", "ben", "chloe", "dan"]
    save_demonstrations(train, root / "ops", n_actions=2, metadata={"demonstrators": names})
    newcomer = _newcomer(held, 2, as_id=0)
    save_demonstrations(newcomer, root / "eve", n_actions=2, metadata={"demonstrators": ["eve"]})
    save_demonstrations(_newcomer(held, 0, as_id=0), root / "fay", n_actions=2)
    assert main(["train", "--data", str(root / "ops"), "--method", "droid", "--iterations", "30",
                 "--batch-size", "64", "--lr", "1e-3", "--out", str(root / "ops.pt"),
                 "--quiet"]) == 0
    return root


def test_cli_adapt_ranks_trains_writes_and_adapts_again(cli_files, cartpole, capsys):
    from droid_rl.cli import main
    from droid_rl.model_file import load_model

    root = cli_files
    assert main(["adapt", "--model", str(root / "ops.pt"), "--data", str(root / "eve"),
                 "--out", str(root / "ops_eve.pt"), "--iterations", "20"]) == 0
    out = capsys.readouterr().out
    assert "closest known demonstrators" in out and "(chloe):" in out and "wrote" in out
    ranking = [line.split()[0] for line in out.splitlines() if line.startswith("  ")]
    assert sorted(ranking) == ["0", "1", "2", "3"]
    assert "a new strategy member of the reward (the task reward frozen)" in out
    model = LearnedModel(load_method(root / "ops_eve.pt"))
    obs = cartpole[1]["observation"][:8]
    assert model.n_members == 5 and model.act(obs, 4).shape == (8,)
    assert model.reward(obs, 4)[0].shape == (8, 2)
    extra = load_model(root / "ops_eve.pt")[0]["extra"]
    assert extra["demonstrators"] == ["ana", "ben", "chloe", "dan", "eve"]
    assert extra["adapted"][0]["demonstrator"] == 4 and extra["adapted"][0]["iterations"] == 20
    # the file it started from is unchanged, and the new one adapts again
    original = LearnedModel(load_method(root / "ops.pt"))
    assert original.n_members == 4
    assert main(["adapt", "--model", str(root / "ops_eve.pt"), "--data", str(root / "fay"),
                 "--out", str(root / "ops_eve_fay.pt"), "--iterations", "10", "--batch-size",
                 "16", "--lr", "1e-3", "--seed", "1", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    twice = LearnedModel(load_method(root / "ops_eve_fay.pt"))
    assert twice.n_members == 6 and twice.act(obs, 5).shape == (8,)
    # a folder without demonstrator names: the newcomer is named by where its data came from
    assert load_model(root / "ops_eve_fay.pt")[0]["extra"]["demonstrators"][-1] == str(root / "fay")
    np.testing.assert_array_equal(twice.q_values(obs, 4), model.q_values(obs, 4))


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("argv, needle", [
    (["--iterations", "0"], "--iterations"),
    (["--batch-size", "0"], "--batch-size"),
    (["--lr", "-1"], "--lr"),
    (["--model", "{root}/eve/droid_rl.json"], "path"),
    (["--model", "{root}/none.pt"], "--model"),
    (["--data", "{root}/none"], "--data"),
    (["--data", "{root}/wide"], "observation"),
    (["--data", "{root}/three"], "n_actions"),
])
def test_cli_adapt_refusals_print_one_line_and_write_nothing(cli_files, argv, needle, capsys):
    from droid_rl.cli import main

    root = cli_files
    if not (root / "wide").exists():
        raw = generate_demonstrations(n_train=4, n_heldout=4, seed=1, max_steps=5)["train"]
        raw = {**raw, "observation": np.pad(raw["observation"], ((0, 0), (0, 1))),
               "next/observation": np.pad(raw["next/observation"], ((0, 0), (0, 1)))}
        save_demonstrations(make_demonstrations(raw, n_actions=2), root / "wide", n_actions=2)
        save_demonstrations(make_demonstrations(
            generate_demonstrations(n_train=4, n_heldout=4, seed=1, max_steps=5)["train"],
            n_actions=3), root / "three", n_actions=3)
    out = root / "refused.pt"
    out.write_bytes(b"an earlier file")
    before = {p: _digest(p) for p in root.rglob("*") if p.is_file()}
    args = {"--model": str(root / "ops.pt"), "--data": str(root / "eve"), "--out": str(out)}
    for k in range(0, len(argv), 2):
        args[argv[k]] = argv[k + 1].format(root=root)
    assert main(["adapt", *[x for kv in args.items() for x in kv]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and needle in err and err.count("\n") == 1, err
    assert {p: _digest(p) for p in root.rglob("*") if p.is_file()} == before
