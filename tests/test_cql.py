"""DistributionalCQLLoss and the dueling C51 networks (docs/method.md#cql).

Reduction to TorchRL's discrete CQL, the categorical projection, double Q, dueling, the CQL term,
target updates, the Mars input and errors for bad input.
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import MLP, DistributionalQValueActor, QValueActor
from torchrl.objectives import (
    DiscreteCQLLoss,
    DistributionalDQNLoss,
    HardUpdate,
    SoftUpdate,
    ValueEstimators,
)

from cql_reference import reference_cql
from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.modules.distributional import (
    DuelingDistributionalQNet,
    dueling_combine,
    make_cql_actor,
    make_support,
)
from droid_rl.objectives.cql import DistributionalCQLLoss, categorical_projection

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threads only add contention on the shared CPUs
    yield
    torch.set_num_threads(threads)


def make_batch(
    batch: int, obs_dim: int, n_actions: int, *, features: int | None = None, seed: int = 0
) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    terminated = torch.rand(batch, 1, generator=g) < 0.3
    data = {
        "observation": torch.randn(batch, obs_dim, generator=g),
        "action": torch.randint(0, n_actions, (batch,), generator=g),
        ("next", "observation"): torch.randn(batch, obs_dim, generator=g),
        ("next", "reward"): torch.randn(batch, 1, generator=g),
        ("next", "terminated"): terminated,
        ("next", "done"): terminated | (torch.rand(batch, 1, generator=g) < 0.1),
    }
    if features is not None:
        data["action_features"] = torch.randn(batch, n_actions, features, generator=g)
        data[("next", "action_features")] = torch.randn(batch, n_actions, features, generator=g)
    return TensorDict(data, batch_size=[batch])


def inner_net(loss_or_actor) -> DuelingDistributionalQNet:
    module = (
        loss_or_actor.value_network if hasattr(loss_or_actor, "value_network") else loss_or_actor
    )
    return next(m for m in module.modules() if isinstance(m, DuelingDistributionalQNet))


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


# --- reduction to TorchRL's DiscreteCQLLoss ----------------------------------------------------


@pytest.mark.parametrize("delay_value", [True, False])
@pytest.mark.parametrize("gamma", [None, 0.9])
def test_reduces_to_torchrl_discrete_cql(delay_value, gamma):
    obs_dim, n_actions, hidden = 4, 3, (32, 32)
    actor = make_cql_actor(obs_dim, n_actions, n_atoms=1, dueling=False, hidden=hidden)
    ours = DistributionalCQLLoss(actor, double=False, delay_value=delay_value)
    spec = Categorical(n_actions)
    mlp = MLP(
        in_features=obs_dim,
        out_features=n_actions,
        num_cells=list(hidden),
        activation_class=nn.GELU,
    )
    with torch.no_grad():  # same weights: copy ours into TorchRL's MLP, layer by layer
        for src, dst in zip(linears(inner_net(actor)), linears(mlp), strict=True):
            dst.weight.copy_(src.weight)
            dst.bias.copy_(src.bias)
    theirs = DiscreteCQLLoss(
        QValueActor(mlp, in_keys=["observation"], spec=spec), action_space=spec
    )
    if gamma is not None:
        ours.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        theirs.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    # TorchRL bootstraps from the online weights; ours from the target network, kept equal to the
    # online one by a hard update after every step (delay_value=True) or by construction (False).
    # (TorchRL's HardUpdate copies when its counter, starting at 0, equals the interval.)
    updater = HardUpdate(ours, value_network_update_interval=0) if delay_value else None
    opt_ours = torch.optim.Adam(ours.parameters(), lr=1e-2)
    opt_theirs = torch.optim.Adam(theirs.parameters(), lr=1e-2)
    data = make_batch(64, obs_dim, n_actions)
    assert data["next", "terminated"].any() and not data["next", "terminated"].all()

    for _ in range(3):
        out_ours, out_theirs = ours(data.clone()), theirs(data.clone())
        for key in ("loss_qvalue", "loss_cql", "td_error", "pred_value", "target_value"):
            torch.testing.assert_close(out_ours[key], out_theirs[key], rtol=1e-5, atol=1e-6)
        assert out_ours["loss_qvalue"] > 1e-3 and out_ours["loss_cql"] > 1e-3
        opt_ours.zero_grad()
        opt_theirs.zero_grad()
        (out_ours["loss_qvalue"] + out_ours["loss_cql"]).backward()
        (out_theirs["loss_qvalue"] + out_theirs["loss_cql"]).backward()
        for a, b in zip(linears(inner_net(actor)), linears(mlp), strict=True):
            torch.testing.assert_close(a.weight.grad, b.weight.grad, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(a.bias.grad, b.bias.grad, rtol=1e-4, atol=1e-6)
        opt_ours.step()
        opt_theirs.step()
        if updater is not None:
            updater.step()
            assert all(torch.equal(p, t) for p, t in _param_pairs(ours))


def test_distributional_double_without_cql_equals_torchrl_distributional_dqn():
    """With cql_weight=0 the C51 double-Q part is TorchRL's DistributionalDQNLoss (Rainbow's)."""
    actor = make_cql_actor(4, 3, n_atoms=11, v_min=-3.0, v_max=3.0, hidden=(16, 16))
    ours = DistributionalCQLLoss(copy.deepcopy(actor), gamma=0.9, cql_weight=0.0, double=True)
    theirs = DistributionalDQNLoss(copy.deepcopy(actor), gamma=0.9)
    # make target and online networks disagree, identically in both losses
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for (ko, to), (kt, tt) in zip(
            ours.target_value_network_params.items(True, True),
            theirs.target_value_network_params.items(True, True),
            strict=True,
        ):
            assert ko == kt
            if to.is_floating_point() and ko[-1] in ("weight", "bias"):
                noise = 0.3 * torch.randn(to.shape, generator=g)
                to.add_(noise)
                tt.add_(noise)
    data = make_batch(48, 4, 3, seed=8)
    out_ours, out_theirs = ours(data.clone()), theirs(data.clone())
    torch.testing.assert_close(out_ours["loss_qvalue"], out_theirs["loss"])
    assert out_ours["loss_cql"] == 0


# --- categorical projection --------------------------------------------------------------------


def reference_projection(p, r, nt, gamma, z):
    """Textbook C51 projection, one atom at a time (Bellemare et al. 2017, Algorithm 1)."""
    v_min, v_max, n = float(z[0]), float(z[-1]), len(z)
    dz = (v_max - v_min) / (n - 1)
    m = torch.zeros_like(p, dtype=torch.float64)
    for b in range(p.shape[0]):
        for j in range(n):
            tz = min(max(float(r[b]) + gamma * float(nt[b]) * float(z[j]), v_min), v_max)
            pos = (tz - v_min) / dz
            lo, hi = int(pos // 1), int(-(-pos // 1))
            if lo == hi:
                m[b, lo] += p[b, j]
            else:
                m[b, lo] += p[b, j] * (hi - pos)
                m[b, hi] += p[b, j] * (pos - lo)
    return m.to(p.dtype)


def test_categorical_projection_by_hand():
    z = torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0])  # 5 atoms, dz = 1
    gamma = 0.5
    p = torch.tensor(
        [
            [0.0, 0.0, 0.0, 0.0, 1.0],  # all at z=2:  Tz = .25 + .5*2 = 1.25 -> .75 on 1, .25 on 2
            [0.2, 0.2, 0.2, 0.2, 0.2],  # Tz = .5 + .5z = -.5, 0, .5, 1, 1.5
            [0.1, 0.2, 0.3, 0.2, 0.2],  # Tz = 3 + .5z in [2, 4]: everything clipped to v_max = 2
            [0.5, 0.0, 0.0, 0.0, 0.5],  # Tz = -1.5 + .5z: z=-2 -> -2.5 clipped to -2; z=2 -> -.5
            [0.3, 0.1, 0.2, 0.3, 0.1],  # terminal: Tz = r = .3 for every atom
            [0.3, 0.1, 0.2, 0.3, 0.1],  # terminal, r = -7 clipped to v_min
        ]
    )
    r = torch.tensor([0.25, 0.5, 3.0, -1.5, 0.3, -7.0])
    nt = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    expected = torch.tensor(
        [
            [0.0, 0.0, 0.0, 0.75, 0.25],
            # -.5 -> .1 to -1, .1 to 0;  0 -> .2 to 0;  .5 -> .1 to 0, .1 to 1;  1 -> .2 to 1;
            # 1.5 -> .1 to 1, .1 to 2
            [0.0, 0.1, 0.4, 0.4, 0.1],
            [0.0, 0.0, 0.0, 0.0, 1.0],
            # -2 gets .5; -.5 splits .25 / .25 between -1 and 0
            [0.5, 0.25, 0.25, 0.0, 0.0],
            [0.0, 0.0, 0.7, 0.3, 0.0],
            [1.0, 0.0, 0.0, 0.0, 0.0],
        ]
    )
    m = categorical_projection(p, r, nt, gamma, z)
    torch.testing.assert_close(m, expected)
    # booleans for not_terminal work the same
    torch.testing.assert_close(categorical_projection(p, r, nt.bool(), gamma, z), expected)


def test_categorical_projection_matches_reference_on_random_input():
    g = torch.Generator().manual_seed(1)
    z = make_support(-3.0, 7.0, 11)
    p = torch.softmax(torch.randn(40, 11, generator=g), -1)
    r = 4 * torch.randn(40, generator=g)  # large enough to hit both clips
    nt = (torch.rand(40, generator=g) > 0.3).float()
    m = categorical_projection(p, r, nt, 0.9, z)
    torch.testing.assert_close(m, reference_projection(p, r, nt, 0.9, z), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(m.sum(-1), torch.ones(40))


# --- double Q ----------------------------------------------------------------------------------


def set_head_bias(loss: DistributionalCQLLoss, params, bias_an: torch.Tensor) -> None:
    """Zero the Q head's weights and set its bias, [A, n_atoms], in a params TensorDict."""
    net = inner_net(loss)
    prefix = next(
        k[:-1]
        for k in params.keys(True, True)
        if isinstance(k, tuple) and k[-2:] == ("advantage_head", "bias")
    )
    with torch.no_grad():
        params.get((*prefix, "weight")).zero_()
        params.get((*prefix, "bias")).copy_(bias_an.reshape(net.n_actions * net.n_atoms))


