"""A new demonstrator joins a trained model (docs/method.md#a-new-demonstrator-joins).

:func:`add_demonstrator` (``LearnedModel.add_demonstrator``) gives a trained model one more member,
demonstrator ``N`` (``N`` the number of demonstrators it was built for), trained on the new
demonstrator's episodes alone with the method's own loss, regularisers and enhancements; the
model it starts from is not changed. What is trained depends on the method:

- **a part shared by everyone** (a task reward: reward distillation, MSRD / DROID / ablations 1,
  2, 3, 5; a task Q: policy distillation, DROID / ablations 1, 2, 3, 6): frozen, with every old
  member. The new member is the strategy part on top of it, so a newcomer inherits what the
  others share and learns only its own deviation.
- **a network without a task part** (the Q of MSRD and ablation 5, AVRIL Single, ablation 4, BC,
  IQ-Learn, the reward of ablation 6): the new member is a whole network of its own, trained
  from scratch on the new data, the old members frozen. For AVRIL Single, BC and IQ-Learn that is all there is: the honest
  baseline, nothing learned from the other demonstrators carries over.
- **a pooled model** (AVRIL Batch, BC Pooled; ``per_demonstrator=False``): there is one model for
  everyone, so it is fine-tuned (every weight) on the new data. It still answers the same for
  every demonstrator id, ``N`` included, so afterwards it answers the same for the old ones too:
  what they had in common moves towards the newcomer.

**The new member's initial weights** are a fresh draw of the initialiser every member was born
with (:class:`~droid_rl.modules.EnsembleLinear`'s ``nn.Linear``-like uniform), member ``N`` of the
``N + 1``-member networks :meth:`~droid_rl.methods.MethodConfig.create` builds under
``torch.manual_seed(seed)`` (the global RNG is left as it was). Not a copy of the old members'
mean: members are trained from independent initialisations, so their hidden units are permuted
against each other and the mean of their weights is an arbitrary network, not an average style.
With a fresh draw the new member starts as every old one did, and with a task part its starting
policy is the task policy plus a small random strategy.

**Freezing.** The members of a network are one stacked parameter (``[E, in, out]``,
docs/method.md#networks), so member ``N`` cannot be frozen apart from members ``0..N-1`` by
``requires_grad``. The task parts get ``requires_grad=False`` and are left out of the optimiser;
the members' stacked parameters get a gradient hook that zeroes rows ``0..N-1``, so Adam's moments
of those rows stay 0 and its update there is exactly 0. Every frozen tensor is then checked bitwise
against the model it started from, and the input standardisation is the original training data's
(copied, never recomputed from the new data). The returned loss has ``requires_grad`` on everywhere
again, an ordinary loss of ``N + 1`` demonstrators: it saves with :func:`~droid_rl.methods.save_method`,
loads with :func:`~droid_rl.methods.load_method` and can be adapted again.

:func:`closest_demonstrator` ranks the known members by how likely their policies make the new
demonstrations' actions: whose style is the newcomer's closest to.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from droid_rl.data import make_demonstrations
from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.methods import MethodConfig, _build, _check_unchanged
from droid_rl.modules import PerActionNet, QHead, RewardHead
from droid_rl.training import TrainingConfig, train_offline
from droid_rl.validation import (
    check_int,
    check_number,
    check_positive_int,
    move_to_device,
)

if TYPE_CHECKING:
    from droid_rl.evaluation.model import LearnedModel

__all__ = [
    "ADAPT_BATCH_SIZE",
    "ADAPT_ITERATIONS",
    "ADAPT_LR",
    "adapt_loss",
    "add_demonstrator",
    "check_adaptable",
    "closest_demonstrator",
    "describe_adaptation",
    "new_demonstrator_data",
    "with_new_member",
]

#: The adaptation budget's defaults: steps, Adam's learning rate, and the largest batch (the
#: batch is ``min(ADAPT_BATCH_SIZE, transitions)`` unless given). A newcomer brings a few
#: episodes, not the whole training set: fewer steps than Table 1's 1000, at the learning rate the
#: docs' small runs use.
ADAPT_ITERATIONS = 300
ADAPT_LR = 1e-3
ADAPT_BATCH_SIZE = 256

# the loss attributes holding the two heads (the anchors have no reward network)
_HEADS = ("reward_network", "value_network")
# closest_demonstrator evaluates Q at most this many (state, action) pairs at a time
_PAIRS_PER_CHUNK = 1 << 16


def _heads(loss: LossModule) -> list[tuple[str, Any]]:
    """``(attribute, head)`` for each network the loss has."""
    out = []
    for attr in _HEADS:
        net = getattr(loss, attr, None)
        if net is not None:
            out.append((attr, getattr(net, "module", None)))
    return out


def check_adaptable(loss: LossModule) -> MethodConfig:
    """The loss's config, if a new demonstrator can join it; every preset and every
    :class:`~droid_rl.methods.MethodConfig` variant can.

    Raises:
        ConfigError: ``model: ...`` for a loss not built by :meth:`MethodConfig.create` /
            :func:`~droid_rl.methods.build_loss` (or a loaded file of one): without its config
            there is no way to rebuild its networks with one more member; a loss whose switches
            were changed after it was built; networks that are not the method's own
            (:class:`~droid_rl.modules.RewardHead` / :class:`~droid_rl.modules.QHead` of
            :class:`~droid_rl.modules.PerActionNet` parts).
    """
    name = type(loss).__name__
    cfg, built = getattr(loss, "method", None), getattr(loss, "build_config", None)
    if not isinstance(cfg, MethodConfig) or not isinstance(built, dict) or not isinstance(
            built.get("build"), dict):
        raise ConfigError(
            f"model: a {name} not built by MethodConfig.create / build_loss cannot be adapted: "
            "without its method config there is no way to rebuild its networks with one more "
            "member (every preset and MethodConfig variant can be adapted; build the model with "
            "build_loss or load it with load_method)")
    try:
        _check_unchanged(loss)
    except ConfigError as err:
        raise ConfigError(f"model: cannot be adapted: {err}") from err
    members = built["build"].get("n_demonstrators") if cfg.per_demonstrator else 1
    for attr, head in _heads(loss):
        kind = QHead if attr == "value_network" else RewardHead
        parts = [getattr(head, "members", None), getattr(head, "task", None)]
        if not isinstance(head, kind) or not isinstance(parts[0], PerActionNet) or not (
                parts[1] is None or isinstance(parts[1], PerActionNet)):
            raise ConfigError(f"model: {attr} is not the method's own {kind.__name__} of "
                              "PerActionNet parts; only those can be given a new member")
        if parts[0].n_members != members:
            raise ConfigError(f"model: {attr} has {parts[0].n_members} members, but the loss was "
                              f"built for {members}")
    return cfg


def describe_adaptation(cfg: MethodConfig) -> str:
    """What :func:`adapt_loss` trains for this method, in words (the CLI prints it)."""
    if not cfg.per_demonstrator:
        return (f"{cfg.name} is one pooled model: every weight is fine-tuned on the new data, and "
                "it answers the same for every demonstrator id")
    parts = []
    if cfg.objective == "avril":
        parts.append("a new strategy member of the reward (the task reward frozen)"
                     if cfg.reward_distillation else "a new reward member from scratch")
    parts.append("a new strategy member of Q (the task Q frozen)" if cfg.policy_distillation
                 else "a new Q member from scratch")
    return f"{cfg.name}: {' and '.join(parts)}; every old member frozen"


def _member_names(loss: LossModule) -> list[str]:
    """State-dict names of the parameters stacked over members (leading dimension ``E``)."""
    return [f"{attr}.module.members.{n}" for attr, head in _heads(loss)
            for n, _ in head.members.named_parameters()]


def _n_demonstrators(loss: LossModule) -> int:
    return int(loss.build_config["build"]["n_demonstrators"])


def _device(loss: LossModule) -> torch.device:
    return next(loss.parameters()).device


def with_new_member(loss: LossModule, *, seed: int = 0) -> LossModule:
    """``loss`` rebuilt for one more demonstrator, untrained: the starting point of
    :func:`adapt_loss`.

    A new loss of the same config built for ``N + 1`` demonstrators (``N =
    loss.build_config["build"]["n_demonstrators"]``), holding a copy of every tensor of ``loss``:
    the task parts, the input standardisation and, in the members' stacked parameters
    (``[N + 1, ...]``), rows ``0..N-1``. Row ``N`` is a fresh draw of the members' initialiser
    under ``torch.manual_seed(seed)`` (module docstring); the global RNG is restored after. A
    pooled model keeps its one member (a copy of it). ``loss`` is not changed.

    Raises:
        ConfigError: a loss that cannot be adapted (:func:`check_adaptable`); ``seed`` not an
            integer >= 0.
    """
    cfg = check_adaptable(loss)
    seed = check_int("seed", seed, minimum=0)
    build = dict(loss.build_config["build"])
    new_id = int(build["n_demonstrators"])
    build["n_demonstrators"] = new_id + 1
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        grown = _build(cfg, **build)
    old, fresh = loss.state_dict(), grown.state_dict()
    stacked = set(_member_names(grown)) if cfg.per_demonstrator else set()
    state = {}
    for key, value in fresh.items():
        have = old[key].detach().to("cpu")
        if key in stacked:  # rows 0..N-1 the old members, row N the fresh draw
            value = value.clone()
            value[:new_id] = have
            state[key] = value
        else:
            state[key] = have.clone()
    grown.load_state_dict(state)
    move_to_device(grown, _device(loss))
    return grown


def new_demonstrator_data(
    loss: LossModule,
    demos: TensorDictBase | Mapping[str, Any],
    *,
    demonstrator: int | None = None,
) -> TensorDict:
    """The new demonstrator's demonstrations, checked against the model, every id set to one.

    Args:
        loss: the trained model's loss (its sizes say what the data must look like).
        demos: the new demonstrator's episodes: a TensorDict from
            :func:`~droid_rl.data.make_demonstrations` (or the dict of arrays it takes). Its
            ``demonstrator`` ids may be anything, or missing: they are all one newcomer.
        demonstrator: the id to write into every transition (default: ``N``, the new member).

    Returns:
        A validated TensorDict ``[T]`` (a copy; ``demos`` is not changed) with
        ``demonstrator`` ``[T]`` equal to ``demonstrator``.

    Raises:
        DroidInputError: ``demos: ...`` not demonstrations, or none (``T = 0``); the schema's
            errors (:func:`~droid_rl.data.make_demonstrations`, e.g. ``action: values must lie
            in 0..A-1`` for more actions than the model has); ``observation: ...`` of another
            width than the model's; ``action_features: ...`` missing for a per-action-feature
            model, or of another width.
    """
    members = loss.value_network.module.members
    if not isinstance(demos, (TensorDictBase, Mapping)):
        raise DroidInputError(
            "demos: expected the new demonstrator's demonstrations, a TensorDict from "
            f"make_demonstrations (or its dict of arrays), got {type(demos).__name__}")
    if "observation" not in demos:
        raise DroidInputError("demos: missing required key 'observation' (see docs/schema.md)")
    obs = torch.as_tensor(demos["observation"])
    rows = int(obs.shape[0]) if obs.ndim else 0
    if rows == 0:
        raise DroidInputError("demos: the set is empty (0 transitions); expected the new "
                              "demonstrator's episodes")
    if obs.ndim != 2 or obs.shape[1] != members.obs_dim:
        raise DroidInputError(f"observation: expected shape [T, {members.obs_dim}] (the model's "
                              f"observation width), got {list(obs.shape)}")
    copy = demos.copy() if isinstance(demos, TensorDictBase) else dict(demos)
    # the ids say nothing here: they are all the newcomer (validated as one demonstrator, 0)
    copy["demonstrator"] = torch.zeros(rows, dtype=torch.int64)
    data = make_demonstrations(copy, n_actions=members.n_actions)
    features = members.feature_dim
    if features is not None:
        feats = data.get("action_features", None)
        if feats is None or feats.shape[-1] != features:
            got = "none" if feats is None else list(feats.shape)
            raise DroidInputError(f"action_features: this model's networks score per-action "
                                  f"features; expected shape [T, {members.n_actions}, {features}] "
                                  f"(and next/action_features), got {got}")
    who = _n_demonstrators(loss) if demonstrator is None else int(demonstrator)
    data["demonstrator"] = torch.full((rows,), who, dtype=torch.int64)
    return data


def _check_frozen(before: LossModule, after: LossModule, cfg: MethodConfig, new_id: int) -> None:
    """Every tensor adaptation must not move is bitwise the starting model's (an internal
    invariant: a failure is a bug, not bad input)."""
    old, new = before.state_dict(), after.state_dict()
    stacked = set(_member_names(after))
    params = {n for n, _ in after.named_parameters()}
    for key, value in old.items():
        got = new[key].detach().to(value.device)
        if not cfg.per_demonstrator and key in params:
            continue  # a pooled model is fine-tuned whole
        same = torch.equal(got[:new_id], value) if key in stacked else torch.equal(got, value)
        if not same:
            raise RuntimeError(f"adaptation moved the frozen tensor {key}")


def adapt_loss(
    loss: LossModule,
    demos: TensorDictBase | Mapping[str, Any],
    *,
    iterations: int = ADAPT_ITERATIONS,
    batch_size: int | None = None,
    lr: float = ADAPT_LR,
    seed: int = 0,
    progress: bool = False,
    desc: str | None = None,
) -> LossModule:
    """A new loss with demonstrator ``N`` trained on ``demos`` (what each method trains: the
    module docstring); ``loss`` is not changed.

    Args:
        loss: a trained loss built by :meth:`~droid_rl.methods.MethodConfig.create` /
            :func:`~droid_rl.methods.build_loss` or loaded by :func:`~droid_rl.methods.load_method`,
            for ``N`` demonstrators.
        demos: the new demonstrator's episodes (:func:`new_demonstrator_data`), ``T`` transitions.
        iterations: Adam steps (>= 1; default 300).
        batch_size: transitions per step (default ``min(256, T)``).
        lr: Adam's learning rate (default 1e-3).
        seed: seeds the new member's initial weights and the replay buffer's sampling.
        progress: show :func:`~droid_rl.training.train_offline`'s progress bar.
        desc: the bar's label (default ``"adapt <method>"``).

    Returns:
        The loss for ``N + 1`` demonstrators (``build_config["build"]["n_demonstrators"]``), with
        ``adaptation_history``, :func:`~droid_rl.training.train_offline`'s logged history.

    Raises:
        ConfigError: a loss that cannot be adapted (:func:`check_adaptable`); ``iterations``,
            ``batch_size``, ``lr`` or ``seed`` out of range (named).
        DroidInputError: demonstrations that do not fit the model (:func:`new_demonstrator_data`).
    """
    cfg = check_adaptable(loss)
    iterations = check_positive_int("iterations", iterations)
    if batch_size is not None:
        batch_size = check_positive_int("batch_size", batch_size)
    lr = check_number("lr", lr, minimum=0.0, min_open=True)
    seed = check_int("seed", seed, minimum=0)
    data = new_demonstrator_data(loss, demos)
    training = TrainingConfig(iterations=iterations, lr=lr, seed=seed,
                              batch_size=batch_size or min(ADAPT_BATCH_SIZE, data.shape[0]))
    new_id = _n_demonstrators(loss)
    grown = with_new_member(loss, seed=seed)
    params = dict(grown.named_parameters())
    if cfg.per_demonstrator:
        trainable = {n: params[n] for n in _member_names(grown)}
    else:
        trainable = params
    hooks = []
    for name, p in params.items():
        p.requires_grad_(name in trainable)
    if cfg.per_demonstrator:
        for p in trainable.values():
            keep = torch.zeros(p.shape[0], *([1] * (p.ndim - 1)), dtype=p.dtype, device=p.device)
            keep[new_id] = 1.0
            # rows 0..N-1 get a zero gradient from the first step on: Adam's moments there stay
            # 0, so its update there is exactly 0 (checked below)
            hooks.append(p.register_hook(lambda grad, keep=keep: grad * keep))
    optimizer = torch.optim.Adam(list(trainable.values()), lr=training.lr)
    try:
        history = train_offline(grown, data, training=training, optimizer=optimizer,
                                progress=progress, desc=desc or f"adapt {cfg.name}")
    finally:
        for handle in hooks:
            handle.remove()
        for p in params.values():
            p.requires_grad_(True)  # an ordinary loss again: training it later trains everything
    _check_frozen(loss, grown, cfg, new_id)
    grown.adaptation_history = history
    return grown


def add_demonstrator(
    model: LearnedModel,
    demos: TensorDictBase | Mapping[str, Any],
    *,
    iterations: int = ADAPT_ITERATIONS,
    batch_size: int | None = None,
    lr: float = ADAPT_LR,
    seed: int = 0,
    progress: bool = False,
) -> LearnedModel:
    """A new :class:`~droid_rl.evaluation.LearnedModel` with one more demonstrator, ``N``
    (``model.n_members`` for a per-demonstrator method), trained on ``demos``: the task parts and
    the old members frozen, a pooled model fine-tuned (:func:`adapt_loss`). ``model`` is not
    changed."""
    # type(model), not an import: droid_rl.evaluation's LearnedModel delegates here, and the
    # two must not import each other
    return type(model)(adapt_loss(model.loss, demos, iterations=iterations,
                                  batch_size=batch_size, lr=lr, seed=seed, progress=progress))


@torch.no_grad()
def closest_demonstrator(
    model: LearnedModel,
    demos: TensorDictBase | Mapping[str, Any],
) -> list[tuple[int, float]]:
    """The known members ranked by the mean log-likelihood of the demonstrations' actions under
    each member's policy ``softmax(beta * Q_i(s, .))``, best first: whose style is the new
    demonstrator's closest to.

    Args:
        model: a trained model (any method: only its policies are read).
        demos: the new demonstrations, ``T`` transitions (their ids are not read); checked as
            :func:`new_demonstrator_data` checks them.

    Returns:
        ``[(member, mean log-likelihood per transition), ...]`` over every member
        ``0..model.n_members - 1``, highest first (ties: the lower id first). A pooled model has
        one member, one policy for every demonstrator: one pair.

    Raises:
        DroidInputError: demonstrations that do not fit the model (:func:`new_demonstrator_data`).
    """
    data = new_demonstrator_data(model.loss, demos, demonstrator=0)
    device, head = model.device, model.q_head
    obs = data["observation"].to(device)
    action = data["action"].to(device).reshape(-1, 1)
    feats = data.get("action_features", None) if head.members.feature_dim is not None else None
    rows = obs.shape[0]
    step = max(1, _PAIRS_PER_CHUNK // model.n_actions)
    scores = []
    for member in range(model.n_members):
        total = torch.zeros((), dtype=torch.float64)
        for start in range(0, rows, step):
            part = slice(start, start + step)
            who = torch.full((obs[part].shape[0],), member, dtype=torch.int64, device=device)
            f = None if feats is None else feats[part].to(device)
            q = head(obs[part], who, f)[0]
            logp = torch.log_softmax(model.inverse_temperature * q, dim=-1).gather(-1, action[part])
            total += logp.double().sum().cpu()
        scores.append((member, float(total / rows)))
    return sorted(scores, key=lambda s: (-s[1], s[0]))
