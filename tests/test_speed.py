"""The fast training step (docs/speed.md): the same losses and gradients as the test oracles
(tests/avril_reference.py for AVRIL and DROID, tests/cql_reference.py for CQL: every network at
every action), each network evaluated only at the actions its terms read, no host reads in a
compiled step, and ``device=`` placement."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from avril_reference import ReferenceAVRILLoss, opaque_networks, reference_avril
from conftest import raw_demos
from cql_reference import ReferenceCQLLoss
from droid_rl.data import make_demonstrations
from droid_rl.downstream import train_cql
from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.evaluation.model import LearnedModel
from droid_rl.methods import METHODS, build_loss
from droid_rl.modules import PerActionNet, QHead, RewardHead
from droid_rl.modules.distributional import make_cql_actor
from droid_rl.objectives import AVRILLoss
from droid_rl.objectives.avril import takes_actions
from droid_rl.objectives.cql import DistributionalCQLLoss
from droid_rl.training import TrainingConfig, train_offline

OBS, N_ACT, FEAT, N_DEMO, B = 9, 64, 13, 4, 8


def mars_batch(seed: int = 1, *, features: bool = True, terminal: str = "some",
               reward: bool = False, n_actions: int = N_ACT, batch: int = B) -> TensorDict:
    """A small Mars-shaped batch: ``[state, features(s, a)]`` input, every other transition ends
    its (2-step) episode."""
    g = torch.Generator().manual_seed(seed)
    done = {"some": torch.arange(batch) % 2 == 1, "none": torch.zeros(batch, dtype=torch.bool),
            "all": torch.ones(batch, dtype=torch.bool)}[terminal].unsqueeze(-1)
    data = {
        "observation": torch.randn(batch, OBS, generator=g),
        "action": torch.randint(0, n_actions, (batch,), generator=g),
        "demonstrator": torch.arange(batch) % N_DEMO,
        ("next", "observation"): torch.randn(batch, OBS, generator=g),
        ("next", "action"): torch.randint(0, n_actions, (batch,), generator=g),
        ("next", "terminated"): done,
        ("next", "done"): done,
    }
    if features:
        data["action_features"] = torch.randn(batch, n_actions, FEAT, generator=g)
        data[("next", "action_features")] = torch.randn(batch, n_actions, FEAT, generator=g)
    if reward:
        data[("next", "reward")] = torch.rand(batch, 1, generator=g)
    return TensorDict(data, batch_size=[batch])


def _total(out: TensorDict) -> torch.Tensor:
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def losses_and_grads(loss: torch.nn.Module, batch: TensorDict):
    out = loss(batch.clone())
    params = list(loss.parameters())
    grads = torch.autograd.grad(_total(out), params, allow_unused=True)
    return out, [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]


def assert_same_step(reference: torch.nn.Module, fast: torch.nn.Module, batch: TensorDict) -> None:
    """Every output entry and every gradient agree, to float32 rounding of the largest entry."""
    out_r, g_r = losses_and_grads(reference, batch)
    out_f, g_f = losses_and_grads(fast, batch)
    assert set(out_r.keys()) == set(out_f.keys())
    scale = max(float(out_r[k].detach().abs().max()) for k in list(out_r.keys()))
    for k in list(out_r.keys()):
        torch.testing.assert_close(out_f[k], out_r[k], rtol=1e-5, atol=1e-6 * scale, msg=k)
    g_scale = max(float(g.abs().max()) for g in g_r)
    assert g_scale > 0
    for a, b in zip(g_f, g_r):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * g_scale)


def fast_and_reference(make):
    """The test oracle (tests/avril_reference.py) on the loss's own weights, and the loss."""
    torch.manual_seed(0)
    loss = make()
    return ReferenceAVRILLoss(loss), loss


# --- the loss == its oracle ---------------------------------------------------------------------