def test_double_q_distributional_online_picks_target_evaluates():
    z = torch.linspace(-2.0, 2.0, 5)
    actor = make_cql_actor(3, 2, n_atoms=5, v_min=-2.0, v_max=2.0, dueling=False, hidden=(8,))
    loss = DistributionalCQLLoss(actor, gamma=0.5, double=True)
    # With zero head weights every state has the same distributions: softmax of the bias.
    # Online: action 0 has its mass high (E ~ +2), action 1 low -> online picks 0.
    # Target: swapped -> the target alone would pick action 1.
    ramp = 4.0 * z
    set_head_bias(loss, loss.value_network_params, torch.stack([ramp, -ramp]))
    set_head_bias(loss, loss.target_value_network_params, torch.stack([-ramp, ramp]))
    data = make_batch(16, 3, 2, seed=3)
    reward = data["next", "reward"].squeeze(-1)
    nt = (~data["next", "terminated"]).squeeze(-1).float()
    p_target = {0: torch.softmax(-ramp, 0), 1: torch.softmax(ramp, 0)}
    p_online0 = torch.softmax(ramp, 0)

    m, next_action = loss.value_target(data)
    assert (next_action == 0).all()
    expect = categorical_projection(p_target[0].expand(16, 5), reward, nt, 0.5, z)
    torch.testing.assert_close(m, expect)
    # and it is neither the target's own choice nor the online network's evaluation
    for wrong in (p_target[1], p_online0):
        alt = categorical_projection(wrong.expand(16, 5), reward, nt, 0.5, z)
        assert (m - alt).abs().max() > 0.1

    # the loss is the cross-entropy to that target at the data action
    out = loss(data.clone())
    log_p = torch.log_softmax(torch.stack([ramp, -ramp]), -1)[data["action"]]  # [B, n_atoms]
    torch.testing.assert_close(out["loss_qvalue"], -(expect * log_p).sum(-1).mean())
    torch.testing.assert_close(out["target_value"], (expect @ z).mean())

    loss.double = False  # plain C51: the target network picks (action 1) and evaluates
    m_single, next_single = loss.value_target(data)
    live = nt.bool()
    assert live.any() and (~live).any()
    assert (next_single[live] == 1).all() and (next_single[~live] == 0).all()  # terminal s': not evaluated
    torch.testing.assert_close(
        m_single, categorical_projection(p_target[1].expand(16, 5), reward, nt, 0.5, z)
    )


