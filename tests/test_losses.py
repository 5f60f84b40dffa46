"""AVRILLoss and DROIDLoss against hand computations (numpy/scipy), the two enhancements, the
DROID/AVRIL correspondence, gradient routing of every method preset, and set_keys."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.special import softmax as np_softmax
from scipy.stats import norm
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from avril_reference import reference_avril
from droid_rl.errors import ConfigError
from droid_rl.methods import ANCHORS, METHODS, MethodConfig, build_loss
from droid_rl.modules import (
    PerActionNet,
    QHead,
    RewardHead,
    reward_module,
    value_module,
)
from droid_rl.modules.heads import LOG_STD_BOUND
from droid_rl.objectives import AVRILLoss, DROIDLoss

# --------------------------------------------------------------------------------------------------
# A tiny fixed batch and networks with set outputs: tables indexed by (demonstrator, state id)
# --------------------------------------------------------------------------------------------------

N, S, A = 2, 6, 3
RNG = np.random.default_rng(20231)
Q_TABLE = RNG.normal(0.0, 2.0, size=(N, S, A))
MEAN_TABLE = RNG.normal(0.0, 1.0, size=(N, S, A))
LOG_STD_TABLE = RNG.uniform(-1.0, 1.0, size=(N, S, A))
STRAT_MEAN_TABLE = RNG.normal(0.0, 1.5, size=(N, S, A))
STRAT_Q_TABLE = RNG.normal(0.0, 1.0, size=(N, S, A))

BATCH = dict(
    s=np.array([0, 1, 2, 3, 4]),
    s2=np.array([1, 2, 5, 4, 5]),
    a=np.array([0, 2, 1, 1, 0]),
    a2=np.array([1, 0, 2, 2, 1]),
    term=np.array([False, False, True, False, True]),
    d=np.array([0, 1, 0, 1, 1]),
)


class Table(nn.Module):
    """Returns ``table[demonstrator, state id]`` for each table: outputs set by hand."""

    def __init__(self, *tables):
        super().__init__()
        for i, t in enumerate(tables):
            self.register_buffer(f"t{i}", torch.as_tensor(t, dtype=torch.float64))
        self.n = len(tables)

    def forward(self, observation, demonstrator):
        s = observation[..., 0].long()
        return tuple(getattr(self, f"t{i}")[demonstrator, s] for i in range(self.n))


def table_networks(distill_reward=False, distill_policy=False, *, mean=MEAN_TABLE, q=Q_TABLE):
    r_tables = [mean, LOG_STD_TABLE] + ([STRAT_MEAN_TABLE] if distill_reward else [])
    r_keys = ["reward_mean", "reward_log_std"] + (["reward_strategy_mean"] if distill_reward else [])
    q_tables = [q] + ([STRAT_Q_TABLE] if distill_policy else [])
    q_keys = ["action_value"] + (["action_value_strategy"] if distill_policy else [])
    keys = ["observation", "demonstrator"]
    return (TensorDictModule(Table(*r_tables), in_keys=keys, out_keys=r_keys),
            TensorDictModule(Table(*q_tables), in_keys=keys, out_keys=q_keys))


def batch_td(b=BATCH):
    n = len(b["s"])

    def f(x):
        return torch.as_tensor(x, dtype=torch.float64).reshape(n, 1)

    return TensorDict({
        "observation": f(b["s"]),
        "action": torch.as_tensor(b["a"]),
        "demonstrator": torch.as_tensor(b["d"]),
        "next": {
            "observation": f(b["s2"]),
            "action": torch.as_tensor(b["a2"]),
            "terminated": torch.as_tensor(b["term"]).reshape(n, 1),
            "done": torch.as_tensor(b["term"]).reshape(n, 1),
        },
    }, [n])


def reference(b=BATCH, *, kl_all=False, kl_reduction="anchored", gamma=1.0, mask=False, next_action="demonstrated", lmbda=1.0,
              beta=1.0, reduction="mean", alpha=None, beta_q=None, mean_t=MEAN_TABLE, q_t=Q_TABLE):
    """docs/method.md written out in numpy/scipy, float64."""
    d, s, s2, a, a2 = b["d"], b["s"], b["s2"], b["a"], b["a2"]
    rows = np.arange(len(s))
    q, q2 = q_t[d, s], q_t[d, s2]
    mu, sigma = mean_t[d, s], np.exp(LOG_STD_TABLE[d, s])
    log_pi = beta * q - logsumexp(beta * q, axis=1, keepdims=True)
    policy = -log_pi[rows, a]
    # KL(N(mu, sigma^2) || N(0, 1)) = log(1/sigma) + (sigma^2 + mu^2) / 2 - 1/2
    kl_each = np.log(1 / sigma) + (sigma ** 2 + mu ** 2) / 2 - 0.5
    kl_all_reduced = {"mean": kl_each.mean(1), "sum": kl_each.sum(1),
                      "anchored": kl_each[rows, a] + kl_each.mean(1)}[kl_reduction]
    kl = kl_all_reduced if kl_all else kl_each[rows, a]
    if next_action == "demonstrated":
        v2 = q2[rows, a2]
    else:
        v2 = (np_softmax(beta * q2, axis=1) * q2).sum(1)
    if mask:
        v2 = np.where(b["term"], 0.0, v2)
    td = q[rows, a] - gamma * v2
    bellman = -lmbda * norm.logpdf(td, loc=mu[rows, a], scale=sigma[rows, a])
    red = np.mean if reduction == "mean" else np.sum
    out = {"loss_policy": red(policy), "loss_kl": red(kl), "loss_bellman": red(bellman),
           "reward_mean": mu[rows, a].mean(), "reward_log_std": np.log(sigma[rows, a]).mean(),
           "reward_log_std_at_bound": (np.log(sigma[rows, a]) <= 0.1 - 5.0).mean(),
           "policy_accuracy": (q.argmax(1) == a).mean(), "td_mean": td.mean()}
    if alpha is not None:
        out["loss_reward_distillation"] = red(alpha * (STRAT_MEAN_TABLE[d, s] ** 2).mean(1))
    if beta_q is not None:
        out["loss_policy_distillation"] = red(beta_q * (STRAT_Q_TABLE[d, s] ** 2).mean(1))
    return out


def loss_total(out):
    """Sum of the ``loss_*`` entries of a loss output (what the trainers minimise)."""
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def loss_keys(out):
    return sorted(k for k in out.keys() if k.startswith("loss_"))


def assert_matches(out, ref):
    assert set(out.keys()) == set(ref), (sorted(out.keys()), sorted(ref))
    for k, v in ref.items():
        assert out[k].shape == (), k
        if k == "policy_accuracy":  # a share of the batch, computed in float32 by the loss
            assert out[k].item() == float(np.float32(v)), (out[k].item(), v)
        else:
            np.testing.assert_allclose(out[k].item(), v, rtol=1e-12, atol=1e-12, err_msg=k)


def test_fixed_batch_is_not_degenerate():
    ref = reference()
    assert 0 < ref["policy_accuracy"] < 1  # some demonstrated actions are the argmax, some not
    q = Q_TABLE[BATCH["d"], BATCH["s"]]
    assert np.all(np.sort(q, 1)[:, -1] - np.sort(q, 1)[:, -2] > 1e-3)  # no argmax ties


# --------------------------------------------------------------------------------------------------
# AVRILLoss by hand, every switch
# --------------------------------------------------------------------------------------------------

SWITCHES = list(itertools.product(
    [False, True],                   # kl_all_actions
    [1.0, 0.9],                      # gamma
    [False, True],                   # terminal_mask
    ["demonstrated", "expected"],    # next_action
    [1.0, 0.5],                      # lmbda
    [1.0, 2.5],                      # inverse_temperature
    ["mean", "sum"],                 # reduction
))


@pytest.mark.parametrize("kl_all,gamma,mask,next_action,lmbda,beta,reduction", SWITCHES)
def test_avril_loss_equals_hand_computation(kl_all, gamma, mask, next_action, lmbda, beta, reduction):
    loss = AVRILLoss(*table_networks(), kl_all_actions=kl_all, gamma=gamma, terminal_mask=mask,
                     next_action=next_action, lmbda=lmbda, inverse_temperature=beta, reduction=reduction)
    want = reference(kl_all=kl_all, gamma=gamma, mask=mask, next_action=next_action, lmbda=lmbda,
                     beta=beta, reduction=reduction)
    assert_matches(loss(batch_td()), want)
    assert_matches(reference_avril(loss, batch_td()), want)  # the tests' oracle, too


@pytest.mark.parametrize("reduction", ["anchored", "mean", "sum"])
def test_enhancement_1_reduction_equals_hand_computation(reduction):
    loss = AVRILLoss(*table_networks(), kl_all_actions=True, kl_action_reduction=reduction)
    assert_matches(loss(batch_td()), reference(kl_all=True, kl_reduction=reduction))


def test_avril_defaults_are_the_reference_implementation():
    loss = AVRILLoss(*table_networks())
    assert (loss.kl_all_actions, loss.gamma, loss.terminal_mask, loss.next_action) == (
        False, 1.0, False, "demonstrated")
    assert (loss.lmbda, loss.inverse_temperature, loss.reduction) == (1.0, 1.0, "mean")
    assert_matches(loss(batch_td()), reference())
    assert loss.out_keys == ["loss_policy", "loss_kl", "loss_bellman"]
    assert set(map(str, loss.in_keys)) == set(map(str, [
        "action", ("next", "action"), ("next", "terminated"), "demonstrator", "observation",
        ("next", "observation")]))


def test_enhancement_2_shorthand_sets_the_three_parts():
    loss = AVRILLoss(*table_networks(), enhancement_2=True)
    assert (loss.gamma, loss.terminal_mask, loss.next_action) == (0.99, True, "expected")
    assert_matches(loss(batch_td()), reference(gamma=0.99, mask=True, next_action="expected"))
    off = AVRILLoss(*table_networks(), enhancement_2=False)
    assert (off.gamma, off.terminal_mask, off.next_action) == (1.0, False, "demonstrated")


@pytest.mark.parametrize("override,expected", [
    ({"gamma": 0.5}, dict(gamma=0.5, mask=True, next_action="expected")),
    ({"terminal_mask": False}, dict(gamma=0.99, mask=False, next_action="expected")),
    ({"next_action": "demonstrated"}, dict(gamma=0.99, mask=True, next_action="demonstrated")),
    ({"gamma": 1.0, "terminal_mask": False}, dict(gamma=1.0, mask=False, next_action="expected")),
])
def test_explicit_parts_override_enhancement_2(override, expected):
    loss = AVRILLoss(*table_networks(), enhancement_2=True, **override)
    assert (loss.gamma, loss.terminal_mask, loss.next_action) == (
        expected["gamma"], expected["mask"], expected["next_action"])
    assert_matches(loss(batch_td()), reference(**expected))


@pytest.mark.parametrize("kwargs", [
    {"next_action": "greedy"}, {"gamma": 1.5}, {"gamma": -0.1}, {"reduction": "median"},
])
def test_avril_bad_config(kwargs):
    with pytest.raises(ConfigError):
        AVRILLoss(*table_networks(), **kwargs)


@pytest.mark.parametrize("kwargs", [{"alpha": -0.1}, {"beta": -1.0}])
def test_droid_bad_config(kwargs):
    with pytest.raises(ConfigError):
        DROIDLoss(*table_networks(True, True), **kwargs)


# --------------------------------------------------------------------------------------------------
# DROIDLoss by hand: AVRIL terms + alpha / beta regularisers
# --------------------------------------------------------------------------------------------------

DROID_SWITCHES = list(itertools.product(
    [(False, False), (True, False), (False, True), (True, True)],  # (reward, policy) distillation
    [False, True],                                               # kl_all_actions
    [False, True],                                               # enhancement_2
    [(0.01, 0.001), (2.0, 0.7)],                                 # (alpha, beta)
    ["mean", "sum"],
))


def test_droid_out_keys_after_an_avril_loss_exists():
    AVRILLoss(*table_networks())  # any AVRILLoss created earlier in the process
    for distill in [(False, False), (True, False), (False, True), (True, True)]:
        loss = DROIDLoss(*table_networks(*distill))
        expected = ["loss_policy", "loss_kl", "loss_bellman"]
        expected += ["loss_reward_distillation"] * distill[0] + ["loss_policy_distillation"] * distill[1]
        assert loss.out_keys == expected
        assert loss_keys(loss(batch_td())) == sorted(expected)
        repr(loss)
    for name, (_, rd, pd, _, _) in PRESET_TABLE.items():
        loss = build_loss(name, n_demonstrators=2, obs_dim=1, n_actions=A, hidden=(4,))
        assert ("loss_reward_distillation" in loss.out_keys) == rd
        assert ("loss_policy_distillation" in loss.out_keys) == pd


@pytest.mark.parametrize("distill,kl_all,e2,weights,reduction", DROID_SWITCHES)
def test_droid_loss_equals_hand_computation(distill, kl_all, e2, weights, reduction):
    alpha, beta = weights
    loss = DROIDLoss(*table_networks(*distill), alpha=alpha, beta=beta, kl_all_actions=kl_all,
                     enhancement_2=e2, reduction=reduction)
    assert (loss.reward_distillation, loss.policy_distillation) == distill
    ref = reference(kl_all=kl_all, gamma=0.99 if e2 else 1.0, mask=e2,
                    next_action="expected" if e2 else "demonstrated", reduction=reduction,
                    alpha=alpha if distill[0] else None, beta_q=beta if distill[1] else None)
    assert_matches(loss(batch_td()), ref)


def test_droid_default_weights_are_table_1():
    loss = DROIDLoss(*table_networks(True, True))
    assert (loss.alpha, loss.beta) == (0.01, 0.001)
    out = loss(batch_td())
    # the regularisers are means over the batch and every action of the squared strategy parts
    d, s = BATCH["d"], BATCH["s"]
    np.testing.assert_allclose(out["loss_reward_distillation"].item(),
                               0.01 * np.mean(STRAT_MEAN_TABLE[d, s] ** 2), rtol=1e-12)
    np.testing.assert_allclose(out["loss_policy_distillation"].item(),
                               0.001 * np.mean(STRAT_Q_TABLE[d, s] ** 2), rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# Enhancement 2: no bootstrapping from terminal states; expected next value under the policy
# --------------------------------------------------------------------------------------------------

ONE_TERMINAL = dict(s=np.array([0, 3]), s2=np.array([5, 4]), a=np.array([1, 2]), a2=np.array([0, 1]),
                    term=np.array([True, False]), d=np.array([1, 0]))


def _with_q_next(state, demonstrator, values):
    q = Q_TABLE.copy()
    q[demonstrator, state] = values
    return q


@pytest.mark.parametrize("next_action", ["demonstrated", "expected"])
def test_terminal_transition_does_not_bootstrap(next_action):
    changed = _with_q_next(5, 1, [40.0, -30.0, 7.0])  # Q(s') of the terminal transition only

    def run(q, mask):
        loss = AVRILLoss(*table_networks(q=q), gamma=0.99, terminal_mask=mask, next_action=next_action)
        return loss(batch_td(ONE_TERMINAL))

    for key in ("loss_policy", "loss_kl", "loss_bellman", "td_mean"):
        assert run(Q_TABLE, True)[key].item() == run(changed, True)[key].item(), key
    # without the mask the terminal next state bootstraps, so its Q changes the Bellman term
    assert run(Q_TABLE, False)["loss_bellman"].item() != run(changed, False)["loss_bellman"].item()
    assert_matches(run(changed, False), reference(ONE_TERMINAL, gamma=0.99, next_action=next_action,
                                                 q_t=changed))
    # the non-terminal transition still bootstraps with the mask on
    changed_live = _with_q_next(4, 0, [40.0, -30.0, 7.0])
    assert run(Q_TABLE, True)["loss_bellman"].item() != run(changed_live, True)["loss_bellman"].item()
    assert_matches(run(changed_live, True), reference(ONE_TERMINAL, gamma=0.99, mask=True,
                                                     next_action=next_action, q_t=changed_live))


def test_terminal_target_is_the_immediate_q():
    """With the mask a terminal transition's td is exactly Q(s, a), whatever gamma."""
    only = {k: v[:1] for k, v in ONE_TERMINAL.items()}
    for gamma in (0.5, 0.99, 1.0):
        loss = AVRILLoss(*table_networks(), gamma=gamma, terminal_mask=True, next_action="expected")
        assert loss(batch_td(only))["td_mean"].item() == Q_TABLE[1, 0, 1]