# the anchors (BC, IQ-Learn) read every action of one network anyway: nothing to compare
@pytest.mark.parametrize("method", sorted(m for m, c in METHODS.items() if c.objective == "avril"))
@pytest.mark.parametrize("features", [True, False])
@pytest.mark.parametrize("networks", ["heads", "generic"])
def test_fast_path_equals_reference_for_every_preset(method, features, networks):
    """``"generic"``: the same networks behind modules that take no ``action=``, which the loss
    evaluates at every action (its path for any TensorDictModule)."""
    kw = {"feature_dim": FEAT} if features else {}
    reference, fast = fast_and_reference(lambda: build_loss(
        method, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT, hidden=(16, 16), **kw))
    if networks == "generic":
        opaque_networks(fast)
        assert not takes_actions(fast.reward_network) and not takes_actions(fast.value_network)
    else:
        assert takes_actions(fast.reward_network) and takes_actions(fast.value_network)
    assert_same_step(reference, fast, mars_batch(features=features))
    # the oracle as benchmarks/mars_step.py times it: terminal next states skipped
    assert_same_step(ReferenceAVRILLoss(fast, skip_terminal=True), fast,
                     mars_batch(features=features))


@pytest.mark.parametrize("terminal", ["none", "all"])
@pytest.mark.parametrize("next_action", ["demonstrated", "expected", "soft"])
def test_fast_path_equals_reference_for_each_next_value(terminal, next_action):
    def make():
        base = build_loss("droid", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                          feature_dim=FEAT, hidden=(16, 16))
        return AVRILLoss(base.reward_network, base.value_network, enhancement_2=True,
                         next_action=next_action, inverse_temperature=2.0)

    reference, fast = fast_and_reference(make)
    assert_same_step(reference, fast, mars_batch(terminal=terminal))


@pytest.mark.parametrize("reduction", ["anchored", "mean", "sum"])
def test_fast_path_equals_reference_for_each_kl_action_reduction(reduction):
    reference, fast = fast_and_reference(lambda: build_loss(
        dataclasses.replace(METHODS["ablation_4"], kl_action_reduction=reduction),
        n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT, feature_dim=FEAT, hidden=(16, 16)))
    assert fast.kl_action_reduction == reduction
    assert_same_step(reference, fast, mars_batch())


@pytest.mark.parametrize("next_action", ["expected", "soft"])
def test_fast_path_equals_reference_with_a_detached_next_value(next_action):
    reference, fast = fast_and_reference(lambda: build_loss(
        dataclasses.replace(METHODS["droid"], next_action=next_action,
                            next_value_gradient="detached"),
        n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT, feature_dim=FEAT, hidden=(16, 16)))
    assert fast.next_value_gradient == "detached"
    assert_same_step(reference, fast, mars_batch())


def _cql(atoms: int, dueling: bool, double: bool, features: bool) -> DistributionalCQLLoss:
    actor = make_cql_actor(OBS, N_ACT, feature_dim=FEAT if features else None, n_atoms=atoms,
                           v_min=-1.0, v_max=2.0, dueling=dueling, hidden=(16, 16))
    loss = DistributionalCQLLoss(actor, double=double)
    with torch.no_grad():  # a target network apart from the online one, as after training
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.05 * torch.randn_like(p))
    return loss


def cql_and_reference(loss: DistributionalCQLLoss) -> tuple[torch.nn.Module, DistributionalCQLLoss]:
    """The test oracle (tests/cql_reference.py) on ``loss``'s own weights, and ``loss``."""
    torch.manual_seed(0)
    return ReferenceCQLLoss(loss), loss


@pytest.mark.parametrize(("atoms", "dueling", "double"),
                         [(51, True, True), (51, False, True), (51, True, False), (1, False, False),
                          (1, True, True)])
