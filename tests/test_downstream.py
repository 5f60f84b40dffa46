"""Reward relabelling and downstream CQL training (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from conftest import raw_demos
from droid_rl.data import (
    RewardRelabel,
    learned_reward_fn,
    make_demonstrations,
    make_replay_buffer,
    relabel_rewards,
)
from droid_rl.downstream import (
    CQLPolicy,
    data_return_support,
    return_support,
    train_cql,
)
from droid_rl.errors import ConfigError, DemonstrationError, DroidInputError
from droid_rl.evaluation.model import LearnedModel
from droid_rl.methods import build_loss
from droid_rl.modules import make_cql_actor
from droid_rl.objectives import DistributionalCQLLoss
from droid_rl.trainer import make_offline_trainer


def demos(features=None):
    return make_demonstrations(raw_demos((3, 2), steps=4, obs_dim=3, n_actions=3, features=features),
                               n_actions=3)


@pytest.mark.parametrize("features", [None, 5])
def test_relabel_writes_exactly_the_posterior_mean_of_each_own_demonstrator(features):
    torch.manual_seed(0)
    td = demos(features)
    loss = build_loss("droid", n_demonstrators=2, obs_dim=3, n_actions=3, feature_dim=features)
    model = LearnedModel(loss)
    out = relabel_rewards(td, learned_reward_fn(model, "own"))
    feats = td.get("action_features", None)
    with torch.no_grad():
        mean = loss.reward_network.module(td["observation"], td["demonstrator"],
                                          *([] if feats is None else [feats]))[0]
    expected = mean.gather(-1, td["action"].unsqueeze(-1))
    assert out["next", "reward"].shape == (len(td), 1)
    torch.testing.assert_close(out["next", "reward"], expected)
    # the other entries are shared with the input, not copied
    assert out["observation"].data_ptr() == td["observation"].data_ptr()
    if features is not None:
        assert out["next", "action_features"].data_ptr() == td["next", "action_features"].data_ptr()
    assert ("next", "reward") not in td.keys(include_nested=True)  # the input is not modified


def test_relabel_with_a_fixed_demonstrator_and_with_the_task_part():
    torch.manual_seed(1)
    td = demos()
    model = LearnedModel(build_loss("droid", n_demonstrators=2, obs_dim=3, n_actions=3))
    obs, act = td["observation"].numpy(), td["action"].numpy()
    for who in (0, 1):
        got = relabel_rewards(td, learned_reward_fn(model, who))["next", "reward"][:, 0].numpy()
        np.testing.assert_allclose(got, model.reward(obs, who)[0][np.arange(len(act)), act], rtol=1e-6)
    r0 = relabel_rewards(td, learned_reward_fn(model, 0))["next", "reward"]
    r1 = relabel_rewards(td, learned_reward_fn(model, 1))["next", "reward"]
    assert not torch.allclose(r0, r1)  # demonstrators' rewards differ
    task = relabel_rewards(td, learned_reward_fn(model, "task"))["next", "reward"][:, 0].numpy()
    np.testing.assert_allclose(task, model.task_reward(obs)[0][np.arange(len(act)), act], rtol=1e-6)


def test_task_relabel_needs_reward_distillation_and_bad_choice_is_refused():
    model = LearnedModel(build_loss("avril_single", n_demonstrators=2, obs_dim=3, n_actions=3))
    with pytest.raises(DroidInputError, match="demonstrator"):
        learned_reward_fn(model, "task")
    with pytest.raises(DroidInputError, match="demonstrator"):
        learned_reward_fn(model, -1)


def test_relabel_transform_on_a_replay_buffer_matches_the_function():
    torch.manual_seed(2)
    td = demos()
    model = LearnedModel(build_loss("msrd", n_demonstrators=2, obs_dim=3, n_actions=3))
    fn = learned_reward_fn(model, "own")
    buffer = make_replay_buffer(td, batch_size=7, seed=0)
    buffer.append_transform(RewardRelabel(fn))
    batch = buffer.sample()
    again = relabel_rewards(batch.exclude(("next", "reward")), fn)
    torch.testing.assert_close(batch["next", "reward"], again["next", "reward"])


def test_return_support_covers_every_discounted_return():
    lo, hi = return_support(torch.tensor([-1.0, 0.5, 2.0]), gamma=0.9)
    assert lo <= -1.0 / 0.1 and hi >= 2.0 / 0.1
    lo, hi = return_support(torch.tensor([0.2, 0.3]), gamma=0.99)
    assert lo <= 0.0 <= 0.3 / 0.01 <= hi  # 0 (terminal cut-off) is always inside
    # a known horizon gives a tight support: 2-step returns of rewards in [-5, 1]
    lo, hi = return_support(torch.tensor([-5.0, 1.0]), gamma=0.99, horizon=2)
    assert -5 * 1.99 - 2 < lo <= -5 * 1.99 and 1.99 <= hi < 1.99 + 2
    lo, hi = return_support(torch.tensor([1.0]), gamma=1.0, horizon=3)
    assert lo <= 0 and 3.0 <= hi < 4.0
    with pytest.raises(ConfigError, match="horizon"):
        return_support(torch.tensor([1.0]), gamma=1.0)


def test_data_return_support_spans_the_datas_own_returns_to_go():
    # two episodes, rewards (1, 0, -2) and (0.5, 0.5), gamma 0.9: returns-to-go by hand
    rewards = torch.tensor([1.0, 0.0, -2.0, 0.5, 0.5]).reshape(5, 1)
    done = torch.tensor([False, False, True, False, True]).reshape(5, 1)
    td = TensorDict({("next", "reward"): rewards, ("next", "done"): done}, batch_size=[5])
    returns = [1 + 0.9 * (0 + 0.9 * -2), 0 + 0.9 * -2, -2.0, 0.5 + 0.9 * 0.5, 0.5]
    lo, hi = min(returns), max(returns)  # -2 and 0.95: no return crosses an episode's end
    assert data_return_support(td, gamma=0.9) == pytest.approx((lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)))
    # the rewards' bound of the same data is wider: it allows -2 at every one of 3 steps
    bound = return_support(rewards, gamma=0.9, horizon=3)
    assert bound[0] < lo - 0.1 * (hi - lo) - 2


def test_train_cql_builds_the_support_it_is_asked_for():
    td = _learnable()
    kwargs = {"n_actions": 2, "iterations": 1, "batch_size": 32, "gamma": 0.9}
    data = train_cql(td, support="data_returns", **kwargs).actor.support
    bound = train_cql(td, **kwargs).actor.support  # the default: the rewards' bound
    assert (float(data[0]), float(data[-1])) == pytest.approx(data_return_support(td, 0.9))
    horizon = int(td.get("step").max()) + 1
    assert (float(bound[0]), float(bound[-1])) == pytest.approx(
        return_support(td.get(("next", "reward")), 0.9, horizon))
    assert float(data[-1] - data[0]) < float(bound[-1] - bound[0])
    with pytest.raises(ConfigError, match="support: expected one of"):
        train_cql(td, support="returns", **kwargs)


def test_train_cql_needs_rewards():
    with pytest.raises(DemonstrationError, match="next/reward"):
        train_cql(demos(), n_actions=3, iterations=1)


def _learnable(n=64):
    """Action 1 pays 1, action 0 pays 0, in every state: CQL must learn to prefer action 1."""
    g = np.random.default_rng(0)
    raw = raw_demos((4, 4), steps=n // 8, obs_dim=3, n_actions=2)
    raw["action"] = g.integers(0, 2, len(raw["action"]))
    raw["next/reward"] = raw["action"].astype(np.float32)
    return make_demonstrations(raw, n_actions=2)


def test_train_cql_learns_the_better_action_and_is_reproducible():
    # cql_weight=0 isolates the distributional double-Q machinery of train_cql (standardisation,
    # support, target updates); the conservative term itself is tested in test_cql.py
    td = _learnable()
    kwargs = {"n_actions": 2, "iterations": 300, "lr": 3e-3, "batch_size": 32, "n_atoms": 51,
              "gamma": 0.5, "cql_weight": 0.0, "seed": 0}
    policy = train_cql(td, **kwargs)
    assert isinstance(policy, CQLPolicy)
    obs = np.random.default_rng(1).normal(size=(50, 3))
    assert (policy.act(obs) == 1).mean() > 0.95
    again = train_cql(td, **kwargs)
    for a, b in zip(policy.actor.state_dict().values(), again.actor.state_dict().values()):
        assert torch.equal(a, b)
    # the reward decides: paying for action 0 instead flips the policy
    flipped = td.clone()
    flipped["next", "reward"] = 1 - td["next", "reward"]
    assert (train_cql(flipped, **kwargs).act(obs) == 0).mean() > 0.95


def test_train_cql_target_update_is_torchrl_soft_update_bitwise(monkeypatch):
    """train_cql's one-lerp target update changes no result: with TorchRL's own SoftUpdate in its
    place the trained policy is bitwise the same (so cached experiment-3 jobs stay valid)."""
    from droid_rl import downstream

    td = _learnable()
    kwargs = {"n_actions": 2, "iterations": 40, "lr": 3e-3, "batch_size": 32, "n_atoms": 11,
              "cql_weight": 0.5, "tau": 0.05, "seed": 0}
    ours = train_cql(td, **kwargs).actor.state_dict()
    monkeypatch.setattr(downstream, "ForeachSoftUpdate", SoftUpdate)
    theirs = train_cql(td, **kwargs).actor.state_dict()
    assert ours.keys() == theirs.keys()
    for k in ours:
        assert torch.equal(ours[k], theirs[k]), k
    slower = train_cql(td, **{**kwargs, "tau": 0.01}).actor.state_dict()
    assert any(not torch.equal(ours[k], slower[k]) for k in ours)  # the target update matters


def test_cql_runs_inside_torchrl_trainer_with_target_updates():
    td = _learnable()
    actor = make_cql_actor(3, 2, n_atoms=11, v_min=-1.0, v_max=101.0)
    loss = DistributionalCQLLoss(actor)
    updater = SoftUpdate(loss, tau=0.5)
    trainer = make_offline_trainer(loss, make_replay_buffer(td, batch_size=16, seed=0), iterations=6, lr=1e-2)
    trainer.register_op("post_optim", updater.step)
    online0 = [p.detach().clone() for p in loss.value_network_params.values(True, True)]
    target0 = [p.detach().clone() for p in loss.target_value_network_params.values(True, True)]
    trainer.train()
    assert trainer._optim_count == 6
    online = list(loss.value_network_params.values(True, True))
    target = list(loss.target_value_network_params.values(True, True))
    assert any(not torch.equal(a, b) for a, b in zip(online0, online))  # the trainer optimised
    assert any(not torch.equal(a, b) for a, b in zip(target0, target))  # and the target followed


def test_scale_rewards_divides_by_the_largest_magnitude():
    """scale_rewards: rewards into [-1, 1] by one positive factor (signs and ratios kept), a zero
    reward left as it is, the input untouched, and non-finite rewards refused."""

    from droid_rl.data import scale_rewards
    from droid_rl.errors import DroidInputError

    reward = torch.tensor([[-4.0], [2.0], [0.5], [0.0]])
    demos = TensorDict({("next", "reward"): reward.clone()}, batch_size=[4])
    out = scale_rewards(demos)["next", "reward"]
    assert torch.equal(out, reward / 4.0) and float(out.abs().max()) == 1.0
    assert torch.equal(demos["next", "reward"], reward)  # a copy
    zero = TensorDict({("next", "reward"): torch.zeros(3, 1)}, batch_size=[3])
    assert torch.equal(scale_rewards(zero)["next", "reward"], torch.zeros(3, 1))
    bad = TensorDict({("next", "reward"): torch.tensor([[1.0], [float("nan")]])}, batch_size=[2])
    with pytest.raises(DroidInputError, match="finite"):
        scale_rewards(bad)


def test_a_reward_with_too_few_actions_is_named_not_a_torch_crash():
    td = demos()  # 3 actions
    with pytest.raises(DroidInputError, match=r"reward_fn: expected a \[B, n_actions\] array, got 2 values"):
        relabel_rewards(td, lambda obs, who, feats: obs[:, :2])