@pytest.mark.parametrize("beta", [0.5, 1.0, 3.0])
def test_expected_next_value_uses_the_boltzmann_policy(beta):
    q_next = np.array([2.0, -1.0, 0.5])
    q = _with_q_next(4, 0, q_next)
    only = {k: v[1:] for k, v in ONE_TERMINAL.items()}  # s=3, a=2, s'=4, a'=1, not terminal, d=0
    loss = AVRILLoss(*table_networks(q=q), gamma=0.9, terminal_mask=True, next_action="expected",
                     inverse_temperature=beta)
    td = loss(batch_td(only))["td_mean"].item()
    p = np.exp(beta * q_next) / np.exp(beta * q_next).sum()
    np.testing.assert_allclose(td, q[0, 3, 2] - 0.9 * float(p @ q_next), rtol=1e-12)
    # not the uniform mean, the max or the demonstrated next action's value
    for other in (q_next.mean(), q_next.max(), q_next[1]):
        assert abs(td - (q[0, 3, 2] - 0.9 * other)) > 1e-3
    demonstrated = AVRILLoss(*table_networks(q=q), gamma=0.9, next_action="demonstrated")
    np.testing.assert_allclose(demonstrated(batch_td(only))["td_mean"].item(),
                               q[0, 3, 2] - 0.9 * q_next[1], rtol=1e-12)


