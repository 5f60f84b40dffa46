"""Networks: batched ensembles against separate torch.nn.Linear stacks, per-action heads, the
task + strategy decomposition (docs/method.md#droid) and the TensorDict wrappers."""

from __future__ import annotations

import copy
from collections import Counter

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from droid_rl.errors import ConfigError
from droid_rl.modules import (
    LOG_STD_BOUND,
    EnsembleLinear,
    EnsembleMLP,
    PerActionNet,
    QHead,
    RewardHead,
    reward_module,
    value_module,
)
from droid_rl.modules.ensemble import GATHER_MIN_ROWS, reference_kernels

torch.set_default_dtype(torch.float32)


def separate_copies(ens: EnsembleMLP) -> list[nn.Sequential]:
    """One ordinary torch.nn MLP per member, with that member's weights."""
    nets = []
    for e in range(ens.n_members):
        layers = []
        for i, layer in enumerate(ens.layers):
            lin = nn.Linear(layer.in_features, layer.out_features, dtype=layer.weight.dtype)
            with torch.no_grad():
                lin.weight.copy_(layer.weight[e].T)
                lin.bias.copy_(layer.bias[e])
            layers.append(lin)
            if i < len(ens.layers) - 1:
                layers.append(nn.GELU())
        nets.append(nn.Sequential(*layers))
    return nets


def _linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