def test_double_q_scalar_online_picks_target_evaluates():
    actor = make_cql_actor(3, 2, n_atoms=1, dueling=False, hidden=(8,))
    loss = DistributionalCQLLoss(actor, gamma=0.9, double=True)
    set_head_bias(loss, loss.value_network_params, torch.tensor([[1.0], [0.0]]))  # picks 0
    set_head_bias(loss, loss.target_value_network_params, torch.tensor([[-1.0], [3.0]]))  # picks 1
    data = make_batch(8, 3, 2, seed=4)
    r = data["next", "reward"].squeeze(-1)
    nt = (~data["next", "terminated"]).squeeze(-1).float()
    y, a = loss.value_target(data)
    assert (a == 0).all()
    torch.testing.assert_close(y, r + 0.9 * nt * -1.0)
    loss.double = False
    y, a = loss.value_target(data)
    live = nt.bool()
    assert live.any() and (~live).any()
    assert (a[live] == 1).all() and (a[~live] == 0).all()
    torch.testing.assert_close(y, r + 0.9 * nt * 3.0)


@pytest.mark.parametrize("n_atoms,dueling", [(1, False), (11, True)])
@pytest.mark.parametrize("feature_dim", [None, 3])
@pytest.mark.parametrize("terminal", ["some", "all", "none"])
def test_target_skips_terminal_rows_exactly(n_atoms, dueling, feature_dim, terminal):
    """The networks run on non-terminal s' only; the target equals one computed on every row."""
    torch.manual_seed(0)
    n_actions = 4
    actor = make_cql_actor(3, n_actions, feature_dim=feature_dim, n_atoms=n_atoms, v_min=-3.0, v_max=3.0,
                           dueling=dueling, hidden=(8,))
    loss = DistributionalCQLLoss(actor, gamma=0.9, double=True)
    with torch.no_grad():  # a target network unlike the online one
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    data = make_batch(12, 3, n_actions, seed=5, features=feature_dim)
    done = {"some": torch.arange(12) % 3 == 0, "all": torch.ones(12, dtype=torch.bool),
            "none": torch.zeros(12, dtype=torch.bool)}[terminal]
    data["next", "terminated"] = done.unsqueeze(-1)
    data["next", "done"] = done.unsqueeze(-1)
    y, a = loss.value_target(data)

    # reference: both networks on every row, terminal rows masked only afterwards
    def values(params):
        td = data["next"].select(*loss.value_network.in_keys).clone()
        with params.to_module(loss.value_network):
            return loss.value_network(td)["action_value"]
    with torch.no_grad():
        target_av, online_av = values(loss.target_value_network_params), values(loss.value_network_params)
    r, nt = data["next", "reward"].squeeze(-1), (~done).float()
    if n_atoms == 1:
        pick = online_av.argmax(-1)
        expect = r + 0.9 * nt * target_av.gather(-1, pick.unsqueeze(-1)).squeeze(-1)
    else:
        z = loss.support
        pick = (online_av.exp().transpose(-1, -2) @ z).argmax(-1)
        probs = target_av.exp().transpose(-1, -2)[torch.arange(12), pick]
        expect = categorical_projection(probs, r, nt, 0.9, z)
    torch.testing.assert_close(y, expect)
    assert (a[~done] == pick[~done]).all() and (a[done] == 0).all()