def test_next_state_is_scored_with_the_transitions_demonstrator():
    # the same next state under demonstrator 0 and 1 has different Q: the loss must pick its own
    b = dict(s=np.array([0, 0]), s2=np.array([2, 2]), a=np.array([1, 1]), a2=np.array([0, 0]),
             term=np.array([False, False]), d=np.array([0, 1]))
    loss = AVRILLoss(*table_networks(), gamma=1.0, next_action="demonstrated")
    td = loss(batch_td(b))["td_mean"].item()
    expected = np.mean([Q_TABLE[0, 0, 1] - Q_TABLE[0, 2, 0], Q_TABLE[1, 0, 1] - Q_TABLE[1, 2, 0]])
    np.testing.assert_allclose(td, expected, rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# Enhancement 1 on a toy dataset (supplement Lemma 1 / Corollary 1.1)
# --------------------------------------------------------------------------------------------------


def _train_toy(kl_all_actions, steps=300, kl_action_reduction="anchored"):
    """One state, three actions, only action 0 demonstrated; real PerActionNets trained with Adam.

    The reward posterior of every action starts far from the prior: mean ~3, variance ~0.02.
    """
    torch.manual_seed(0)
    r_net = PerActionNet(1, 2, 3, 2, hidden=(16,))
    with torch.no_grad():
        bias = r_net.mlp.layers[-1].bias.view(3, 2)
        bias[:, 0] = 3.0
        bias[:, 1] = -2.0
    q_net = PerActionNet(1, 2, 3, 1, hidden=(16,))
    r_head = RewardHead(r_net)
    loss = AVRILLoss(reward_module(r_head), value_module(QHead(q_net)), kl_all_actions=kl_all_actions,
                     kl_action_reduction=kl_action_reduction)
    b = 4
    obs = torch.tensor([[0.5, -1.0]]).expand(b, 2)
    zeros = torch.zeros(b, dtype=torch.long)
    td = TensorDict({"observation": obs, "action": zeros, "demonstrator": zeros,
                     "next": {"observation": obs, "action": zeros,
                              "terminated": torch.zeros(b, 1, dtype=torch.bool)}}, [b])
    with torch.no_grad():
        start = r_head(obs[:1], zeros[:1])
    opt = torch.optim.Adam(loss.parameters(), lr=0.02)
    for _ in range(steps):
        out = loss(td)
        total = out["loss_policy"] + out["loss_kl"] + out["loss_bellman"]
        opt.zero_grad()
        total.backward()
        opt.step()
    with torch.no_grad():
        mean, log_std = r_head(obs[:1], zeros[:1])
    return [t[0] for t in start], mean[0], torch.exp(2 * log_std[0])


@pytest.mark.parametrize("reduction", ["anchored", "mean", "sum"])
def test_enhancement_1_pulls_undemonstrated_actions_to_the_prior(reduction):
    """Corollary 1.1, with the presets' anchored form, the plain mean over actions and the sum."""
    # the mean weighs each undemonstrated action's KL by 1/3 here (anchored too), so it takes about
    # 3x the steps to the same optimum
    steps = 300 if reduction == "sum" else 900
    (m0, ls0), mean, var = _train_toy(kl_all_actions=True, steps=steps, kl_action_reduction=reduction)
    assert torch.all(m0[1:] > 2.5) and torch.all(torch.exp(2 * ls0[1:]) < 0.05)  # started far away
    assert torch.all(mean[1:].abs() < 0.02), mean
    assert torch.all((var[1:] - 1).abs() < 0.02), var
    # the demonstrated action is fitted to the data (td = 0 here), not reset to the prior
    assert abs(float(mean[0])) < 0.1 and float(var[0]) < 0.5


def test_without_enhancement_1_undemonstrated_actions_stay_away_from_the_prior():
    _, mean, var = _train_toy(kl_all_actions=False)
    kl = 0.5 * (mean[1:] ** 2 + var[1:] - 1) - 0.5 * torch.log(var[1:])
    assert torch.all(kl > 1.0), (mean, var)
    assert torch.all(mean[1:] > 1.5), mean


class LeafPosterior(nn.Module):
    """A reward posterior given directly as parameters ``[B, A]`` (row ``b`` of the batch): the
    loss's gradient with respect to each (state, action) posterior, read off by autograd."""

    def __init__(self, mean, log_std):
        super().__init__()
        self.mean = nn.Parameter(torch.as_tensor(mean, dtype=torch.float64).clone())
        self.log_std = nn.Parameter(torch.as_tensor(log_std, dtype=torch.float64).clone())

    def forward(self, observation, demonstrator):
        return self.mean, self.log_std


@pytest.mark.parametrize("reduction", ["anchored", "mean"])
def test_undemonstrated_posteriors_get_gradient_from_the_kl_only(reduction):
    """Corollary 1.1 term by term: at an action not demonstrated at a state, the policy and
    Bellman terms give the posterior no gradient, the KL gives it (1/A) of the KL's own gradient
    (per row of the batch mean); at the demonstrated action the anchored KL's gradient is (1 + 1/A)
    times the KL's, the plain mean's 1/A of it."""
    rows, a = np.arange(len(BATCH["s"])), BATCH["a"]
    mean0, log_std0 = MEAN_TABLE[BATCH["d"], BATCH["s"]], LOG_STD_TABLE[BATCH["d"], BATCH["s"]]
    posterior = LeafPosterior(mean0, log_std0)
    reward = TensorDictModule(posterior, in_keys=["observation", "demonstrator"],
                              out_keys=["reward_mean", "reward_log_std"])
    loss = AVRILLoss(reward, table_networks()[1], kl_all_actions=True,
                     kl_action_reduction=reduction, enhancement_2=True)
    out = loss(batch_td())
    params = [posterior.mean, posterior.log_std]
    grads = {}
    for k in ("loss_policy", "loss_bellman", "loss_kl"):
        got = (torch.autograd.grad(out[k], params, allow_unused=True, retain_graph=True)
               if out[k].requires_grad else [None, None])  # the policy term: Q tables only
        grads[k] = [torch.zeros_like(p) if g is None else g for p, g in zip(params, got)]
    demonstrated = np.zeros_like(mean0, dtype=bool)
    demonstrated[rows, a] = True
    n, n_actions = mean0.shape
    # d KL(N(mu, sigma^2) || N(0, 1)) / d mu = mu, / d log sigma = sigma^2 - 1; the batch mean: 1/n
    own = [mean0 / n, (np.exp(2 * log_std0) - 1) / n]
    at_demonstrated = (1 + 1 / n_actions) if reduction == "anchored" else 1 / n_actions
    weight = np.where(demonstrated, at_demonstrated, 1 / n_actions)
    for j in range(2):
        for k in ("loss_policy", "loss_bellman"):
            assert np.all(grads[k][j].numpy()[~demonstrated] == 0), k
        np.testing.assert_allclose(grads["loss_kl"][j].numpy(), weight * own[j], rtol=1e-12)
    assert np.abs(grads["loss_bellman"][1].numpy()[demonstrated]).min() > 0


def _zero_residual_loss(method):
    """``method``'s networks (2 demonstrators, 2 actions) with ``Q = 0`` everywhere and every
    reward mean 0: the TD error is 0 and the posterior means sit at their optimum, 0, for good (the
    mean rows of the reward heads' output layers start at 0 and get no gradient there). What is
    left to learn is the log-std, from the KL and the Bellman term alone."""
    torch.manual_seed(0)
    loss = dataclasses.replace(method, hidden=(16,)).create(n_demonstrators=2, obs_dim=4,
                                                            n_actions=2)
    with torch.no_grad():
        for p in loss.value_network.parameters():
            p.zero_()
        head = loss.reward_network.module
        for part in (head.members, head.task):
            last = part.mlp.layers[-1]  # outputs (action, [mean, raw log-std]) flattened
            last.weight[..., 0::2] = 0
            last.bias[..., 0::2] = 0
    return loss


def _train_log_std(loss, batch, steps=150, lr=0.05):
    """The posterior mean and log-std at the demonstrated pairs ``[B]`` after ``steps`` Adam steps
    on the reward network, and the loss's diagnostics then."""
    opt = torch.optim.Adam(loss.reward_network.parameters(), lr=lr)  # Q stays 0
    for _ in range(steps):
        out = loss(batch)
        opt.zero_grad()
        loss_total(out).backward()
        opt.step()
    with torch.no_grad():
        head = loss.reward_network.module
        mean, log_std = head(batch["observation"], batch["demonstrator"])[:2]
        action = batch["action"].unsqueeze(-1)
        out = loss(batch)
        return mean.gather(-1, action).squeeze(-1), log_std.gather(-1, action).squeeze(-1), out


def test_the_plain_mean_drives_the_demonstrated_log_std_to_its_bound_and_the_preset_does_not():
    """At a demonstrated pair whose TD error the posterior mean matches, the plain mean over the
    actions leaves ``(1 - 1/A) log sigma`` of the Bellman term uncancelled, and sigma falls to the
    reward head's bound; the preset's anchored KL cancels it, and sigma settles at the optimum
    ``sigma^2 = 1 / (A + 1)`` of ``-(1/A) log sigma + (1 + 1/A) sigma^2 / 2``."""
    droid = METHODS["droid"]
    batch = TensorDict({
        "observation": torch.randn(8, 4, generator=torch.Generator().manual_seed(0)),
        "action": torch.tensor([0, 1, 1, 0, 1, 0, 0, 1]),
        "demonstrator": torch.arange(8) % 2,
        "next": {"observation": torch.randn(8, 4, generator=torch.Generator().manual_seed(1)),
                 "action": torch.tensor([1, 0, 0, 1, 1, 0, 1, 0]),
                 "terminated": (torch.arange(8) % 2 == 1).unsqueeze(-1)},
    }, [8])
    bound = -LOG_STD_BOUND
    mean_mean, log_std_mean, out_mean = _train_log_std(
        _zero_residual_loss(dataclasses.replace(droid, kl_action_reduction="mean")), batch)
    mean_preset, log_std_preset, out_preset = _train_log_std(_zero_residual_loss(droid), batch)
    assert torch.all(mean_mean == 0) and torch.all(mean_preset == 0)
    assert torch.all(log_std_mean < bound + 0.1), log_std_mean
    assert torch.all(log_std_preset > bound + 1), log_std_preset
    torch.testing.assert_close(log_std_preset, torch.full((8,), -0.5 * math.log(3)), atol=0.02,
                               rtol=0)
    # the loss's own diagnostic says so
    assert (out_mean["reward_log_std_at_bound"].item(), out_preset["reward_log_std_at_bound"].item()
            ) == (1.0, 0.0)
    torch.testing.assert_close(out_mean["reward_log_std"], log_std_mean.mean())
    torch.testing.assert_close(out_preset["reward_log_std"], log_std_preset.mean())


def test_the_posterior_diagnostic_counts_the_demonstrated_pairs_at_the_bound():
    """``reward_log_std_at_bound``: the share of demonstrated pairs with log-std within 0.1 of the
    head's lower bound -5, whatever the other actions' log-stds."""
    log_std = LOG_STD_TABLE.copy()
    rows, d, s, a = np.arange(5), BATCH["d"], BATCH["s"], BATCH["a"]
    log_std[d, s, a] = [-4.95, -4.85, -5.0, 0.3, -4.9]  # at, not at, at, not at, at the margin
    others = np.ones_like(log_std, dtype=bool)
    others[d, s, a] = False
    log_std[others] = -5.0  # undemonstrated pairs at the bound do not count
    r_net = TensorDictModule(Table(MEAN_TABLE, log_std), in_keys=["observation", "demonstrator"],
                             out_keys=["reward_mean", "reward_log_std"])
    out = AVRILLoss(r_net, table_networks()[1], kl_all_actions=True)(batch_td())
    assert out["reward_log_std_at_bound"].item() == pytest.approx(3 / 5, abs=1e-12)
    assert out["reward_log_std"].item() == pytest.approx(log_std[d, s, a][rows].mean(), abs=1e-12)


def _hand_bellman(loss, batch, *, detach):
    """DROID's Bellman term written out from its heads (gamma 0.99, terminal mask, expected next
    value), with ``V(s')`` detached by hand or not."""
    r_head, q_head = loss.reward_network.module, loss.value_network.module
    obs, demo, a = batch["observation"], batch["demonstrator"], batch["action"].unsqueeze(-1)
    mean, log_std = (x.gather(-1, a).squeeze(-1) for x in r_head(obs, demo)[:2])
    q = q_head(obs, demo)[0]
    q_next = q_head(batch["next", "observation"], demo)[0]
    v_next = (torch.softmax(q_next, -1) * q_next).sum(-1)
    if detach:
        v_next = v_next.detach()
    v_next = v_next * (~batch["next", "terminated"].reshape(-1)).float()
    td = q.gather(-1, a).squeeze(-1) - 0.99 * v_next
    return (0.5 * math.log(2 * math.pi) + log_std
            + 0.5 * ((td - mean) * torch.exp(-log_std)).pow(2)).mean()


@pytest.mark.parametrize("which", ["loss", "oracle"])
def test_a_detached_next_value_stops_the_bellman_gradient_there(which):
    """``next_value_gradient="detached"``: the value network's gradient from ``loss_bellman`` is
    the one with ``V(s')`` detached by hand; ``"through"`` (the preset) is the undetached one, and
    the two differ. The losses themselves are equal. The same holds for the tests' oracle
    (tests/avril_reference.py)."""
    torch.manual_seed(0)
    losses = {g: build_loss(dataclasses.replace(METHODS["droid"], next_value_gradient=g),
                            n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(8,))
              for g in ("through", "detached")}
    losses["detached"].load_state_dict(losses["through"].state_dict())
    assert METHODS["droid"].next_value_gradient == "through"
    batch = _method_batch([0, 1, 2, 0, 1, 2])
    grads = {}
    for g, loss in losses.items():
        params = list(loss.value_network.parameters())
        out = loss(batch.clone()) if which == "loss" else reference_avril(loss, batch.clone())
        hand = _hand_bellman(loss, batch, detach=g == "detached")
        torch.testing.assert_close(out["loss_bellman"], hand)
        grads[g] = torch.autograd.grad(out["loss_bellman"], params)
        for got, want in zip(grads[g], torch.autograd.grad(hand, params)):
            torch.testing.assert_close(got, want)
    torch.testing.assert_close(losses["through"](batch)["loss_bellman"],
                               losses["detached"](batch)["loss_bellman"])
    diff = max(float((a - b).abs().max()) for a, b in zip(grads["through"], grads["detached"]))
    assert diff > 1e-3, diff
    with pytest.raises(ConfigError, match="next_value_gradient"):
        AVRILLoss(*table_networks(), next_value_gradient="stopped")


# --------------------------------------------------------------------------------------------------
# DROID with one demonstrator and zero strategy parts vs AVRIL
# --------------------------------------------------------------------------------------------------


class ZeroStrategy(nn.Module):
    """A strategy part that contributes nothing: means (and Q values) 0, raw log-std -inf, which
    the head's one-sided strategy bound maps to sigma_strat = 0 exactly."""

    def __init__(self, n_actions, k):
        super().__init__()
        self.n_actions, self.k = n_actions, k

    def forward(self, observation, member=None, action_features=None):
        out = torch.zeros(observation.shape[0], self.n_actions, self.k, dtype=observation.dtype)
        if self.k == 2:
            out[..., 1] = -math.inf
        return out


@pytest.mark.parametrize("kl_all,e2,reduction", list(itertools.product([False, True], [False, True],
                                                                        ["mean", "sum"])))
def test_droid_with_zero_strategy_matches_avril(kl_all, e2, reduction):
    torch.manual_seed(1)
    task_r = PerActionNet(1, 2, 4, 2, hidden=(8,)).double()
    task_q = PerActionNet(1, 2, 4, 1, hidden=(8,)).double()
    droid = DROIDLoss(reward_module(RewardHead(ZeroStrategy(4, 2), task_r)),
                      value_module(QHead(ZeroStrategy(4, 1), task_q)),
                      alpha=0.5, beta=0.5, kl_all_actions=kl_all, enhancement_2=e2, reduction=reduction)
    avril = AVRILLoss(reward_module(RewardHead(task_r)), value_module(QHead(task_q)),
                      kl_all_actions=kl_all, enhancement_2=e2, reduction=reduction)
    b = 6
    g = torch.Generator().manual_seed(2)
    td = TensorDict({
        "observation": torch.randn(b, 2, generator=g, dtype=torch.float64),
        "action": torch.randint(0, 4, (b,), generator=g),
        "demonstrator": torch.zeros(b, dtype=torch.long),
        "next": {"observation": torch.randn(b, 2, generator=g, dtype=torch.float64),
                 "action": torch.randint(0, 4, (b,), generator=g),
                 "terminated": torch.tensor([False, True, False, False, True, False]).reshape(b, 1)},
    }, [b])
    out_d, out_a = droid(td), avril(td)
    # the strategy parts contribute nothing to the regularisers ...
    assert out_d["loss_reward_distillation"].item() == 0.0
    assert out_d["loss_policy_distillation"].item() == 0.0
    # ... and every AVRIL entry is AVRIL's (the variance combination is exact up to rounding)
    for key in ("loss_policy", "loss_kl", "loss_bellman", "reward_mean", "reward_log_std",
                "policy_accuracy", "td_mean"):
        np.testing.assert_allclose(out_d[key].item(), out_a[key].item(), rtol=1e-12, atol=1e-14)
    # gradients on the task networks agree with AVRIL's as well
    total_d, total_a = loss_total(out_d), loss_total(out_a)
    params = list(task_r.parameters()) + list(task_q.parameters())
    for g_d, g_a in zip(torch.autograd.grad(total_d, params), torch.autograd.grad(total_a, params)):
        torch.testing.assert_close(g_d, g_a, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# Every method preset: switches and gradient routing
# --------------------------------------------------------------------------------------------------

# docs/method.md#presets: name -> (per demonstrator, reward distillation, policy distillation, enh 1, enh 2)
PRESET_TABLE = {
    "avril_batch": (False, False, False, False, False),
    "avril_single": (True, False, False, False, False),
    "msrd": (True, True, False, False, False),
    "droid": (True, True, True, True, True),
    "ablation_1": (True, True, True, False, False),
    "ablation_2": (True, True, True, False, True),
    "ablation_3": (True, True, True, True, False),
    "ablation_4": (True, False, False, True, True),
    "ablation_5": (True, True, False, True, True),
    "ablation_6": (True, False, True, True, True),
}
N_DEMO, OBS, ACT = 3, 2, 4


def test_methods_table_is_the_spec_table():
    # the anchors beyond the paper are checked in tests/test_anchors.py
    assert set(METHODS) - set(ANCHORS) == set(PRESET_TABLE)
    for name, (per, rd, pd, e1, e2) in PRESET_TABLE.items():
        m = METHODS[name]
        assert (m.per_demonstrator, m.reward_distillation, m.policy_distillation, m.kl_all_actions,
                m.enhancement_2) == (per, rd, pd, e1, e2), name
        assert (m.alpha, m.beta) == (0.01, 0.001)


def _method_batch(demonstrators, dtype=torch.float32):
    g = torch.Generator().manual_seed(3)
    b = len(demonstrators)
    return TensorDict({
        "observation": torch.randn(b, OBS, generator=g, dtype=dtype),
        "action": torch.randint(0, ACT, (b,), generator=g),
        "demonstrator": torch.as_tensor(demonstrators),
        "next": {"observation": torch.randn(b, OBS, generator=g, dtype=dtype),
                 "action": torch.randint(0, ACT, (b,), generator=g),
                 "terminated": (torch.arange(b) % 3 == 2).reshape(b, 1)},
    }, [b])


def _parts(loss):
    r_head, q_head = loss.reward_network.module, loss.value_network.module
    return r_head, q_head


def _grads(value, module):
    params = list(module.parameters())
    grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]


def _member_grads(value, net):
    """Per member e: does any parameter slice of member e get a non-zero gradient?"""
    grads = _grads(value, net)
    return [any(bool(torch.count_nonzero(g[e])) for g in grads) for e in range(net.n_members)]


def _nonzero(value, module):
    return any(bool(torch.count_nonzero(g)) for g in _grads(value, module))


@pytest.mark.parametrize("name", sorted(PRESET_TABLE))
def test_method_builds_the_networks_its_switches_say(name):
    per, rd, pd, e1, e2 = PRESET_TABLE[name]
    torch.manual_seed(0)
    loss = build_loss(name, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(6,))
    r_head, q_head = _parts(loss)
    members = N_DEMO if per else 1
    assert r_head.members.n_members == members and q_head.members.n_members == members
    assert (r_head.task is not None) == rd and (q_head.task is not None) == pd
    if rd:
        assert r_head.task.n_members == 1
    if pd:
        assert q_head.task.n_members == 1
    assert loss.kl_all_actions == e1
    assert (loss.gamma, loss.terminal_mask, loss.next_action) == (
        (0.99, True, "expected") if e2 else (1.0, False, "demonstrated"))
    assert (loss.alpha, loss.beta) == (0.01, 0.001)
    assert (loss.reward_distillation, loss.policy_distillation) == (rd, pd)
    out = loss(_method_batch([0, 1, 0, 1, 1, 0]))
    assert loss_keys(out) == sorted(["loss_policy", "loss_kl", "loss_bellman"]
                                    + ["loss_reward_distillation"] * rd + ["loss_policy_distillation"] * pd)
    assert loss.method == dataclasses.replace(METHODS[name], hidden=(6,))


@pytest.mark.parametrize("name", sorted(PRESET_TABLE))
def test_gradients_reach_exactly_the_parameters_the_switches_say(name):
    per, rd, pd, _, _ = PRESET_TABLE[name]
    torch.manual_seed(0)
    loss = build_loss(name, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(6,))
    r_head, q_head = _parts(loss)
    out = loss(_method_batch([0, 1, 0, 1, 1, 0]))  # demonstrator 2 absent from the batch
    total = loss_total(out)

    # the whole loss: present members and task networks get gradient; the absent member none
    present = [True, True, False] if per else [True]
    assert _member_grads(total, r_head.members) == present
    assert _member_grads(total, q_head.members) == present
    if rd:
        assert all(bool(torch.count_nonzero(g)) for g in _grads(total, r_head.task))
    if pd:
        assert all(bool(torch.count_nonzero(g)) for g in _grads(total, q_head.task))

    # term by term: the policy likelihood trains Q only, the KL the reward only, Bellman both
    assert _nonzero(out["loss_policy"], q_head) and not _nonzero(out["loss_policy"], r_head)
    assert _nonzero(out["loss_kl"], r_head) and not _nonzero(out["loss_kl"], q_head)
    assert _nonzero(out["loss_bellman"], r_head) and _nonzero(out["loss_bellman"], q_head)

    if rd:  # the reward regulariser trains the strategy rewards only
        reg = out["loss_reward_distillation"]
        assert _member_grads(reg, r_head.members) == [True, True, False]
        assert not _nonzero(reg, r_head.task) and not _nonzero(reg, q_head)
    if pd:  # the Q regulariser trains the strategy Qs only
        reg = out["loss_policy_distillation"]
        assert _member_grads(reg, q_head.members) == [True, True, False]
        assert not _nonzero(reg, q_head.task) and not _nonzero(reg, r_head)


@pytest.mark.parametrize("name", ["avril_single", "msrd", "droid", "ablation_6"])
def test_strategy_network_of_j_is_trained_only_by_transitions_of_j(name):
    torch.manual_seed(4)
    loss = build_loss(name, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(6,)).double()
    loss.reduction = "sum"  # per-transition losses add up, so sub-batches can be compared
    r_head, q_head = _parts(loss)
    demonstrators = [0, 2, 1, 2, 0, 0, 1]
    full = _method_batch(demonstrators, torch.float64)
    total = sum(v for k, v in loss(full).items() if k.startswith("loss_"))
    g_full = {id(net): _grads(total, net) for net in (r_head.members, q_head.members)}
    for j in range(N_DEMO):
        sub = full[torch.as_tensor(demonstrators) == j]
        sub_total = sum(v for k, v in loss(sub).items() if k.startswith("loss_"))
        for net in (r_head.members, q_head.members):
            for g, g_sub in zip(g_full[id(net)], _grads(sub_total, net)):
                torch.testing.assert_close(g[j], g_sub[j], rtol=1e-10, atol=1e-12)
                assert bool(torch.count_nonzero(g_sub[j])) or g.ndim == 0


def test_regulariser_gradient_is_alpha_times_the_mean_squared_strategy_reward():
    torch.manual_seed(5)
    cfg = MethodConfig("big_alpha", True, True, True, True, True, alpha=50.0, beta=20.0)
    loss = build_loss(cfg, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(6,))
    r_head, q_head = _parts(loss)
    td = _method_batch([2, 2, 0, 2])
    out = loss(td)
    obs, d = td["observation"], td["demonstrator"]
    mu_strat = r_head.members(obs, d)[..., 0]          # [B, A]
    q_strat = q_head.members(obs, d)[..., 0]
    for got, net, part, w in ((out["loss_reward_distillation"], r_head.members, mu_strat, 50.0),
                              (out["loss_policy_distillation"], q_head.members, q_strat, 20.0)):
        expected = w * part.pow(2).mean()              # mean over batch and all actions
        torch.testing.assert_close(got, expected)
        for g, g_ref in zip(_grads(got, net), _grads(expected, net)):
            torch.testing.assert_close(g, g_ref)
        assert _member_grads(got, net) == [True, False, True]
    # with a large alpha the regulariser dominates the strategy rewards' gradient
    total = loss_total(out)
    g_total = torch.cat([g.flatten() for g in _grads(total, r_head.members)])
    g_reg = torch.cat([g.flatten() for g in _grads(out["loss_reward_distillation"], r_head.members)])
    cos = torch.dot(g_total, g_reg) / (g_total.norm() * g_reg.norm())
    assert cos > 0.9


def test_avril_batch_pools_demonstrators():
    torch.manual_seed(6)
    loss = build_loss("avril_batch", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(6,))
    td = _method_batch([0, 1, 2, 0])
    relabelled = td.clone()
    relabelled["demonstrator"] = torch.tensor([2, 0, 1, 1])
    a, b = loss(td), loss(relabelled)
    for k in a.keys():
        assert torch.equal(a[k], b[k]), k


def test_avril_single_models_are_independent():
    torch.manual_seed(7)
    loss = build_loss("avril_single", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(6,))
    td = _method_batch([0, 1, 2, 0])
    relabelled = td.clone()
    relabelled["demonstrator"] = torch.tensor([1, 1, 2, 0])
    assert not torch.equal(loss(td)["loss_policy"], loss(relabelled)["loss_policy"])


def test_distillation_needs_per_demonstrator_models():
    with pytest.raises(ConfigError):
        MethodConfig("bad", per_demonstrator=False, reward_distillation=True)
    with pytest.raises(ConfigError):
        build_loss("no_such_method", n_demonstrators=2, obs_dim=2, n_actions=2)
    with pytest.raises(ConfigError):
        build_loss("droid", n_demonstrators=0, obs_dim=2, n_actions=2)


def test_gamma_override_of_build_loss():
    loss = build_loss("droid", n_demonstrators=2, obs_dim=2, n_actions=2, hidden=(4,), gamma=0.5)
    assert (loss.gamma, loss.terminal_mask, loss.next_action) == (0.5, True, "expected")


# --------------------------------------------------------------------------------------------------
# set_keys end to end
# --------------------------------------------------------------------------------------------------


def _renamed(td):
    return TensorDict({
        "obs": td["observation"], "act": td["action"], "who": td["demonstrator"],
        "next": {"obs": td["next", "observation"], "act": td["next", "action"],
                 "term": td["next", "terminated"]},
    }, td.batch_size)


def test_set_keys_renaming_end_to_end():
    torch.manual_seed(8)
    r_head = RewardHead(PerActionNet(N_DEMO, OBS, ACT, 2, hidden=(6,)), PerActionNet(1, OBS, ACT, 2, hidden=(6,)))
    q_head = QHead(PerActionNet(N_DEMO, OBS, ACT, 1, hidden=(6,)), PerActionNet(1, OBS, ACT, 1, hidden=(6,)))
    kwargs = dict(kl_all_actions=True, enhancement_2=True, alpha=0.3, beta=0.2)
    default = DROIDLoss(reward_module(r_head), value_module(q_head), **kwargs)
    renamed = DROIDLoss(
        reward_module(r_head, observation_key="obs", demonstrator_key="who", out_prefix="r"),
        value_module(q_head, observation_key="obs", demonstrator_key="who", out_key="q"),
        **kwargs,
    )
    renamed.set_keys(action="act", demonstrator="who", terminated="term", reward_mean="r_mean",
                     reward_log_std="r_log_std", reward_strategy_mean="r_strategy_mean",
                     action_value="q", action_value_strategy="q_strategy")
    assert renamed.reward_distillation and renamed.policy_distillation
    in_keys = set(map(str, renamed.in_keys))
    assert in_keys == set(map(str, ["act", ("next", "act"), ("next", "term"), "who", "obs", ("next", "obs")]))

    td = _method_batch([0, 2, 1, 2, 0])
    out_default, out_renamed = default(td), renamed(_renamed(td))
    assert set(out_default.keys()) == set(out_renamed.keys())
    for k in out_default.keys():
        assert torch.equal(out_default[k], out_renamed[k]), k
    # the renamed keys are really the ones read: the default-key data no longer fits
    with pytest.raises(KeyError):
        renamed(td)
    # gradients agree too
    params = list(r_head.parameters()) + list(q_head.parameters())
    assert loss_keys(out_renamed) == sorted(
        ["loss_policy", "loss_kl", "loss_bellman", "loss_reward_distillation", "loss_policy_distillation"])
    g_a = torch.autograd.grad(loss_total(out_default), params)
    g_b = torch.autograd.grad(loss_total(out_renamed), params)
    for a, b in zip(g_a, g_b):
        assert torch.equal(a, b)


def test_set_keys_on_avril_loss_with_a_terminal_key():
    """Renaming terminated changes which flag masks the bootstrap."""
    loss = AVRILLoss(*table_networks(), enhancement_2=True)
    td = batch_td()
    td["next", "flag"] = torch.zeros(5, 1, dtype=torch.bool)  # nothing terminal under this key
    loss.set_keys(terminated="flag")
    assert ("next", "flag") in loss.in_keys and ("next", "terminated") not in loss.in_keys
    assert_matches(loss(td), reference(gamma=0.99, mask=False, next_action="expected"))


# --- the terminal mask skips the next-state network on terminal rows, exactly -------------------


@pytest.mark.parametrize("method", ["droid", "ablation_2", "ablation_4"])  # presets with Enhancement 2
@pytest.mark.parametrize("features", [None, 3])
@pytest.mark.parametrize("terminal", ["some", "all"])
def test_terminal_rows_skip_the_next_state_network_exactly(method, features, terminal):
    torch.manual_seed(0)
    b, n_actions, n_demo = 10, 5, 3
    kw = dict(feature_dim=features) if features else {}
    loss = build_loss(method, n_demonstrators=n_demo, obs_dim=4, n_actions=n_actions, hidden=(8, 8), **kw)
    assert loss.terminal_mask
    done = torch.arange(b) % 2 == 0 if terminal == "some" else torch.ones(b, dtype=torch.bool)
    data = {"observation": torch.randn(b, 4), "action": torch.randint(0, n_actions, (b,)),
            "demonstrator": torch.arange(b) % n_demo,
            ("next", "observation"): torch.randn(b, 4), ("next", "action"): torch.randint(0, n_actions, (b,)),
            ("next", "terminated"): done.unsqueeze(-1), ("next", "done"): done.unsqueeze(-1)}
    if features:
        data["action_features"] = torch.randn(b, n_actions, features)
        data[("next", "action_features")] = torch.randn(b, n_actions, features)
    batch = TensorDict(data, batch_size=[b])

    rows = []  # the batch rows of each call of the Q head (its observation's first dimension)
    hook = loss.value_network.module.register_forward_hook(
        lambda m, args, out: rows.append(args[0].shape[0]))
    out = loss(batch)
    hook.remove()
    assert rows == ([b, b // 2] if terminal == "some" else [b])  # s, then the live s' only
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    grads = torch.autograd.grad(total, list(loss.parameters()), allow_unused=True)

    # the unskipped computation (tests/avril_reference.py): the value network on every next
    # state, masked afterwards
    ref_total = loss_total(reference_avril(loss, batch))
    torch.testing.assert_close(total, ref_total)
    ref_grads = torch.autograd.grad(ref_total, list(loss.parameters()), allow_unused=True)
    for g, r in zip(grads, ref_grads):
        if g is None or r is None:
            assert g is None and r is None
        else:
            torch.testing.assert_close(g, r)


def test_kl_action_reductions_of_enhancement_1_against_each_other():
    """On the same weights: the mean is the sum over the actions divided by their count, and the
    presets' anchored form is that mean plus AVRIL's own KL at the demonstrated action (the loss
    without Enhancement 1)."""
    torch.manual_seed(0)
    droid = METHODS["droid"]
    configs = {"anchored": droid,  # the preset's own reduction
               "mean": dataclasses.replace(droid, kl_action_reduction="mean"),
               "sum": dataclasses.replace(droid, kl_action_reduction="sum"),
               "avril_kl": dataclasses.replace(droid, kl_all_actions=False)}
    losses = {r: build_loss(cfg, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(8,))
              for r, cfg in configs.items()}
    for r in ("anchored", "mean", "avril_kl"):
        losses[r].load_state_dict(losses["sum"].state_dict())
    assert {r: losses[r].kl_action_reduction for r in ("anchored", "mean", "sum")} == {
        "anchored": "anchored", "mean": "mean", "sum": "sum"}
    batch = _method_batch([0, 1, 2, 0, 1, 2])
    out = {r: loss(batch) for r, loss in losses.items()}
    assert out["sum"]["loss_kl"] > 0 and out["avril_kl"]["loss_kl"] > 0
    torch.testing.assert_close(out["mean"]["loss_kl"], out["sum"]["loss_kl"] / ACT)
    torch.testing.assert_close(out["anchored"]["loss_kl"],
                               out["mean"]["loss_kl"] + out["avril_kl"]["loss_kl"])
    for k in ("loss_policy", "loss_bellman"):
        for r in ("anchored", "mean", "avril_kl"):
            torch.testing.assert_close(out[r][k], out["sum"][k])
    with pytest.raises(ConfigError, match="kl_action_reduction"):
        AVRILLoss(*table_networks(), kl_all_actions=True, kl_action_reduction="max")