def assert_same_grads(ens: EnsembleMLP, nets: list[nn.Sequential]):
    for i, layer in enumerate(ens.layers):
        for e, net in enumerate(nets):
            lin = _linears(net)[i]
            w_ref = lin.weight.grad.T if lin.weight.grad is not None else torch.zeros_like(layer.weight[e])
            b_ref = lin.bias.grad if lin.bias.grad is not None else torch.zeros_like(layer.bias[e])
            torch.testing.assert_close(layer.weight.grad[e], w_ref, rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(layer.bias.grad[e], b_ref, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# EnsembleLinear / EnsembleMLP
# --------------------------------------------------------------------------------------------------


# 1: vector input [B, 1, in]; 5: a few per-action rows [B, A, F] (grouped, padded routing);
# GATHER_MIN_ROWS and more: many per-action rows (each sample gathers its member's weights)
@pytest.mark.parametrize("rows", [1, 5, GATHER_MIN_ROWS, GATHER_MIN_ROWS + 3])
def test_ensemble_mlp_equals_separate_networks_outputs_and_gradients(rows):
    torch.manual_seed(0)
    n_members, b = 4, 9
    ens = EnsembleMLP(n_members, 3, 2, hidden=(6, 5)).double()
    nets = separate_copies(ens)
    x = torch.randn(b, rows, 3, dtype=torch.float64)
    member = torch.tensor([0, 2, 2, 1, 0, 2, 1, 1, 0])  # member 3 absent
    out = ens(x, member)
    ref = torch.stack([nets[int(m)](x[i]) for i, m in enumerate(member)])
    assert out.shape == (b, rows, 2)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)

    weights = torch.randn_like(out)
    (out * weights).sum().backward()
    (ref * weights).sum().backward()
    assert_same_grads(ens, nets)
    # the absent member gets exactly no gradient
    for layer in ens.layers:
        assert torch.count_nonzero(layer.weight.grad[3]) == 0
        assert torch.count_nonzero(layer.bias.grad[3]) == 0
        assert torch.count_nonzero(layer.weight.grad[0]) > 0


def test_ensemble_linear_without_member_uses_member_zero():
    torch.manual_seed(1)
    lin = EnsembleLinear(3, 4, 2).double()
    x = torch.randn(5, 2, 4, dtype=torch.float64)
    ref = x @ lin.weight[0] + lin.bias[0]
    torch.testing.assert_close(lin(x), ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(lin(x, torch.zeros(5, dtype=torch.long)), ref, rtol=1e-12, atol=1e-12)
    other = x @ lin.weight[2] + lin.bias[2]
    torch.testing.assert_close(lin(x, torch.full((5,), 2)), other, rtol=1e-12, atol=1e-12)
    member = torch.tensor([2, 0, 1, 2, 1])
    mixed = torch.stack([x[i] @ lin.weight[m] + lin.bias[m] for i, m in enumerate(member.tolist())])
    torch.testing.assert_close(lin(x, member), mixed, rtol=1e-12, atol=1e-12)


def test_reference_kernels_switch_the_given_module_only():
    """The kernel choice is an attribute of each ensemble layer, set for the modules inside the
    one given and restored after: a module outside it keeps the fast kernels (here the narrow
    output layer's matrix-vector products), and both give the same function."""
    torch.manual_seed(3)
    a = nn.ModuleList([EnsembleMLP(3, 8, 1, hidden=(16,))])
    b = copy.deepcopy(a)
    x, member = torch.randn(4, 8, 8), torch.tensor([0, 1, 2, 0])

    def last_kernel(net):
        return type(net[0].layers[-1](torch.randn(4, 8, 16, requires_grad=True), member).grad_fn).__name__

    fast = a[0](x, member)
    assert last_kernel(a) == last_kernel(b) == "_NarrowLinearBackward"
    with reference_kernels(a):
        assert all(m.reference_kernels for m in (a[0], *a[0].layers))
        assert not any(m.reference_kernels for m in (b[0], *b[0].layers))
        assert last_kernel(a) != "_NarrowLinearBackward"
        assert last_kernel(b) == "_NarrowLinearBackward"
        torch.testing.assert_close(a[0](x, member), fast, rtol=1e-5, atol=1e-6)
    assert not any(m.reference_kernels for m in (a[0], *a[0].layers))
    assert last_kernel(a) == "_NarrowLinearBackward"


@pytest.mark.parametrize("member", [[1, 1, 1, 1], [2], [0, 3, 3, 0, 3, 0, 0], None])
@pytest.mark.parametrize("rows", [1, GATHER_MIN_ROWS])
def test_ensemble_mlp_routing_edge_cases(member, rows):
    """One member for the whole batch, a batch of one, uneven groups, no member (= member 0)."""
    torch.manual_seed(11)
    ens = EnsembleMLP(4, 3, 2, hidden=(5,)).double()
    nets = separate_copies(ens)
    b = 4 if member is None else len(member)
    x = torch.randn(b, rows, 3, dtype=torch.float64)
    m = None if member is None else torch.tensor(member)
    ref = torch.stack([nets[0 if m is None else int(m[i])](x[i]) for i in range(b)])
    torch.testing.assert_close(ens(x, m), ref, rtol=1e-12, atol=1e-12)


def test_ensemble_linear_initialisation_matches_nn_linear_bounds():
    torch.manual_seed(2)
    lin = EnsembleLinear(8, 16, 32)
    bound = 1 / 16 ** 0.5
    assert lin.weight.shape == (8, 16, 32) and lin.bias.shape == (8, 32)
    assert lin.weight.abs().max() <= bound and lin.bias.abs().max() <= bound
    # members are initialised independently, not copies of each other
    assert not torch.equal(lin.weight[0], lin.weight[1])
    # spread like U(-b, b): std b / sqrt(3)
    assert abs(float(lin.weight.detach().std()) - bound / 3 ** 0.5) < 0.1 * bound


def test_default_mlp_is_two_hidden_layers_of_64_with_gelu():
    ens = EnsembleMLP(2, 4, 6)
    assert [(layer.in_features, layer.out_features) for layer in ens.layers] == [(4, 64), (64, 64), (64, 6)]
    assert isinstance(ens.activation, nn.GELU)


class _OpCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[str(func.overloadpacket)] += 1
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("rows", [1, GATHER_MIN_ROWS])
def test_ensemble_is_one_batched_computation_whatever_the_member_count(rows):
    """No Python loop over members: the same kernels run for 2 and for 64 members."""
    counts = []
    for n_members in (2, 16, 64):
        ens = EnsembleMLP(n_members, 4, 3, hidden=(8, 8))
        x = torch.randn(32, rows, 4)
        member = torch.arange(32) % n_members
        with _OpCounter() as counter:
            ens(x, member).sum().backward()
        counts.append(counter.ops)
    # a loop over members would dispatch (at least) one matmul per member and layer
    for c in counts[1:]:
        assert all(c[op] <= counts[0][op] for op in c), (counts[0], c)
        assert sum(c.values()) <= sum(counts[0].values())
    assert sum(counts[0][op] for op in counts[0] if "mm" in op) <= 3 * 3  # 3 layers: 1 fwd + 2 bwd each


# --------------------------------------------------------------------------------------------------
# PerActionNet
# --------------------------------------------------------------------------------------------------


def test_per_action_net_vector_input_equals_separate_networks():
    torch.manual_seed(3)
    n_members, obs_dim, n_actions, k, b = 3, 4, 5, 2, 7
    loc, scale = torch.tensor([1.0, -2.0, 0.5, 0.0]), torch.tensor([2.0, 0.5, 1.0, 3.0])
    net = PerActionNet(n_members, obs_dim, n_actions, k, hidden=(6,), obs_loc=loc, obs_scale=scale).double()
    nets = separate_copies(net.mlp)
    obs = torch.randn(b, obs_dim, dtype=torch.float64)
    member = torch.tensor([2, 0, 1, 1, 2, 0, 0])
    out = net(obs, member)
    assert out.shape == (b, n_actions, k)
    z = (obs - loc.double()) / scale.double()
    ref = torch.stack([nets[int(m)](z[i]).reshape(n_actions, k) for i, m in enumerate(member)])
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    # action a, output j is flat output a * k + j of the MLP
    torch.testing.assert_close(out[1, 3, 1], nets[0](z[1])[3 * k + 1], rtol=1e-12, atol=1e-12)
    w = torch.randn_like(out)
    (out * w).sum().backward()
    (ref * w).sum().backward()
    assert_same_grads(net.mlp, nets)


@pytest.mark.parametrize("n_actions", [6, GATHER_MIN_ROWS + 2])
def test_per_action_net_feature_input_equals_separate_networks(n_actions):
    torch.manual_seed(4)
    n_members, obs_dim, f, b = 3, 2, 3, 5
    f_loc, f_scale = torch.tensor([0.5, 1.0, -1.0]), torch.tensor([1.5, 2.0, 0.25])
    o_loc, o_scale = torch.tensor([0.1, -0.3]), torch.tensor([0.7, 1.3])
    net = PerActionNet(n_members, obs_dim, n_actions, 2, feature_dim=f, hidden=(5, 4),
                       obs_loc=o_loc, obs_scale=o_scale, feature_loc=f_loc, feature_scale=f_scale).double()
    nets = separate_copies(net.mlp)
    obs = torch.randn(b, obs_dim, dtype=torch.float64)
    feats = torch.randn(b, n_actions, f, dtype=torch.float64)
    member = torch.tensor([1, 1, 0, 2, 0])
    out = net(obs, member, feats)
    assert out.shape == (b, n_actions, 2)
    zo = (obs - o_loc.double()) / o_scale.double()
    zf = (feats - f_loc.double()) / f_scale.double()
    ref = torch.stack([
        torch.stack([nets[int(member[i])](torch.cat([zo[i], zf[i, a]])) for a in range(n_actions)])
        for i in range(b)
    ])
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    w = torch.randn_like(out)
    (out * w).sum().backward()
    (ref * w).sum().backward()
    assert_same_grads(net.mlp, nets)
    # the same weights serve any number of actions (unseen terrain, 4096 actions)
    assert net(obs, member, torch.randn(b, 11, f, dtype=torch.float64)).shape == (b, 11, 2)


def test_per_action_net_needs_features_and_checks_normalisers():
    net = PerActionNet(1, 2, 3, 1, feature_dim=2, hidden=(4,))
    with pytest.raises(ValueError, match="action_features"):
        net(torch.zeros(2, 2), None, None)
    with pytest.raises(ConfigError, match="^obs_loc: expected 2 values"):
        PerActionNet(1, 2, 3, 1, obs_loc=torch.zeros(3))
    with pytest.raises(ConfigError, match="^obs_scale: expected finite values > 0"):
        PerActionNet(1, 2, 3, 1, obs_scale=torch.tensor([1.0, 0.0]))


def test_normalisers_travel_with_the_state_dict():
    a = PerActionNet(2, 3, 4, 2, hidden=(5,), obs_loc=torch.tensor([1.0, 2.0, 3.0]),
                     obs_scale=torch.tensor([2.0, 2.0, 2.0]))
    b = PerActionNet(2, 3, 4, 2, hidden=(5,))
    b.load_state_dict(a.state_dict())
    obs, member = torch.randn(6, 3), torch.tensor([0, 1, 0, 1, 1, 0])
    assert torch.equal(a(obs, member), b(obs, member))


# --------------------------------------------------------------------------------------------------
# RewardHead / QHead: decomposition, log-std bound
# --------------------------------------------------------------------------------------------------


class Fixed(nn.Module):
    """Returns ``table[member]`` (``[E, A, k]``) for every sample: a network with set outputs."""

    def __init__(self, table):
        super().__init__()
        self.register_buffer("table", torch.as_tensor(table, dtype=torch.float64))
        self.calls = []

    def forward(self, observation, member=None, action_features=None):
        self.calls.append(member)
        idx = torch.zeros(observation.shape[0], dtype=torch.long) if member is None else member
        return self.table[idx]


def _squash(raw):
    return LOG_STD_BOUND * np.tanh(raw / LOG_STD_BOUND)


def _squash_above(raw):
    """A strategy part's log-std: bounded above only, B - softplus(B - raw)."""
    return LOG_STD_BOUND - np.logaddexp(0.0, LOG_STD_BOUND - raw)


def test_reward_head_decomposition_by_hand():
    rng = np.random.default_rng(0)
    strat = rng.normal(size=(2, 3, 2)) * [1.0, 4.0]  # [E, A, (mean, raw log std)]
    task = rng.normal(size=(1, 3, 2)) * [1.0, 4.0]
    head = RewardHead(Fixed(strat), Fixed(task))
    assert head.distilled
    demonstrator = torch.tensor([1, 0, 1])
    mean, log_std, strategy_mean = head(torch.zeros(3, 2), demonstrator)
    d = demonstrator.numpy()
    sigma2 = np.exp(2 * _squash(task[0, :, 1]))[None] + np.exp(2 * _squash_above(strat[d, :, 1]))
    np.testing.assert_allclose(mean.numpy(), task[0, :, 0][None] + strat[d, :, 0], rtol=1e-12)
    np.testing.assert_allclose(log_std.numpy(), 0.5 * np.log(sigma2), rtol=1e-12)
    np.testing.assert_allclose(strategy_mean.numpy(), strat[d, :, 0], rtol=1e-12)
    # the task part is called without a member, the strategy part with each sample's demonstrator
    assert head.task.calls[-1] is None and torch.equal(head.members.calls[-1], demonstrator)
    t_mean, t_log_std = head.task_part(torch.zeros(3, 2))
    np.testing.assert_allclose(t_mean.numpy(), np.broadcast_to(task[0, :, 0], (3, 3)), rtol=1e-12)
    np.testing.assert_allclose(t_log_std.numpy(), np.broadcast_to(_squash(task[0, :, 1]), (3, 3)), rtol=1e-12)


def test_reward_head_without_task_part():
    rng = np.random.default_rng(1)
    table = rng.normal(size=(3, 4, 2)) * 3
    head = RewardHead(Fixed(table))
    assert not head.distilled
    demonstrator = torch.tensor([2, 2, 0])
    out = head(torch.zeros(3, 1), demonstrator)
    assert len(out) == 2
    np.testing.assert_allclose(out[0].numpy(), table[[2, 2, 0], :, 0], rtol=1e-12)
    np.testing.assert_allclose(out[1].numpy(), _squash(table[[2, 2, 0], :, 1]), rtol=1e-12)


def test_log_std_is_bounded_and_loss_terms_stay_finite():
    raw = torch.tensor([-1e6, -50.0, -5.0, 0.0, 0.3, 5.0, 50.0, 1e6], dtype=torch.float32)
    table = torch.stack([torch.zeros_like(raw), raw], -1)[None]  # [1, 8, 2]
    head = RewardHead(Fixed(table.double()))
    _, log_std = head(torch.zeros(1, 1), torch.zeros(1, dtype=torch.long))
    assert torch.all(log_std.abs() <= LOG_STD_BOUND)
    assert torch.all(log_std[0, 1:] >= log_std[0, :-1])  # monotone in the raw output
    assert float(log_std[0, 3]) == 0.0  # log sigma = 0 (the prior) is reachable
    np.testing.assert_allclose(float(log_std[0, 4]), 5 * np.tanh(float(raw[4]) / 5), rtol=1e-12)
    # float32: the Gaussian negative log-likelihood of a huge residual stays finite
    ls = log_std.float()
    nll = ls + 0.5 * ((torch.tensor(1e3) - 0) * torch.exp(-ls)).pow(2)
    assert torch.all(torch.isfinite(nll))
    # with a real network and huge weights, the head's log std is still bounded
    net = PerActionNet(1, 2, 3, 2, hidden=(4,))
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(1e4)
    _, log_std = RewardHead(net)(torch.randn(16, 2) * 10, torch.zeros(16, dtype=torch.long))
    assert torch.all(log_std.abs() <= LOG_STD_BOUND) and torch.all(torch.isfinite(log_std))


def test_q_head_decomposition_by_hand():
    rng = np.random.default_rng(2)
    strat, task = rng.normal(size=(3, 4, 1)), rng.normal(size=(1, 4, 1))
    head = QHead(Fixed(strat), Fixed(task))
    demonstrator = torch.tensor([0, 2, 1, 2])
    q, q_strat = head(torch.zeros(4, 3), demonstrator)
    np.testing.assert_allclose(q.numpy(), task[0, :, 0][None] + strat[[0, 2, 1, 2], :, 0], rtol=1e-12)
    np.testing.assert_allclose(q_strat.numpy(), strat[[0, 2, 1, 2], :, 0], rtol=1e-12)
    np.testing.assert_allclose(head.task_part(torch.zeros(4, 3)).numpy(),
                               np.broadcast_to(task[0, :, 0], (4, 4)), rtol=1e-12)
    plain = QHead(Fixed(strat))
    (q_only,) = plain(torch.zeros(4, 3), demonstrator)
    np.testing.assert_allclose(q_only.numpy(), strat[[0, 2, 1, 2], :, 0], rtol=1e-12)


def test_real_heads_decompose_into_their_parts():
    """With real PerActionNets: Q_i = Q_task + Q_strat_i, mu_i = mu_task + mu_strat_i."""
    torch.manual_seed(5)
    strat_r, task_r = PerActionNet(3, 2, 4, 2, hidden=(5,)), PerActionNet(1, 2, 4, 2, hidden=(5,))
    strat_q, task_q = PerActionNet(3, 2, 4, 1, hidden=(5,)), PerActionNet(1, 2, 4, 1, hidden=(5,))
    obs, d = torch.randn(6, 2), torch.tensor([0, 1, 2, 2, 1, 0])
    mean, log_std, s_mean = RewardHead(strat_r, task_r)(obs, d)
    raw_s, raw_t = strat_r(obs, d), task_r(obs)
    torch.testing.assert_close(mean, raw_s[..., 0] + raw_t[..., 0])
    torch.testing.assert_close(s_mean, raw_s[..., 0])
    # task log-std squashed both ways, strategy log-std bounded above only: 5 - softplus(5 - raw)
    strat_log_std = 5 - torch.nn.functional.softplus(5 - raw_s[..., 1])
    var = torch.exp(2 * strat_log_std) + torch.exp(2 * 5 * torch.tanh(raw_t[..., 1] / 5))
    torch.testing.assert_close(torch.exp(2 * log_std), var)
    q, q_s = QHead(strat_q, task_q)(obs, d)
    torch.testing.assert_close(q, strat_q(obs, d)[..., 0] + task_q(obs)[..., 0])
    torch.testing.assert_close(q_s, strat_q(obs, d)[..., 0])


# --------------------------------------------------------------------------------------------------
# TensorDict wrappers
# --------------------------------------------------------------------------------------------------


def test_reward_and_value_modules_keys_and_outputs():
    torch.manual_seed(6)
    r_head = RewardHead(PerActionNet(2, 3, 4, 2, hidden=(5,)), PerActionNet(1, 3, 4, 2, hidden=(5,)))
    q_head = QHead(PerActionNet(2, 3, 4, 1, hidden=(5,)))
    r_mod, q_mod = reward_module(r_head), value_module(q_head)
    assert r_mod.in_keys == ["observation", "demonstrator"]
    assert r_mod.out_keys == ["reward_mean", "reward_log_std", "reward_strategy_mean"]
    assert q_mod.out_keys == ["action_value"]
    td = TensorDict({"observation": torch.randn(5, 3), "demonstrator": torch.tensor([0, 1, 1, 0, 1])}, [5])
    r_mod(td)
    q_mod(td)
    mean, log_std, s_mean = r_head(td["observation"], td["demonstrator"])
    assert torch.equal(td["reward_mean"], mean) and td["reward_mean"].shape == (5, 4)
    assert torch.equal(td["reward_log_std"], log_std)
    assert torch.equal(td["reward_strategy_mean"], s_mean)
    assert torch.equal(td["action_value"], q_head(td["observation"], td["demonstrator"])[0])

    q_dist = QHead(PerActionNet(2, 3, 4, 1, hidden=(5,)), PerActionNet(1, 3, 4, 1, hidden=(5,)))
    assert value_module(q_dist).out_keys == ["action_value", "action_value_strategy"]
    assert reward_module(RewardHead(PerActionNet(1, 3, 4, 2))).out_keys == ["reward_mean", "reward_log_std"]


def test_feature_networks_read_the_features_key():
    torch.manual_seed(7)
    head = QHead(PerActionNet(2, 3, 5, 1, feature_dim=2, hidden=(4,)))
    mod = value_module(head, observation_key="obs", demonstrator_key="who", features_key="feats", out_key="q")
    assert mod.in_keys == ["obs", "who", "feats"] and mod.out_keys == ["q"]
    td = TensorDict({"obs": torch.randn(4, 3), "who": torch.tensor([1, 0, 1, 0]),
                     "feats": torch.randn(4, 5, 2)}, [4])
    mod(td)
    assert torch.equal(td["q"], head(td["obs"], td["who"], td["feats"])[0])
    r = reward_module(RewardHead(PerActionNet(1, 3, 5, 2, feature_dim=2)), out_prefix="r")
    assert r.in_keys == ["observation", "demonstrator", "action_features"]
    assert r.out_keys == ["r_mean", "r_log_std"]


def test_ensemble_accepts_an_empty_batch():
    mlp = EnsembleMLP(4, 3, 2, hidden=(5,))
    out = mlp(torch.zeros(0, 1, 3), torch.zeros(0, dtype=torch.long))
    assert out.shape == (0, 1, 2)