# --- dueling -----------------------------------------------------------------------------------


def test_dueling_combine_is_invariant_to_advantage_shift():
    v, a = torch.randn(5, 7), torch.randn(5, 7, 3)  # [B, n_atoms], [B, n_atoms, A]
    c = torch.randn(5, 7, 1)  # any constant per (state, atom), the same for every action
    torch.testing.assert_close(dueling_combine(v, a + c), dueling_combine(v, a))
    assert not torch.allclose(dueling_combine(None, a + c), dueling_combine(None, a))
    # the actions-first layout used inside the network agrees
    torch.testing.assert_close(
        dueling_combine(v, a.transpose(-1, -2), action_dim=-2).transpose(-1, -2),
        dueling_combine(v, a),
    )


@pytest.mark.parametrize("n_atoms", [1, 9])
@pytest.mark.parametrize("feature_dim", [None, 3])
def test_dueling_network_ignores_constant_added_to_all_advantages(n_atoms, feature_dim):
    def shifted_outputs(dueling):
        net = DuelingDistributionalQNet(
            5, 6, feature_dim=feature_dim, n_atoms=n_atoms, dueling=dueling, hidden=(16, 16)
        )
        args = [torch.randn(4, 5)] + ([torch.randn(4, 6, feature_dim)] if feature_dim else [])
        before = net(*args)
        layer = net.advantage_output_layer
        c = torch.randn(n_atoms)  # per-atom constant shared by every action
        with torch.no_grad():
            if feature_dim is None:  # bias laid out [A, n_atoms]
                layer.bias.view(6, n_atoms).add_(c)
            else:  # one head shared by all actions: its bias is the per-atom advantage shift
                layer.bias.add_(c)
        return before, net(*args)

    before, after = shifted_outputs(dueling=True)
    torch.testing.assert_close(after, before)
    before, after = shifted_outputs(dueling=False)  # the same shift does move a plain head
    assert (after - before).abs().max() > 1e-3


# --- the CQL term ------------------------------------------------------------------------------


