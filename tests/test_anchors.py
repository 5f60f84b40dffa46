"""The anchors beyond the paper (docs/method.md#anchors): BCLoss and IQLearnLoss against hand
computations, IQ-Learn on a tabular MDP with known soft-optimal demonstrators, the presets, saving
and loading, and what a trained anchor answers (and refuses) through LearnedModel and the
relabelling transforms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import spearmanr
from tensordict import TensorDict

from conftest import raw_demos
from droid_rl.data import (
    LearnedRewardTransform,
    learned_reward_fn,
    make_demonstrations,
    relabel_rewards,
)
from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.evaluation import LearnedModel
from droid_rl.methods import (
    ANCHORS,
    METHODS,
    MethodConfig,
    build_loss,
    load_method,
    save_method,
)
from droid_rl.modules import PerActionNet, QHead, value_module
from droid_rl.objectives import BCLoss, IQLearnLoss
from droid_rl.training import total_loss

OBS, ACT, N_DEMO = 3, 4, 2


def _batch(seed: int = 0, b: int = 12, terminal=None) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    done = (torch.arange(b) % 3 == 2) if terminal is None else torch.full((b,), bool(terminal))
    return TensorDict({
        "observation": torch.randn(b, OBS, generator=g),
        "action": torch.randint(0, ACT, (b,), generator=g),
        "demonstrator": torch.arange(b) % N_DEMO,
        "next": {"observation": torch.randn(b, OBS, generator=g),
                 "action": torch.randint(0, ACT, (b,), generator=g),
                 "terminated": done.reshape(b, 1)},
    }, [b])


def _q_net(members: int = N_DEMO, distilled: bool = False, hidden=(6,)):
    torch.manual_seed(0)
    task = PerActionNet(1, OBS, ACT, 1, hidden=hidden) if distilled else None
    return value_module(QHead(PerActionNet(members, OBS, ACT, 1, hidden=hidden), task))


def _q(net, td: TensorDict) -> torch.Tensor:
    return net.module(td["observation"], td["demonstrator"])[0]


# --- BCLoss ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("beta", [1.0, 2.5])
def test_bc_gradient_is_the_cross_entropy_gradient(beta):
    net = _q_net()
    loss = BCLoss(net, inverse_temperature=beta)
    td = _batch()
    out = loss(td)
    assert sorted(k for k in out.keys() if k.startswith("loss_")) == ["loss_policy"]
    params = list(net.parameters())
    got = torch.autograd.grad(total_loss(out), params)
    # by hand: logits beta * Q_i(s, .), cross-entropy -(logit_a - logsumexp(logits)), batch mean
    logits = beta * _q(net, td)
    hand = (torch.logsumexp(logits, -1) - logits.gather(-1, td["action"].reshape(-1, 1)).squeeze(-1)).mean()
    want = torch.autograd.grad(hand, params)
    torch.testing.assert_close(out["loss_policy"], hand)
    for a, b in zip(got, want):
        assert b.abs().sum() > 0
        torch.testing.assert_close(a, b)


def test_bc_distilled_network_adds_the_strategy_regulariser():
    net = _q_net(distilled=True)
    loss = BCLoss(net, beta=0.3)
    td = _batch()
    out = loss(td)
    strategy = net.module(td["observation"], td["demonstrator"])[1]
    torch.testing.assert_close(out["loss_policy_distillation"], 0.3 * strategy.pow(2).mean())
    assert loss.out_keys == ["loss_policy", "loss_policy_distillation"]


# --- IQLearnLoss by hand ------------------------------------------------------------------------


@pytest.mark.parametrize("beta", [1.0, 0.5, 3.0])
def test_soft_value_is_a_hand_logsumexp(beta):
    loss = IQLearnLoss(_q_net(), inverse_temperature=beta)
    q = torch.randn(7, ACT, generator=torch.Generator().manual_seed(1)) * 3
    want = logsumexp(beta * q.numpy().astype(np.float64), axis=-1) / beta
    np.testing.assert_allclose(loss.soft_value(q).numpy(), want, rtol=1e-6, atol=1e-6)  # float32
    assert np.all(want > q.numpy().max(-1))  # above the max: it includes the policy's entropy


def test_iq_learn_terms_by_hand_and_terminal_next_states_add_no_value():
    net = _q_net()
    gamma, w = 0.9, 0.7
    loss = IQLearnLoss(net, gamma=gamma, chi2_weight=w)
    td = _batch()
    q, q_next = _q(net, td).detach(), _q(net, td["next"].set("demonstrator", td["demonstrator"])).detach()
    alive = ~td["next", "terminated"].reshape(-1)
    v, v_next = torch.logsumexp(q, -1), torch.logsumexp(q_next, -1) * alive
    r = q.gather(-1, td["action"].reshape(-1, 1)).squeeze(-1) - gamma * v_next
    out = loss(td)
    torch.testing.assert_close(loss.reward(td).detach(), r)
    torch.testing.assert_close(out["loss_expert"], -r.mean())
    torch.testing.assert_close(out["loss_value"], (v - gamma * v_next).mean())
    torch.testing.assert_close(out["loss_chi2"], w * r.pow(2).mean())
    # the identity of the offline objective: expert + value terms = the policy's NLL (beta = 1)
    torch.testing.assert_close(out["loss_expert"] + out["loss_value"], out["policy_nll"])

    # a terminal next state contributes no V(s'): its next observation does not matter
    moved = td.clone()
    moved["next", "observation"][~alive] += 100.0
    torch.testing.assert_close(loss.reward(moved), loss.reward(td))
    live_moved = td.clone()
    live_moved["next", "observation"][alive] += 1.0
    assert not torch.allclose(loss.reward(live_moved)[alive], loss.reward(td)[alive])
    terminal = _batch(terminal=True)
    torch.testing.assert_close(loss.reward(terminal).detach(),
                               _q(net, terminal).gather(-1, terminal["action"].reshape(-1, 1)).squeeze(-1).detach())
    # without the mask the same terminal next states do bootstrap
    unmasked = IQLearnLoss(net, gamma=gamma, terminal_mask=False)
    assert not torch.allclose(unmasked.reward(terminal), loss.reward(terminal))


# --- IQ-Learn on a tabular MDP with known soft-optimal demonstrators -----------------------------

S, A, TAB_GAMMA = 8, 4, 0.9


def _tabular(seed: int = 0, episodes: int = 50, horizon: int = 20):
    """One deterministic MDP (``S`` states, ``A`` actions), ``N_DEMO * 2`` demonstrators with their
    own random rewards, each soft-optimal (soft value iteration) and sampled from its softmax
    policy."""
    rng = np.random.default_rng(seed)
    n = 4
    nxt = rng.integers(0, S, (S, A))
    reward = rng.normal(size=(n, S, A))
    v = np.zeros((n, S))
    for _ in range(300):  # gamma^300 ~ 2e-14: converged
        q = reward + TAB_GAMMA * v[:, nxt]
        v = logsumexp(q, axis=2)
    pi = np.exp(q - v[..., None])
    rows = []
    for i in range(n):
        for _ in range(episodes):
            s = rng.integers(S)
            for _ in range(horizon):
                a = rng.choice(A, p=pi[i, s])
                rows.append((i, s, a, nxt[s, a]))
                s = nxt[s, a]
    return nxt, reward, pi, np.array(rows)


def test_iq_learn_recovers_the_reward_ranking_and_the_demonstrators_likelihood():
    nxt, reward, pi, rows = _tabular()
    who, obs, act, obs_next = rows.T
    n, eye = len(rows), torch.eye(S)
    td = TensorDict({"observation": eye[obs], "action": torch.as_tensor(act),
                     "demonstrator": torch.as_tensor(who),
                     "next": {"observation": eye[obs_next],
                              "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])
    torch.manual_seed(0)
    net = value_module(QHead(PerActionNet(4, S, A, 1, hidden=())))  # one-hot input: tabular Q_i
    loss = IQLearnLoss(net, gamma=TAB_GAMMA)
    opt = torch.optim.Adam(loss.parameters(), lr=0.1)
    for _ in range(300):  # full batch
        total = total_loss(loss(td))
        opt.zero_grad()
        total.backward()
        opt.step()
    rhos, gap_closed = [], []
    with torch.no_grad():
        for i in range(4):
            q = net.module(eye, torch.full((S,), i))[0].double().numpy()
            v = logsumexp(q, axis=1)
            r = q - TAB_GAMMA * v[nxt]  # Q(s, a) - gamma V(s') at every action (known dynamics)
            mine = who == i
            rhos += [spearmanr(r[s], reward[i, s])[0] for s in np.unique(obs[mine])]
            learned = np.mean(q[obs[mine], act[mine]] - v[obs[mine]])
            own = np.mean(np.log(pi[i, obs[mine], act[mine]]))
            gap_closed.append((learned + np.log(A)) / (own + np.log(A)))
    # A random ranking of 4 actions has a per-state Spearman of mean 0 and variance 1/3, so the
    # mean over these 32 (demonstrator, state) pairs has s.d. 0.10: 0.5 is 5 s.d. above chance
    # (the learned reward is identified up to shaping only, so a perfect 1 is not expected).
    assert np.mean(rhos) > 0.5, rhos
    # The chi-squared term trades likelihood for small implied rewards, so IQ-Learn is not the
    # maximum-likelihood policy: each demonstrator's learned policy must close at least 80 % of the
    # gap between the uniform policy's log-likelihood and the demonstrator's own (dropping the
    # value term leaves it below 50 %).
    assert min(gap_closed) > 0.8, gap_closed


# --- the presets, configs, files ----------------------------------------------------------------


@pytest.mark.parametrize("name, loss_type, members", [
    ("bc", BCLoss, N_DEMO), ("bc_pooled", BCLoss, 1), ("iq_learn", IQLearnLoss, N_DEMO)])
def test_anchor_presets_build_a_q_ensemble_only(name, loss_type, members):
    assert name in ANCHORS and METHODS[name].objective == name.removesuffix("_pooled")
    loss = build_loss(name, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT, hidden=(6,))
    assert type(loss) is loss_type and not hasattr(loss, "reward_network")
    head = loss.value_network.module
    assert head.members.n_members == members and head.task is None
    assert loss.inverse_temperature == 1.0
    if loss_type is IQLearnLoss:
        assert (loss.gamma, loss.terminal_mask, loss.chi2_weight) == (0.99, True, 0.5)
    out = loss(_batch())
    assert sorted(k for k in out.keys() if k.startswith("loss_")) == sorted(loss.out_keys)


@pytest.mark.parametrize("name", ANCHORS)
def test_anchor_save_load_round_trip(tmp_path, name):
    torch.manual_seed(3)
    variant = dataclasses.replace(METHODS[name], hidden=(5,), inverse_temperature=2.0,
                                  **({"gamma": 0.9, "chi2_weight": 0.25} if name == "iq_learn" else {}))
    loss = variant.create(n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT)
    with torch.no_grad():
        for p in loss.parameters():
            p.add_(torch.randn_like(p))
    loaded = load_method(save_method(tmp_path / "m.pt", loss))
    assert type(loaded) is type(loss) and loaded.method == variant
    td = _batch()
    out, back = loss(td), loaded(td)
    for k in out.keys():
        assert torch.equal(out[k], back[k]), k


def test_configs_refuse_switches_the_anchors_do_not_have():
    for kwargs, field in ((dict(objective="bc", reward_distillation=True), "reward_distillation"),
                          (dict(objective="bc", gamma=0.9), "gamma"),
                          (dict(objective="iq_learn", kl_all_actions=True), "kl_all_actions"),
                          (dict(objective="iq_learn", next_action="expected"), "next_action"),
                          (dict(objective="avril", chi2_weight=1.0), "chi2_weight"),
                          (dict(objective="gail"), "objective")):
        with pytest.raises(ConfigError, match=field):
            MethodConfig("x", **kwargs)
    # a config written before the objective existed is an AVRIL-type method
    old = {k: v for k, v in METHODS["msrd"].to_dict().items() if k not in ("objective", "chi2_weight")}
    assert MethodConfig.from_dict(old) == METHODS["msrd"]


# --- what a trained anchor answers --------------------------------------------------------------


def _demos(features: bool = False):
    raw = raw_demos((3, 3), steps=5, obs_dim=OBS, n_actions=ACT, seed=2)
    if features:
        g = np.random.default_rng(0)
        raw["action_features"] = g.normal(size=(len(raw["action"]), ACT, 2)).astype(np.float32)
        raw["next/action_features"] = g.normal(size=(len(raw["action"]), ACT, 2)).astype(np.float32)
    return make_demonstrations(raw, n_actions=ACT)


def test_bc_model_has_a_policy_and_no_reward():
    model = LearnedModel(build_loss("bc", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=ACT))
    obs = np.zeros((2, OBS), np.float32)
    lp = model.log_probs(obs, 1)
    np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0, rtol=1e-6)
    assert model.act(obs, 1).shape == (2,)
    assert not model.has_reward and not model.has_task_reward
    for call in (lambda: model.reward(obs, 0), lambda: model.task_reward(obs),
                 lambda: learned_reward_fn(model, 0), lambda: LearnedRewardTransform(model, 0),
                 lambda: model.transition_reward(obs, [0, 0], obs, [False, False], 0)):
        with pytest.raises(DroidInputError, match="bc has no reward"):
            call()


@pytest.mark.parametrize("features", [False, True])
def test_iq_learn_reward_reaches_transitions_and_not_states(features):
    demos = _demos(features)
    torch.manual_seed(0)
    loss = METHODS["iq_learn"].create(demos, n_actions=None if features else ACT)
    model = LearnedModel(loss)
    feats = demos.get("action_features", None)
    with pytest.raises(DroidInputError, match="next state"):
        model.reward(demos["observation"], 0, feats)
    with pytest.raises(DroidInputError, match="next state"):
        learned_reward_fn(model, 0)
    with pytest.raises(DroidInputError, match="sample"):
        LearnedRewardTransform(model, 0, sample=True)
    relabelled = relabel_rewards(demos, LearnedRewardTransform(model, "own"))[("next", "reward")]
    direct = model.transition_reward(
        demos["observation"], demos["action"], demos["next", "observation"],
        demos["next", "terminated"].reshape(-1), demos["demonstrator"], feats,
        demos.get(("next", "action_features"), None))
    with torch.no_grad():
        want = loss.reward(demos)
    np.testing.assert_allclose(relabelled.squeeze(-1).numpy(), direct, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(direct, want.numpy(), rtol=1e-6, atol=1e-6)
    # a terminal transition's reward is Q(s, a) alone
    done = demos["next", "terminated"].reshape(-1)
    q = model.q_values(demos["observation"], demos["demonstrator"], feats)
    q_a = np.take_along_axis(q, demos["action"].numpy()[:, None], 1)[:, 0]
    np.testing.assert_allclose(direct[done.numpy()], q_a[done.numpy()], rtol=1e-6)


def test_iq_learn_reward_inside_an_env():
    from torchrl.envs import GymEnv, TransformedEnv

    import envs  # noqa: F401

    torch.manual_seed(0)
    model = LearnedModel(build_loss("iq_learn", n_demonstrators=4, obs_dim=4, n_actions=2))
    env = TransformedEnv(GymEnv("droid/HeteroCartPole-v0"), LearnedRewardTransform(model, 1))
    torch.manual_seed(1)
    roll = env.rollout(4)
    action = roll["action"].argmax(-1)
    want = model.transition_reward(roll["observation"], action, roll["next", "observation"],
                                   roll["next", "terminated"].reshape(-1), 1)
    np.testing.assert_allclose(roll["next", "reward"].reshape(-1).numpy(), want, rtol=1e-6)


# --- the recipes behind droid-rl train ----------------------------------------------------------


def test_cartpole_recipe_trains_the_anchors(tmp_path):
    from test_recipes import load_recipe

    results = load_recipe("cartpole").main([
        "--out", str(tmp_path), "--max-steps", "20", "--iterations", "3", "--cql-iterations", "2",
        "--methods", "bc", "iq_learn", "--logger", "none", "--no-progress"])
    bc, iq = results["methods"]["bc"], results["methods"]["iq_learn"]
    assert bc["reward_recovery"] is None and "downstream" not in bc  # no reward
    assert iq["reward_recovery"] is None and set(iq["downstream"]) == {0, 1, 2, 3}
    assert -1e9 < bc["heldout"]["summary"]["log_likelihood"] < 0
    assert "| bc | n/a (no reward posterior)" in (tmp_path / "report.md").read_text()
    assert type(load_method(tmp_path / "iq_learn.pt")) is IQLearnLoss


def test_droid_rl_train_data_trains_an_anchor(tmp_path):
    from droid_rl.cli import build_parser
    from droid_rl.data import save_demonstrations

    folder = save_demonstrations(_demos(), tmp_path / "demos", n_actions=ACT)
    args = build_parser().parse_args(["train", "--data", str(folder), "--method", "iq_learn",
                                      "--iterations", "2", "--out", str(tmp_path / "m.pt"), "--quiet"])
    assert args.func(args) == 0
    loaded = load_method(tmp_path / "m.pt")
    assert type(loaded) is IQLearnLoss and loaded.method == METHODS["iq_learn"]


def test_explaining_a_reward_the_method_does_not_have_is_refused():
    from droid_rl.explain._common import as_model, resolve_part

    torch.manual_seed(0)
    model = as_model(build_loss("bc", n_demonstrators=2, obs_dim=9, n_actions=4096, feature_dim=13,
                                hidden=(4,)))
    with pytest.raises(DroidInputError, match="source"):
        resolve_part(model, 0, "auto", "reward")
    assert resolve_part(model, 0, "auto", "policy") == "total"  # its policy can be explained


def test_iq_learn_skipping_terminal_rows_equals_masking_them(monkeypatch):
    """Where reading the mask is not free (an accelerator, torch.compile) every next state runs
    and the mask multiplies the terminal ones by 0: the same rewards and losses."""
    loss = IQLearnLoss(_q_net(), gamma=0.9)
    td = _batch()
    skipped = loss(td)
    monkeypatch.setattr("droid_rl.objectives.iq_learn.host_checks", lambda tensor: False)
    masked = loss(td)
    for k in skipped.keys():
        torch.testing.assert_close(masked[k], skipped[k])
