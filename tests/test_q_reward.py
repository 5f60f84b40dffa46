"""The Q-implied reward r_Q = Q(s, a) - gamma (1 - d) V(s') (docs/method.md, "The Q-implied
reward r_Q"; a terminal next state has the value 0 for every method, whatever the terminal mask it
trained with): the losses' ``q_reward``, ``LearnedModel.transition_reward(source=...)``,
``next_values`` / ``discount`` / ``terminal_mask``, ``q_reward_every_action``, and the relabelling
that writes it (``learned_reward_fn`` / ``LearnedRewardTransform`` with ``source=``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from droid_rl.errors import DroidInputError
from droid_rl.evaluation import LearnedModel
from droid_rl.evaluation import model as model_module
from droid_rl.methods import build_loss, get_method

# (method, gamma, the terminal mask it trains with, next value) of the methods these tests cover
SETTINGS = {
    "droid": (0.99, True, "expected"),
    "avril_single": (1.0, False, "expected"),  # "demonstrated": read as the policy's expectation
    "iq_learn": (0.99, True, "soft"),
}


@pytest.fixture(scope="module")
def cartpole():
    """Tiny CartPole demonstrations (4 demonstrators, 80 transitions), every 7th next state marked
    terminal: the experts balance for the 20 steps, and the mask needs terminal rows."""
    from droid_rl.data import make_demonstrations
    from envs.cartpole import generate_demonstrations

    raw = generate_demonstrations(n_train=4, n_heldout=4, seed=0, max_steps=20)["train"]
    td = make_demonstrations(raw, n_actions=2)
    done = torch.zeros(len(td), 1, dtype=torch.bool)
    done[::7] = True
    td.set(("next", "terminated"), done)
    return td


def _model(method: str, data) -> LearnedModel:
    torch.manual_seed(0)
    return LearnedModel(get_method(method).create(data, n_actions=2))


def _arrays(td):
    return (td["observation"].numpy(), td["action"].numpy(), td["next", "observation"].numpy(),
            td["next", "terminated"].reshape(-1).numpy(), td["demonstrator"].numpy())


def _by_hand(model: LearnedModel, td, how: str, gamma: float) -> np.ndarray:
    """Q(s, a) - gamma (1 - d) V(s') from model.q_values, in float64, for every method."""
    obs, act, nxt, done, who = _arrays(td)
    q = model.q_values(obs, who).astype(np.float64)
    qn = model.q_values(nxt, who).astype(np.float64)
    beta = model.inverse_temperature
    if how == "soft":
        v = np.log(np.exp(beta * qn).sum(-1)) / beta
    else:
        pi = np.exp(beta * qn) / np.exp(beta * qn).sum(-1, keepdims=True)
        v = (pi * qn).sum(-1)
    alive = 1.0 - done.astype(np.float64)
    return q[np.arange(len(act)), act] - gamma * alive * v, q, qn, v


@pytest.mark.parametrize("method", list(SETTINGS))
def test_q_reward_is_q_minus_the_discounted_next_value_by_hand(method, cartpole):
    gamma, mask, how = SETTINGS[method]
    model = _model(method, cartpole)
    assert model.has_q_reward and model.has_transition_reward
    assert model.discount == pytest.approx(gamma) and model.terminal_mask is mask
    want, q, qn, v = _by_hand(model, cartpole, how, gamma)
    got = model.transition_reward(*_arrays(cartpole), source="q")
    assert got.shape == (len(cartpole),) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        np.testing.assert_allclose(model.loss.q_reward(cartpole).numpy(), got, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(model.next_values(qn), v, rtol=1e-5, atol=1e-5)
    # the next value is not trivial: r_Q is not Q(s, a) where the next state counts
    _, act, _, done, _ = _arrays(cartpole)
    q_a = q[np.arange(len(act)), act]
    assert done.any() and (~done).any()
    assert np.abs(got - q_a)[~done].min() > 1e-4
    # a terminal next state gives no value, with or without the training mask: r_Q = Q(s, a) there
    np.testing.assert_allclose(got[done], q_a[done], rtol=1e-6, atol=1e-6)
    if not mask:  # AVRIL Single trains without the mask; its r_Q still stops at a terminal s'
        bootstrapped = q_a - gamma * v  # the old reading, Q - V(s') at the terminal rows too
        assert np.abs(got - bootstrapped)[done].min() > 1e-4
        np.testing.assert_allclose(got[~done], bootstrapped[~done], rtol=1e-5, atol=1e-5)


def test_the_demonstrated_reading_gives_the_policy_expectation_not_the_recorded_next_action(cartpole):
    model = _model("avril_single", cartpole)
    assert model.loss.next_action == "demonstrated"
    obs, act, nxt, done, who = _arrays(cartpole)
    qn = model.q_values(nxt, who)
    q_a = model.q_values(obs, who)[np.arange(len(act)), act]
    recorded = q_a - qn[np.arange(len(act)), cartpole["next", "action"].numpy()]
    got = model.transition_reward(obs, act, nxt, done, who, source="q")
    assert np.abs(got - recorded).max() > 1e-3
    # nor does it read the next action at all
    td = cartpole.clone()
    td.set(("next", "action"), 1 - td["next", "action"])
    with torch.no_grad():
        torch.testing.assert_close(model.loss.q_reward(td), model.loss.q_reward(cartpole))


def test_every_next_state_terminal_gives_q_at_the_action(cartpole):
    model = _model("droid", cartpole)
    obs, act, nxt, _, who = _arrays(cartpole)
    got = model.transition_reward(obs, act, nxt, np.ones(len(act), bool), who, source="q")
    np.testing.assert_allclose(got, model.q_values(obs, who)[np.arange(len(act)), act], rtol=1e-6)


@pytest.mark.parametrize("method", ["droid", "avril_single"])
def test_posterior_source_is_the_posterior_mean_at_the_action_and_the_default(method, cartpole):
    model = _model(method, cartpole)
    obs, act, nxt, done, who = _arrays(cartpole)
    mean = model.reward(obs, who)[0][np.arange(len(act)), act]
    posterior = model.transition_reward(obs, act, nxt, done, who, source="posterior")
    np.testing.assert_array_equal(posterior, mean)
    np.testing.assert_array_equal(model.transition_reward(obs, act, nxt, done, who), mean)
    assert model.reward_source() == "posterior"
    # the two rewards are different readings
    assert np.abs(model.transition_reward(obs, act, nxt, done, who, source="q") - mean).max() > 1e-3


def test_iq_learn_default_is_its_reward_and_it_has_no_posterior(cartpole):
    model = _model("iq_learn", cartpole)
    assert not model.has_reward and model.reward_source() == "q"
    with torch.no_grad():
        want = model.loss.reward(cartpole).numpy()
    np.testing.assert_array_equal(model.transition_reward(*_arrays(cartpole)), want)
    np.testing.assert_array_equal(model.transition_reward(*_arrays(cartpole), source="q"), want)
    with pytest.raises(DroidInputError, match="source: iq_learn has no reward posterior"):
        model.transition_reward(*_arrays(cartpole), source="posterior")


def test_behavioural_cloning_has_no_q_reward(cartpole):
    model = _model("bc", cartpole)
    assert not model.has_q_reward and not model.has_transition_reward
    for source in (None, "posterior"):
        with pytest.raises(DroidInputError, match="bc has no reward"):
            model.transition_reward(*_arrays(cartpole), source=source)
    with pytest.raises(DroidInputError, match="bc has no Bellman identity"):
        model.transition_reward(*_arrays(cartpole), source="q")
    obs = cartpole["observation"].numpy()[:3]
    for call in (lambda: model.next_values(np.zeros((3, 2))), lambda: model.discount,
                 lambda: model.terminal_mask,
                 lambda: model.q_reward_every_action(obs, 0, np.zeros((3, 2, 4)), np.zeros((3, 2), bool))):
        with pytest.raises(DroidInputError, match="Bellman identity"):
            call()


@pytest.mark.parametrize("source", ["Q", 1, "head", True])
def test_a_bad_source_is_refused_naming_it(source, cartpole):
    model = _model("droid", cartpole)
    with pytest.raises(DroidInputError, match=r"source: expected 'posterior', 'q' or None"):
        model.transition_reward(*_arrays(cartpole), source=source)


def test_next_values_checks_the_action_width(cartpole):
    model = _model("droid", cartpole)
    with pytest.raises(DroidInputError, match=r"q_next: expected shape \[\.\.\., 2\]"):
        model.next_values(np.zeros((3, 5)))
    assert model.next_values(np.zeros((2, 3, 2))).shape == (2, 3)


def test_the_loss_names_a_missing_key():
    from conftest import raw_demos
    from droid_rl.data import make_demonstrations

    td = make_demonstrations(raw_demos((2, 2), steps=4, obs_dim=3, n_actions=3), n_actions=3)
    loss = build_loss("droid", n_demonstrators=2, obs_dim=3, n_actions=3)
    with pytest.raises(DroidInputError, match="next/terminated: missing"):
        loss.q_reward(td.exclude(("next", "terminated")))
    # read by every method's r_Q, also by one that trains without the terminal mask
    single = build_loss("avril_single", n_demonstrators=2, obs_dim=3, n_actions=3)
    assert not single.terminal_mask
    with pytest.raises(DroidInputError, match="next/terminated: missing; the Q-implied reward"):
        single.q_reward(td.exclude(("next", "terminated")))
    with pytest.raises(DroidInputError, match="next/observation: missing"):
        loss.q_reward(td.exclude(("next", "observation")))


# --- every action at once (Mars: the next state of each waypoint is known) -----------------------

B, A, D, F = 5, 4, 3, 2


def _every_action_inputs(seed: int = 0):
    g = np.random.default_rng(seed)
    obs = g.normal(size=(B, D)).astype(np.float32)
    nxt = g.normal(size=(B, A, D)).astype(np.float32)
    done = g.random((B, A)) < 0.3
    done[0, 0], done[0, 1] = True, False
    feats = g.normal(size=(B, A, F)).astype(np.float32)
    next_feats = g.normal(size=(B, A, A, F)).astype(np.float32)
    who = np.array([0, 1, 0, 1, 1])
    return obs, who, nxt, done, feats, next_feats


@pytest.mark.parametrize("method, features", [("droid", True), ("avril_single", True),
                                              ("iq_learn", True), ("msrd", False)])
@pytest.mark.parametrize("chunk", [1 << 16, 3])
def test_q_reward_every_action_agrees_with_transition_reward(method, features, chunk, monkeypatch):
    monkeypatch.setattr(model_module, "_PAIRS_PER_CHUNK", chunk)  # 3 pairs: one next state a chunk
    torch.manual_seed(0)
    model = LearnedModel(build_loss(method, n_demonstrators=2, obs_dim=D, n_actions=A,
                                    feature_dim=F if features else None))
    obs, who, nxt, done, feats, next_feats = _every_action_inputs()
    if not features:
        feats = next_feats = None
    every = model.q_reward_every_action(obs, who, nxt, done, feats, next_feats)
    assert every.shape == (B, A)
    for a in range(A):
        one = model.transition_reward(obs, np.full(B, a), nxt[:, a], done[:, a], who,
                                      None if feats is None else feats,
                                      None if next_feats is None else next_feats[:, a], source="q")
        np.testing.assert_allclose(every[:, a], one, rtol=1e-5, atol=1e-6)
    q = model.q_values(obs, who, feats)
    np.testing.assert_allclose(every[done], q[done], rtol=1e-6)  # with or without the mask
    assert np.abs(every - q)[~done].min() > 1e-5


def test_q_reward_every_action_checks_shapes():
    torch.manual_seed(0)
    model = LearnedModel(build_loss("droid", n_demonstrators=2, obs_dim=D, n_actions=A, feature_dim=F))
    obs, who, nxt, done, feats, next_feats = _every_action_inputs()
    cases = {
        "next_observation": (obs, who, nxt[:, :2], done, feats, next_feats),
        "next_terminated": (obs, who, nxt, done[:, :2], feats, next_feats),
        "action_features": (obs, who, nxt, done, None, next_feats),
        "next_action_features": (obs, who, nxt, done, feats, next_feats[:, 0]),
    }
    for field, args in cases.items():
        with pytest.raises(DroidInputError, match=f"^{field}: expected shape"):
            model.q_reward_every_action(*args)


# --- relabelling with r_Q: learned_reward_fn / LearnedRewardTransform (source=) ------------------


def _posterior_at_action(model: LearnedModel, td) -> torch.Tensor:
    """Today's relabelling of an AVRIL-type method, written out: the reward head's posterior mean
    of each transition's own demonstrator at its action, ``[T, 1]``."""
    with torch.no_grad():
        mean = model.reward_head(td["observation"], td["demonstrator"])[0]
    return mean.gather(-1, td["action"].reshape(-1, 1))


def test_the_default_relabelling_is_unchanged(cartpole):
    from droid_rl.data import LearnedRewardTransform, learned_reward_fn, relabel_rewards

    model = _model("droid", cartpole)
    want = _posterior_at_action(model, cartpole)
    for reward in (learned_reward_fn(model), learned_reward_fn(model, source="posterior"),
                   LearnedRewardTransform(model, "own"),
                   LearnedRewardTransform(model, "own", source="posterior")):
        assert torch.equal(relabel_rewards(cartpole, reward)["next", "reward"], want)
    iq = _model("iq_learn", cartpole)
    with torch.no_grad():
        want = iq.loss.reward(cartpole).reshape(-1, 1)
    for reward in (LearnedRewardTransform(iq, "own"), LearnedRewardTransform(iq, "own", source="q")):
        assert torch.equal(relabel_rewards(cartpole, reward)["next", "reward"], want)


@pytest.mark.parametrize("method", ["droid", "avril_single", "iq_learn"])
def test_the_transform_writes_r_q_into_a_replay_buffer(method, cartpole):
    from droid_rl.data import LearnedRewardTransform, make_replay_buffer

    model = _model(method, cartpole)
    buffer = make_replay_buffer(cartpole, batch_size=24, seed=0)
    buffer.append_transform(LearnedRewardTransform(model, "own", source="q"))
    batch = buffer.sample()
    want = model.transition_reward(*_arrays(batch), source="q")
    np.testing.assert_allclose(batch["next", "reward"][:, 0].numpy(), want, rtol=1e-6, atol=1e-6)
    if model.has_reward:  # and it is not the posterior
        posterior = model.transition_reward(*_arrays(batch), source="posterior")
        assert np.abs(batch["next", "reward"][:, 0].numpy() - posterior).max() > 1e-3


def test_the_transform_writes_r_q_inside_a_transformed_env(cartpole):
    from torchrl.envs import GymEnv, TransformedEnv

    import envs  # noqa: F401  (registers droid/HeteroCartPole-v0)
    from droid_rl.data import LearnedRewardTransform

    model = _model("droid", cartpole)
    env = TransformedEnv(GymEnv("droid/HeteroCartPole-v0"), LearnedRewardTransform(model, 1, source="q"))
    torch.manual_seed(1)
    roll = env.rollout(6)
    action = roll["action"].argmax(-1).numpy()
    args = (roll["observation"].numpy(), action, roll["next", "observation"].numpy(),
            roll["next", "terminated"].reshape(-1).numpy(), 1)
    got = roll["next", "reward"].reshape(-1).numpy()
    np.testing.assert_allclose(got, model.transition_reward(*args, source="q"), rtol=1e-6, atol=1e-6)
    assert np.abs(got - model.transition_reward(*args)).max() > 1e-3  # not the posterior


def test_the_task_q_reward_reads_v_from_the_task_q(cartpole):
    from droid_rl.data import LearnedRewardTransform, relabel_rewards

    model = _model("droid", cartpole)
    assert model.has_task_policy
    got = relabel_rewards(cartpole, LearnedRewardTransform(model, "task", source="q"))["next", "reward"]
    obs, act, nxt, done, _ = _arrays(cartpole)
    q, qn = model.task_q_values(obs).astype(np.float64), model.task_q_values(nxt).astype(np.float64)
    pi = np.exp(qn) / np.exp(qn).sum(-1, keepdims=True)  # beta = 1
    want = q[np.arange(len(act)), act] - 0.99 * (1.0 - done) * (pi * qn).sum(-1)
    np.testing.assert_allclose(got[:, 0].numpy(), want, rtol=1e-5, atol=1e-5)
    # it is not a demonstrator's r_Q
    own = model.transition_reward(obs, act, nxt, done, 0, source="q")
    assert np.abs(got[:, 0].numpy() - own).max() > 1e-4


def test_relabelling_refuses_what_r_q_cannot_do(cartpole):
    from droid_rl.data import LearnedRewardTransform, learned_reward_fn

    droid, single = _model("droid", cartpole), _model("avril_single", cartpole)
    with pytest.raises(DroidInputError, match="source: 'q'.*LearnedRewardTransform"):
        learned_reward_fn(droid, 0, source="q")
    with pytest.raises(DroidInputError, match="source: 'q'.*LearnedRewardTransform"):
        learned_reward_fn(_model("iq_learn", cartpole), 0, source="q")
    with pytest.raises(DroidInputError, match="sample: the Q-implied reward"):
        LearnedRewardTransform(droid, 0, source="q", sample=True)
    with pytest.raises(DroidInputError, match="demonstrator: 'task' with source='q' needs a method "
                                              "with policy distillation"):
        LearnedRewardTransform(single, "task", source="q")
    with pytest.raises(DroidInputError, match="source: iq_learn has no reward posterior"):
        LearnedRewardTransform(_model("iq_learn", cartpole), 0, source="posterior")
    for source in ("Q", 1, "head"):
        with pytest.raises(DroidInputError, match="source: expected 'posterior', 'q' or None"):
            LearnedRewardTransform(droid, 0, source=source)
        with pytest.raises(DroidInputError, match="source: expected 'posterior', 'q' or None"):
            learned_reward_fn(droid, 0, source=source)
    bc = _model("bc", cartpole)
    for source in (None, "posterior", "q"):
        with pytest.raises(DroidInputError, match="bc has no reward"):
            LearnedRewardTransform(bc, 0, source=source)
        with pytest.raises(DroidInputError, match="bc has no reward"):
            learned_reward_fn(bc, 0, source=source)
    with pytest.raises(DroidInputError, match="next/observation, next/terminated"):
        LearnedRewardTransform(droid, 0, source="q")(cartpole.exclude("next"))


@pytest.mark.parametrize("method, same", [("droid", True), ("avril_single", False)])
def test_r_q_is_the_target_the_posterior_mean_is_fitted_to(method, same, cartpole):
    """With the expected reading, the Bellman term's td (its diagnostic td_mean) is r_Q itself;
    with the demonstrated reading it is Q(s, a) - Q(s', a'), which r_Q replaces by its expectation."""
    model = _model(method, cartpole)
    with torch.no_grad():
        td = model.loss.terms(cartpole)["td_mean"]
        r_q = model.loss.q_reward(cartpole)
    assert torch.allclose(td, r_q, atol=1e-6) is same


def test_an_iq_learn_without_the_terminal_mask_still_gives_a_terminal_step_the_value_0(cartpole):
    """A custom IQ-Learn trained without the mask bootstraps from terminal states in its training
    reward, but its Q-implied reward, as every method's, gives them the value 0: r_Q = Q(s, a)
    there, and its own reward elsewhere."""
    import dataclasses

    config = dataclasses.replace(get_method("iq_learn"), terminal_mask=False)
    torch.manual_seed(0)
    loss = config.create(cartpole, n_actions=2)
    td = cartpole[:64]
    done = td[("next", "terminated")].reshape(-1)
    assert done.any() and (~done).any()
    with torch.no_grad():
        r_q, own = loss.q_reward(td), loss.reward(td)
        q = loss.value_network(td.clone(False))["action_value"].gather(-1, td["action"].reshape(-1, 1))
    assert torch.allclose(r_q[done], q.squeeze(-1)[done], atol=1e-6)
    assert not torch.allclose(own[done], r_q[done])
    assert torch.equal(r_q[~done], own[~done])