@pytest.mark.parametrize("n_atoms", [1, 21])
def test_cql_term_penalises_and_pushes_down_out_of_data_actions(n_atoms):
    actor = make_cql_actor(3, 2, n_atoms=n_atoms, v_min=-5.0, v_max=5.0, hidden=(16,))
    loss = DistributionalCQLLoss(actor, cql_weight=1.0)
    data = make_batch(32, 3, 2, seed=5)
    data["action"] = torch.zeros(32, dtype=torch.long)  # the data only ever takes action 0
    head = inner_net(actor).advantage_head
    atoms = torch.linspace(-1.0, 1.0, n_atoms)

    def q_values():
        with torch.no_grad():
            td = actor(data.select("observation").clone())
        av = td["action_value"]
        return av if n_atoms == 1 else (av.exp() * actor.support[:, None]).sum(-2)

    def cql_with_action1_bias(level):
        with torch.no_grad():
            head.bias.view(2, n_atoms)[1] = level * (atoms if n_atoms > 1 else 1.0)
        return loss(data.clone())["loss_cql"]

    low, high = cql_with_action1_bias(-4.0), cql_with_action1_bias(4.0)
    assert high > low + 0.5
    q = q_values()
    assert (
        q[:, 1] > q[:, 0]
    ).float().mean() > 0.9  # action 1 (never in the data) is valued highest

    opt = torch.optim.Adam(loss.parameters(), lr=0.05)
    for _ in range(25):
        opt.zero_grad()
        loss(data.clone())["loss_cql"].backward()
        opt.step()
    q_after = q_values()
    assert q_after[:, 1].mean() < q[:, 1].mean() - 0.5
    assert (q_after[:, 1] - q_after[:, 0]).mean() < (q[:, 1] - q[:, 0]).mean() - 0.5
    assert loss(data.clone())["loss_cql"] < high

    # cql_weight scales the term; 0 switches it off
    plain = loss(data.clone())["loss_cql"]
    loss3 = DistributionalCQLLoss(actor, cql_weight=3.0)
    torch.testing.assert_close(loss3(data.clone())["loss_cql"], 3 * plain)
    assert DistributionalCQLLoss(actor, cql_weight=0.0)(data.clone())["loss_cql"] == 0


# --- target network updates --------------------------------------------------------------------


def _param_pairs(loss):
    src = loss.value_network_params
    tgt = loss.target_value_network_params
    return [(src.get(k), tgt.get(k)) for k, v in src.items(True, True) if v.requires_grad]


def _perturb_online(loss):
    with torch.no_grad():
        for p, _ in _param_pairs(loss):
            p.add_(0.1 * torch.randn_like(p))


def test_soft_update_moves_target_towards_online():
    loss = DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=11, hidden=(16,)))
    updater = SoftUpdate(loss, tau=0.25)
    data = make_batch(16, 4, 2)
    loss.double = False
    before, _ = loss.value_target(data)
    _perturb_online(loss)
    old_targets = [t.clone() for _, t in _param_pairs(loss)]
    # the bootstrap reads the target network, so it has not moved yet
    torch.testing.assert_close(loss.value_target(data)[0], before)
    updater.step()
    for (p, t), t_old in zip(_param_pairs(loss), old_targets, strict=True):
        torch.testing.assert_close(t, 0.75 * t_old + 0.25 * p)
    assert (loss.value_target(data)[0] - before).abs().max() > 1e-4


@pytest.mark.parametrize("features", [None, 3])
def test_foreach_soft_update_is_bitwise_torchrl_soft_update(features):
    """ForeachSoftUpdate (train_cql's target update) gives bitwise TorchRL SoftUpdate's targets
    over a training run, tau and eps alike, and keeps its state dict."""
    from droid_rl.objectives.target import ForeachSoftUpdate

    def run(updater_cls, **kw):
        torch.manual_seed(0)
        loss = DistributionalCQLLoss(make_cql_actor(4, 3, feature_dim=features, n_atoms=11, hidden=(16,)))
        updater = updater_cls(loss, **kw)
        opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
        for step in range(5):
            out = loss(make_batch(16, 4, 3, features=features, seed=step))
            opt.zero_grad()
            (out["loss_qvalue"] + out["loss_cql"]).backward()
            opt.step()
            updater.step()
        return [t.clone() for _, t in _param_pairs(loss)], updater.state_dict()

    theirs, their_state = run(SoftUpdate, tau=0.3)
    for kw in ({"tau": 0.3}, {"eps": 0.7}):
        ours, our_state = run(ForeachSoftUpdate, **kw)
        assert our_state == their_state
        for a, b in zip(ours, theirs, strict=True):
            assert torch.equal(a, b)
    moved, _ = run(ForeachSoftUpdate, tau=0.1)  # a different rate gives different targets
    assert any(not torch.equal(a, b) for a, b in zip(moved, theirs))


def test_foreach_soft_update_follows_a_moved_loss():
    """A loss moved (here to float64) after its updater was made: ForeachSoftUpdate updates the
    moved parameters, as TorchRL's SoftUpdate does, not the data they had before."""
    from droid_rl.objectives.target import ForeachSoftUpdate

    def run(updater_cls):
        torch.manual_seed(0)
        loss = DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=11, hidden=(8,)))
        updater = updater_cls(loss, tau=0.5)
        updater.step()
        loss.to(torch.float64)
        _perturb_online(loss)
        updater.step()
        return [t.clone() for _, t in _param_pairs(loss)]

    theirs, ours = run(SoftUpdate), run(ForeachSoftUpdate)
    assert all(t.dtype == torch.float64 for t in ours)
    for a, b in zip(ours, theirs, strict=True):
        assert torch.equal(a, b)