@pytest.mark.parametrize("terminal", ["some", "all", "none"])
def test_cql_equals_the_reference(atoms, dueling, double, terminal):
    torch.manual_seed(0)
    reference, loss = cql_and_reference(_cql(atoms, dueling, double, features=True))
    assert_same_step(reference, loss, mars_batch(terminal=terminal, reward=True))
    # the per-sample priority written into the batch agrees too
    a, b = mars_batch(terminal=terminal, reward=True), mars_batch(terminal=terminal, reward=True)
    reference(a), loss(b)
    torch.testing.assert_close(b["td_error"], a["td_error"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("atoms", "dueling", "double"),
                         [(51, True, True), (51, False, False), (1, False, False), (1, True, True)])
@pytest.mark.parametrize("terminal", ["some", "all", "none"])
def test_cql_equals_the_reference_for_vector_input(atoms, dueling, double, terminal):
    torch.manual_seed(0)
    reference, loss = cql_and_reference(_cql(atoms, dueling, double, features=False))
    assert_same_step(reference, loss, mars_batch(features=False, terminal=terminal, reward=True))


def test_cql_bad_action_still_raises_on_cpu():
    loss = _cql(51, True, True, features=True)
    bad = mars_batch(reward=True)
    bad["action"][0] = N_ACT
    with pytest.raises(DroidInputError, match="action"):
        loss(bad)


# --- single-action evaluation equals gathering from every action --------------------------------


def _gather(t: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``t [B, A, ...]`` at ``action [B, K]`` -> ``[B, K, ...]``."""
    index = action.reshape(*action.shape, *([1] * (t.ndim - 2))).expand(*action.shape, *t.shape[2:])
    return t.gather(1, index)


@pytest.mark.parametrize("members", [1, N_DEMO])
@pytest.mark.parametrize("features", [True, False])
def test_per_action_net_at_actions_equals_gathering(members, features):
    torch.manual_seed(0)
    net = PerActionNet(members, OBS, N_ACT, 3, feature_dim=FEAT if features else None,
                       hidden=(16, 16),
                       feature_loc=torch.randn(FEAT) if features else None,
                       feature_scale=torch.rand(FEAT) + 0.5 if features else None)
    batch = mars_batch(features=features)
    obs, demo = batch["observation"], batch["demonstrator"]
    feats = batch.get("action_features", None)
    action = torch.randint(0, N_ACT, (B, 5))
    full = net(obs, demo, feats)  # [B, A, 3]
    torch.testing.assert_close(net(obs, demo, feats, action), _gather(full, action),
                               rtol=1e-5, atol=1e-6)


def test_heads_at_one_action_equal_gathering():
    torch.manual_seed(0)
    kw = {"feature_dim": FEAT, "hidden": (16, 16)}
    reward = RewardHead(PerActionNet(N_DEMO, OBS, N_ACT, 2, **kw),
                        PerActionNet(1, OBS, N_ACT, 2, **kw))
    q = QHead(PerActionNet(N_DEMO, OBS, N_ACT, 1, **kw), PerActionNet(1, OBS, N_ACT, 1, **kw))
    batch = mars_batch()
    args = batch["observation"], batch["demonstrator"], batch["action_features"]
    action = batch["action"].reshape(-1, 1)
    for head in (reward, q):
        full, at = head(*args), head(*args, action)
        assert len(full) == len(at)
        for f, a in zip(full, at):
            torch.testing.assert_close(a, f.gather(-1, action), rtol=1e-5, atol=1e-6)
    mean_a, log_std_a, strategy = reward.at_action_with_strategy(*args, batch["action"])
    mean, log_std, strategy_full = reward(*args)
    torch.testing.assert_close(mean_a, mean.gather(-1, action).squeeze(-1), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(log_std_a, log_std.gather(-1, action).squeeze(-1),
                               rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(strategy, strategy_full, rtol=0, atol=0)


@pytest.mark.parametrize(("atoms", "dueling", "features"),
                         [(51, True, True), (51, False, True), (1, True, True), (1, False, True),
                          (51, True, False), (1, False, False)])
def test_cql_network_at_action_equals_gathering(atoms, dueling, features):
    torch.manual_seed(0)
    actor = make_cql_actor(OBS, N_ACT, feature_dim=FEAT if features else None, n_atoms=atoms,
                           dueling=dueling, hidden=(16, 16))
    net = actor.module[0].module
    batch = mars_batch(features=features)
    args = (batch["observation"], batch["action_features"]) if features else (batch["observation"],)
    action = batch["action"]
    full = net(*args)  # [B, n_atoms, A] log-probs, or [B, A] Q values
    at = net.at_action(*args, action=action)
    if atoms == 1:
        expected = full.gather(-1, action.reshape(-1, 1)).squeeze(-1)
    else:
        expected = full[torch.arange(B), :, action]
    torch.testing.assert_close(at, expected, rtol=1e-5, atol=1e-6)
    # the logits are what forward normalises
    logits = net.logits(*args)  # [B, A, n_atoms]
    if atoms == 1:
        normalised = logits.squeeze(-1)
    else:
        normalised = torch.log_softmax(logits, -1).transpose(-1, -2)
    torch.testing.assert_close(normalised, full, rtol=1e-5, atol=1e-6)


# --- what the fast path evaluates ---------------------------------------------------------------


def _rows_seen(net: PerActionNet) -> tuple[list, object]:
    seen = []
    hook = net.mlp.layers[-1].register_forward_hook(lambda m, args, out: seen.append(out.shape[1]))
    return seen, hook


def test_methods_without_enhancement_1_read_the_reward_at_the_demonstrated_action_only():
    loss = build_loss("avril_batch", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                      feature_dim=FEAT, hidden=(16, 16))
    reward_rows, h1 = _rows_seen(loss.reward_network.module.members)
    q_rows, h2 = _rows_seen(loss.value_network.module.members)
    loss(mars_batch())
    h1.remove(), h2.remove()
    # reward: one action; Q at s: every action; Q(s', a'): one action (demonstrated next action)
    assert reward_rows == [1] and q_rows == [N_ACT, 1]


def test_msrd_reads_the_strategy_reward_everywhere_and_the_task_reward_at_one_action():
    loss = build_loss("msrd", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                      feature_dim=FEAT, hidden=(16, 16))
    strategy_rows, h1 = _rows_seen(loss.reward_network.module.members)
    task_rows, h2 = _rows_seen(loss.reward_network.module.task)
    loss(mars_batch())
    h1.remove(), h2.remove()
    assert strategy_rows == [N_ACT] and task_rows == [1]


# --- the soft next value ------------------------------------------------------------------------


def _soft_loss(beta: float, gamma: float = 0.9) -> AVRILLoss:
    torch.manual_seed(0)
    base = build_loss("avril_single", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                      feature_dim=FEAT, hidden=(16, 16))
    return AVRILLoss(base.reward_network, base.value_network, gamma=gamma, terminal_mask=True,
                     next_action="soft", inverse_temperature=beta)


@pytest.mark.parametrize("which", ["loss", "oracle"])
def test_soft_next_value_is_the_hand_computed_logsumexp(which):
    beta, gamma = 2.5, 0.9
    loss = _soft_loss(beta, gamma)
    batch = mars_batch()
    out = loss(batch) if which == "loss" else reference_avril(loss, batch)
    reward, q = loss.reward_network.module, loss.value_network.module
    with torch.no_grad():
        args = batch["observation"], batch["demonstrator"], batch["action_features"]
        q_s = q(*args)[0].double()
        mean, log_std = (t.double() for t in reward(*args))
        q_next = q(batch["next", "observation"], batch["demonstrator"],
                   batch["next", "action_features"])[0]
    q_next = q_next.double()
    # (1/beta) log sum_b exp(beta Q(s', b)), by hand with the max pulled out
    top = q_next.max(-1, keepdim=True).values
    v_soft = top.squeeze(-1) + torch.log(torch.exp(beta * (q_next - top)).sum(-1)) / beta
    live = (~batch["next", "terminated"].reshape(-1)).double()
    a = batch["action"].reshape(-1, 1)
    td = q_s.gather(-1, a).squeeze(-1) - gamma * live * v_soft
    m, s = mean.gather(-1, a).squeeze(-1), log_std.gather(-1, a).squeeze(-1)
    bellman = 0.5 * math.log(2 * math.pi) + s + 0.5 * ((td - m) * torch.exp(-s)) ** 2
    torch.testing.assert_close(out["loss_bellman"].double(), bellman.mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["td_mean"].double(), td.mean(), rtol=1e-5, atol=1e-6)


def test_soft_next_value_approaches_the_max_as_beta_grows():
    torch.manual_seed(0)
    q_next = torch.randn(6, N_ACT)
    top = q_next.max(-1).values
    gaps = []
    for beta in (0.5, 5.0, 50.0, 5000.0):
        gap = _soft_loss(beta)._next_value(q_next) - top
        # max <= soft value <= max + log(A) / beta
        assert bool((gap >= -1e-5).all()) and bool((gap <= math.log(N_ACT) / beta + 1e-5).all())
        gaps.append(float(gap.max()))
    assert gaps == sorted(gaps, reverse=True) and gaps[-1] < 1e-3
    # the soft value exceeds the policy-expected value (by the entropy over beta)
    loss = _soft_loss(1.0)
    expected = AVRILLoss(loss.reward_network, loss.value_network, next_action="expected")
    assert bool((loss._next_value(q_next) > expected._next_value(q_next)).all())


def test_bad_next_action_and_temperature_raise():
    base = build_loss("avril_batch", n_demonstrators=2, obs_dim=OBS, n_actions=4, hidden=(4,))
    with pytest.raises(ConfigError, match="next_action"):
        AVRILLoss(base.reward_network, base.value_network, next_action="hard")
    with pytest.raises(ConfigError, match="inverse_temperature"):
        AVRILLoss(base.reward_network, base.value_network, inverse_temperature=0.0)


# --- devices ------------------------------------------------------------------------------------


def test_build_loss_on_cpu_equals_the_default():
    torch.manual_seed(0)
    default = build_loss("droid", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                         feature_dim=FEAT, hidden=(8,))
    torch.manual_seed(0)
    cpu = build_loss("droid", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                     feature_dim=FEAT, hidden=(8,), device="cpu")
    batch = mars_batch()
    a, b = default(batch), cpu(batch)
    for k in list(a.keys()):
        assert torch.equal(a[k], b[k]), k
    assert all(p.device.type == "cpu" for p in cpu.parameters())
    with pytest.raises(ConfigError, match="device"):
        build_loss("droid", n_demonstrators=2, obs_dim=OBS, n_actions=4, hidden=(4,),
                   device="nowhere")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_fast_step_on_cuda_equals_cpu():
    torch.manual_seed(0)
    cpu = build_loss("droid", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                     feature_dim=FEAT, hidden=(16, 16))
    cuda = copy.deepcopy(cpu).to("cuda")
    batch = mars_batch()
    out_c, g_c = losses_and_grads(cpu, batch)
    out_g, g_g = losses_and_grads(cuda, batch.to("cuda"))
    for k in list(out_c.keys()):
        torch.testing.assert_close(out_g[k].cpu(), out_c[k], rtol=1e-4, atol=1e-5)
    for a, b in zip(g_g, g_c):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-4, atol=1e-5)
    reference, loss = cql_and_reference(_cql(51, True, True, features=True).to("cuda"))
    assert_same_step(reference, loss, mars_batch(reward=True).to("cuda"))


def _relabelled_demos():
    raw = raw_demos((2, 2), steps=4, obs_dim=3, n_actions=3, features=4)
    raw["next/reward"] = np.random.default_rng(0).normal(size=len(raw["action"])).astype(np.float32)
    return make_demonstrations(raw, n_actions=3)


def test_train_offline_train_cql_and_evaluation_on_cpu_equal_the_default():
    demos = _relabelled_demos()
    runs = []
    for kw in ({}, {"device": "cpu"}):
        torch.manual_seed(0)
        loss = build_loss("droid", n_demonstrators=2, obs_dim=3, n_actions=3, feature_dim=4,
                          hidden=(8,))
        history = train_offline(loss, demos,
                                training=TrainingConfig(iterations=5, batch_size=8, seed=0),
                                log_interval=1, progress=False, **kw)
        model = LearnedModel(loss, **kw)
        policy = train_cql(demos, n_actions=3, iterations=3, batch_size=8, n_atoms=5,
                           hidden=(8,), **kw)
        obs, feats = demos["observation"].numpy(), demos["action_features"].numpy()
        runs.append((history, model.q_values(obs, 0, feats), policy.q_values(obs, feats)))
    (h0, q0, p0), (h1, q1, p1) = runs
    assert h0 == h1
    np.testing.assert_array_equal(q0, q1)
    np.testing.assert_array_equal(p0, p1)
    with pytest.raises(ConfigError, match="device"):
        train_cql(demos, n_actions=3, iterations=1, device="nowhere")


# --- the whole step under torch.compile ---------------------------------------------------------


@pytest.mark.parametrize("which", ["droid", "cql"])
@pytest.mark.slow
def test_the_step_compiles_as_one_graph(which):
    """No graph break in the fast step (``fullgraph=True`` raises at the first one): no host reads
    of values, no data-dependent shapes. The eager backend keeps the test to Dynamo's tracing,
    which is where breaks are found, not code generation."""
    torch.manual_seed(0)
    if which == "cql":
        loss, batch = _cql(51, True, True, features=True), mars_batch(reward=True)
    else:
        loss = build_loss(which, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT,
                          feature_dim=FEAT, hidden=(8,))
        batch = mars_batch()

    def total(b: TensorDict) -> torch.Tensor:
        return _total(loss(b))

    torch._dynamo.reset()
    compiled = torch.compile(total, fullgraph=True, backend="eager")
    params = list(loss.parameters())
    got = compiled(batch.clone())
    g_got = torch.autograd.grad(got, params, allow_unused=True)
    want = total(batch.clone())
    g_want = torch.autograd.grad(want, params, allow_unused=True)
    torch.testing.assert_close(got, want)
    for a, b in zip(g_got, g_want):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b)