def test_a_loss_moved_to_float64_equals_the_reference_in_float64():
    """After ``loss.to(float64)`` the parameters swapped into the network are the moved ones: the
    losses are the reference's to float64 rounding."""
    torch.manual_seed(0)
    loss = DistributionalCQLLoss(make_cql_actor(4, 3, n_atoms=11, hidden=(16,))).to(torch.float64)
    batch = make_batch(16, 4, 3).apply(lambda t: t.double() if t.is_floating_point() else t)
    ours, theirs = loss(batch.clone()), reference_cql(loss, batch.clone())
    for key in ("loss_qvalue", "loss_cql"):
        assert ours[key].dtype == torch.float64
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-12, atol=0)


def test_hard_update_copies_online_into_target_every_n_steps():
    interval = 3
    loss = DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=11, hidden=(16,)))
    updater = HardUpdate(loss, value_network_update_interval=interval)
    frozen = [t.clone() for _, t in _param_pairs(loss)]
    copied_at = None
    for step in range(1, interval + 3):
        _perturb_online(loss)
        updater.step()
        if all(torch.equal(p, t) for p, t in _param_pairs(loss)):
            copied_at = step
            break
        # until the copy the target network does not move at all
        assert all(torch.equal(t, f) for (_, t), f in zip(_param_pairs(loss), frozen, strict=True))
    # TorchRL counts from 0, so the first copy comes after `interval` or `interval + 1` steps
    assert copied_at in (interval, interval + 1)


# --- Mars input: state [B, 9] + per-action features [B, 4096, F] -------------------------------


@pytest.mark.parametrize("dueling", [True, False])
def test_mars_variant_matches_one_action_at_a_time(dueling):
    B, A, F, N = 2, 4096, 3, 11
    actor = make_cql_actor(9, A, feature_dim=F, n_atoms=N, dueling=dueling, hidden=(16, 16))
    net = inner_net(actor)
    data = make_batch(B, 9, A, features=F, seed=6)
    td = actor(data.select("observation", "action_features").clone())
    assert td["action_value"].shape == (B, N, A)
    assert td["action"].shape == (B,)
    expected_q = (td["action_value"].exp() * actor.support[:, None]).sum(-2)  # [B, A]
    assert torch.equal(td["action"], expected_q.argmax(-1))

    obs, feats = data["observation"], data["action_features"]
    with torch.no_grad():
        value, adv = net.streams(obs, feats)  # [B, N], [B, N, A]
        # every action alone: [B * A] states with a single action's features each
        v1, a1 = net.streams(obs.repeat_interleave(A, 0), feats.reshape(B * A, 1, F))
        adv_alone = a1.reshape(B, A, N).transpose(-1, -2)
        torch.testing.assert_close(adv, adv_alone, rtol=1e-5, atol=1e-5)
        for j in (0, 1, 777, A - 1):  # and literally one at a time for a few actions
            _, aj = net.streams(obs, feats[:, j : j + 1])
            torch.testing.assert_close(adv[..., j], aj[..., 0], rtol=1e-5, atol=1e-5)
        if dueling:
            torch.testing.assert_close(v1.reshape(B, A, N)[:, 0], value)
            logits = value[..., None] + adv_alone - adv_alone.mean(-1, keepdim=True)
        else:
            assert value is None
            logits = adv_alone
        torch.testing.assert_close(
            td["action_value"], torch.log_softmax(logits, -2), rtol=1e-5, atol=1e-5
        )


def test_mars_loss_runs_and_backpropagates():
    B, A, F = 3, 4096, 2
    actor = make_cql_actor(9, A, feature_dim=F, n_atoms=5, hidden=(8, 8))
    loss = DistributionalCQLLoss(actor)
    assert ("next", "action_features") in loss.in_keys
    out = loss(make_batch(B, 9, A, features=F, seed=7))
    total = out["loss_qvalue"] + out["loss_cql"]
    assert torch.isfinite(total)
    total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in loss.parameters())


@pytest.mark.parametrize("n_atoms,feature_dim,terminal", [(11, 3, "some"), (11, None, "none"),
                                                          (1, 3, "some"), (1, None, "none")])
def test_loss_runs_under_bfloat16_autocast(n_atoms, feature_dim, terminal):
    """Under CPU bfloat16 autocast the networks run in bfloat16 while the targets stay in the
    reward's float32 (the target rows are written into a float32 tensor): the losses are float32,
    near the float32 losses, and backpropagate."""
    torch.manual_seed(0)
    actor = make_cql_actor(3, 6, feature_dim=feature_dim, n_atoms=n_atoms, v_min=-3.0, v_max=3.0,
                           hidden=(16,))
    loss = DistributionalCQLLoss(actor, gamma=0.9, double=True)
    data = make_batch(12, 3, 6, seed=5, features=feature_dim)
    done = (torch.arange(12) % 3 == 0) if terminal == "some" else torch.zeros(12, dtype=torch.bool)
    data["next", "terminated"] = done.unsqueeze(-1)
    data["next", "done"] = done.unsqueeze(-1)
    full = loss(data.clone())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = loss(data.clone())
        target, _ = loss.value_target(data.clone())
    assert target.dtype == torch.float32
    for key in ("loss_qvalue", "loss_cql"):
        assert half[key].dtype == torch.float32
        torch.testing.assert_close(half[key], full[key], rtol=0.05, atol=0.05)
    (half["loss_qvalue"] + half["loss_cql"]).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in loss.parameters())


# --- TorchRL conventions -----------------------------------------------------------------------


def test_actor_follows_torchrl_conventions():
    actor = make_cql_actor(4, 3, n_atoms=7)
    assert isinstance(actor, DistributionalQValueActor)
    assert isinstance(make_cql_actor(4, 3, n_atoms=1), QValueActor)
    td = actor(TensorDict({"observation": torch.randn(10, 4)}, [10]))
    av = td["action_value"]
    assert av.shape == (10, 7, 3)  # [B, n_atoms, n_actions], log-probabilities over atoms
    torch.testing.assert_close(av.exp().sum(-2), torch.ones(10, 3))
    q = (av.exp() * actor.support[:, None]).sum(-2)
    assert torch.equal(td["action"], q.argmax(-1)) and td["action"].dtype == torch.int64
    assert actor.spec["action"].space.n == 3


def test_loss_keys_reduction_and_priority():
    loss = DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=11, hidden=(16,)))
    assert loss.dueling and loss.distributional and loss.double
    assert not DistributionalCQLLoss(make_cql_actor(4, 2, dueling=False)).dueling
    assert loss.out_keys == ["loss_qvalue", "loss_cql"]
    data = make_batch(12, 4, 2)
    out = loss(data)
    assert set(out.keys()) == {"loss_qvalue", "loss_cql", "td_error", "pred_value", "target_value"}
    assert data["td_error"].shape == (12, 1) and not data["td_error"].requires_grad

    loss_none = DistributionalCQLLoss(
        make_cql_actor(4, 2, n_atoms=11, hidden=(16,)), reduction="none"
    )
    per_sample = loss_none(make_batch(12, 4, 2))
    assert per_sample["loss_qvalue"].shape == (12,) and per_sample["loss_cql"].shape == (12,)

    renamed = make_batch(12, 4, 2)
    renamed["next", "r2"] = renamed["next"].pop("reward") * 0 + 5.0
    loss.set_keys(reward="r2")
    assert ("next", "r2") in loss.in_keys and ("next", "reward") not in loss.in_keys
    out = loss(renamed)
    assert torch.isfinite(out["loss_qvalue"])
    # functional (non-tensordict) call, as TorchRL's dispatch allows
    flat = {
        "_".join(k) if isinstance(k, tuple) else k: v
        for k, v in renamed.items(True, True)
        if k not in ("td_error", "pred_val")
    }
    loss_qvalue, _loss_cql = loss(**flat)
    torch.testing.assert_close(loss_qvalue, out["loss_qvalue"])


@pytest.mark.parametrize("n_atoms", [1, 11])
def test_term_methods_compose_forward(n_atoms):
    """value_loss and cql_loss, called in turn as in TorchRL's DiscreteCQLLoss, are forward's two
    losses and gradients; cql_loss reads the expected values value_loss wrote."""
    loss = DistributionalCQLLoss(make_cql_actor(4, 3, n_atoms=n_atoms, hidden=(16,)), cql_weight=0.5)
    data = make_batch(12, 4, 3)
    whole = loss(data.clone())
    td = data.clone()
    loss_qvalue, metadata = loss.value_loss(td)
    assert td["pred_val"].shape == (12, 3) and td["pred_val"].requires_grad
    loss_cql, extra = loss.cql_loss(td)
    assert extra == {}
    assert set(metadata) == {"td_error", "pred_value", "target_value"}
    torch.testing.assert_close(loss_qvalue, whole["loss_qvalue"], rtol=0, atol=0)
    torch.testing.assert_close(loss_cql, whole["loss_cql"], rtol=0, atol=0)
    for key, value in metadata.items():
        torch.testing.assert_close(value, whole[key], rtol=0, atol=0)
    params = list(loss.parameters())
    for ours, theirs in ((loss_qvalue, whole["loss_qvalue"]), (loss_cql, whole["loss_cql"])):
        for a, b in zip(torch.autograd.grad(ours, params, allow_unused=True, retain_graph=True),
                        torch.autograd.grad(theirs, params, allow_unused=True, retain_graph=True)):
            assert (a is None) == (b is None) and (a is None or torch.equal(a, b))
    # the conservative term is the gap between the soft maximum and the data action's value
    q = td["pred_val"].detach()
    gap = torch.logsumexp(q, -1) - q[torch.arange(12), data["action"]]
    torch.testing.assert_close(loss_cql.detach(), 0.5 * gap.mean())
    with pytest.raises(DroidInputError, match="pred_val.*value_loss"):
        loss.cql_loss(data.clone())


def test_the_loss_needs_a_dueling_distributional_q_net():
    """The loss calls its DuelingDistributionalQNet directly: a TorchRL actor around another
    network is refused at construction, naming the argument."""
    spec = Categorical(3)
    actor = QValueActor(MLP(in_features=4, out_features=3, num_cells=[8]), in_keys=["observation"],
                        spec=spec)
    with pytest.raises(ConfigError, match="value_network: expected an actor around one "
                                          "DuelingDistributionalQNet"):
        DistributionalCQLLoss(actor)
    loss = DistributionalCQLLoss(make_cql_actor(4, 3, n_atoms=5, hidden=(8,)))
    assert loss.q_network is inner_net(loss)


# --- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_atoms": 0}, "n_atoms"),
        ({"n_atoms": -3}, "n_atoms"),
        ({"n_atoms": 2.5}, "n_atoms"),
        ({"v_min": 1.0, "v_max": 1.0}, "v_min"),
        ({"v_min": 3.0, "v_max": -3.0}, "v_min"),
        ({"v_min": float("nan")}, "v_min"),
        ({"hidden": ()}, "hidden"),
        ({"hidden": (16, 0)}, "hidden"),
        ({"feature_dim": 0}, "feature_dim"),
    ],
)
def test_bad_network_config(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        make_cql_actor(4, 2, **kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"gamma": 1.5}, "gamma"),
        ({"gamma": -0.1}, "gamma"),
        ({"cql_weight": -1.0}, "cql_weight"),
        ({"cql_weight": float("inf")}, "cql_weight"),
        ({"loss_function": "huber"}, "loss_function"),
        ({"reduction": "max"}, "reduction"),
        ({"distributional": False}, "distributional"),
    ],
)
def test_bad_loss_config(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=5), **kwargs)


def test_distributional_loss_needs_a_distributional_network():
    with pytest.raises(ConfigError, match="distributional"):
        DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=1), distributional=True)
    with pytest.raises(ConfigError, match="value_network"):
        DistributionalCQLLoss(nn.Linear(4, 2))


@pytest.mark.parametrize(
    "missing",
    [
        "observation",
        "action",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "terminated"),
        ("next", "done"),
    ],
)
def test_missing_key(missing):
    loss = DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=5, hidden=(8,)))
    data = make_batch(6, 4, 2)
    del data[missing]
    with pytest.raises(
        DroidInputError, match=str(missing[-1] if isinstance(missing, tuple) else missing)
    ):
        loss(data)


def test_bad_batch_values():
    loss = DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=5, hidden=(8,)))
    data = make_batch(6, 4, 2)
    bad = data.clone()
    bad["action"] = torch.tensor([0, 1, 2, 0, 1, 0])  # 2 is out of range for 2 actions
    with pytest.raises(DroidInputError, match="action"):
        loss(bad)
    bad = data.clone()
    bad["action"] = bad["action"].float()
    with pytest.raises(DroidInputError, match="action"):
        loss(bad)
    bad = data.clone()
    bad["next", "reward"] = torch.zeros(6, 2)
    with pytest.raises(DroidInputError, match="reward"):
        loss(bad)
    with pytest.raises(DroidInputError, match="batch"):
        loss(torch.stack([data, data], 0))
    bad = data.clone()
    bad["observation"] = torch.zeros(6, 5)
    with pytest.raises(DroidInputError, match="observation"):
        loss(bad)


def test_bad_mars_features_and_projection_shapes():
    actor = make_cql_actor(9, 16, feature_dim=3, n_atoms=5, hidden=(8,))
    td = TensorDict(
        {"observation": torch.randn(2, 9), "action_features": torch.randn(2, 16, 4)}, [2]
    )  # F = 4, not 3
    with pytest.raises(DroidInputError, match="action_features"):
        actor(td)
    z = torch.linspace(-1, 1, 5)
    with pytest.raises(DroidInputError, match="next_probs"):
        categorical_projection(torch.ones(3, 4) / 4, torch.zeros(3), torch.ones(3), 0.9, z)
    with pytest.raises(DroidInputError, match="reward"):
        categorical_projection(torch.ones(3, 5) / 5, torch.zeros(3, 1), torch.ones(3), 0.9, z)
