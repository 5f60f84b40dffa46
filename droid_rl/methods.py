"""The paper's methods and ablations as presets of one complete config (docs/method.md#presets).

A method is one :class:`MethodConfig`: its objective (AVRIL-type, or one of the anchors
behavioural cloning and IQ-Learn, docs/method.md#anchors), every switch of its loss (distillation,
Enhancement 1 and its reduction, the Bellman target's discount, terminal mask and next-action mode,
the weights) and its network sizes. :meth:`MethodConfig.create` builds the networks and the loss
that trains them (:class:`~droid_rl.objectives.DROIDLoss`, :class:`~droid_rl.objectives.BCLoss`
or :class:`~droid_rl.objectives.IQLearnLoss`), with the sizes and the input
standardisation taken from the demonstrations (:func:`network_inputs`, the one place they are
computed). No method has code of its own, and nothing is changed on a loss after it is built: a
variant is a new config::

    cfg = dataclasses.replace(get_method("droid"), kl_action_reduction="sum", gamma=0.9)
    loss = cfg.create(train_demonstrations)
    save_method("droid_sum.pt", loss)        # load_method gives back exactly this variant
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.model_file import load_model, save_model
from droid_rl.modules import (
    PerActionNet,
    QHead,
    RewardHead,
    reward_module,
    value_module,
)
from droid_rl.objectives import BCLoss, DROIDLoss, IQLearnLoss
from droid_rl.objectives.avril import KL_ACTION_REDUCTIONS, NEXT_VALUE_GRADIENTS
from droid_rl.validation import (
    check_bool,
    check_choice,
    check_int,
    check_number,
    check_positive_int,
    check_widths,
    move_to_device,
)

__all__ = [
    "ABLATIONS",
    "ANCHORS",
    "KL_ACTION_REDUCTIONS",
    "METHODS",
    "NEXT_ACTIONS",
    "NEXT_VALUE_GRADIENTS",
    "OBJECTIVES",
    "PAPER_METHODS",
    "MethodConfig",
    "build_loss",
    "check_methods",
    "get_method",
    "input_normalisation",
    "load_method",
    "network_inputs",
    "save_method",
]

#: The next value of the Bellman target: ``Q(s', a')`` for the demonstrated ``a'``, the policy's
#: expectation ``sum_b pi(b|s') Q(s', b)``, or the soft maximum
#: ``(1/beta) logsumexp(beta Q(s', .))``
#: (docs/method.md#avril).
NEXT_ACTIONS = ("demonstrated", "expected", "soft")

#: What a method's loss optimises: the AVRIL-type objective (docs/method.md#avril, #droid),
#: behavioural cloning (#bc) or offline IQ-Learn (#iq-learn).
OBJECTIVES = ("avril", "bc", "iq_learn")

# What Enhancement 2 sets, and what the reference AVRIL uses without it (docs/method.md#avril).
_ENHANCEMENT_2 = {True: (0.99, True, "expected"), False: (1.0, False, "demonstrated")}

# Input standardisation: a constant input (std 0) would divide by zero; one row has no std (NaN).
_MIN_SCALE = 1e-3

# The loss switches stored in a config, compared with the built loss by save_method.
_LOSS_SWITCHES = ("kl_all_actions", "kl_action_reduction", "gamma", "terminal_mask", "next_action",
                  "next_value_gradient", "lmbda", "inverse_temperature", "alpha", "beta")


@dataclass(frozen=True)
class MethodConfig:
    """Everything that defines a method: the switches of its loss and the sizes of its networks.

    Validated at construction (a :class:`~droid_rl.errors.ConfigError` names the field); frozen, so
    a variant is ``dataclasses.replace(config, field=value)``, validated again.

    Attributes:
        name: a label (the key in :data:`METHODS` for a preset).
        per_demonstrator: one model per demonstrator (``False``: one model on pooled data).
        reward_distillation: shared task reward + per-demonstrator strategy reward, regulariser
            ``alpha``; ``False``: each demonstrator has its own full reward network.
        policy_distillation: shared task Q + per-demonstrator strategy Q, regulariser ``beta``.
        kl_all_actions: Enhancement 1, the KL to the prior on every action of the demonstrated
            state.
        kl_action_reduction: how Enhancement 1 combines the per-action KLs, one of
            :data:`KL_ACTION_REDUCTIONS`: ``"anchored"`` (the default and every preset with
            Enhancement 1, docs/method.md#avril), ``"mean"`` or ``"sum"``. Read only with
            ``kl_all_actions``.
        enhancement_2: Enhancement 2: sets ``gamma`` 0.99, ``terminal_mask`` and ``next_action``
            ``"expected"``; ``False``: the reference AVRIL's 1, no mask, ``"demonstrated"``.
        gamma: discount of the Bellman target, in [0, 1]; ``None``: what ``enhancement_2`` sets.
        terminal_mask: no bootstrapping from terminal next states; ``None``: ``enhancement_2``.
        next_action: one of :data:`NEXT_ACTIONS`; ``None``: what ``enhancement_2`` sets.
        next_value_gradient: ``"through"`` (every preset: the Bellman term's gradient flows through
            ``V(s')``, as in the reference AVRIL) or ``"detached"`` (``V(s')`` a constant target),
            one of :data:`NEXT_VALUE_GRADIENTS` (docs/method.md#avril).
        lmbda: weight ``lambda`` of the Bellman-consistency term (Table 1: 1).
        alpha: strategy-reward regularisation weight (Table 1: 0.01).
        beta: strategy-Q regularisation weight (Table 1: 0.001).
        inverse_temperature: ``beta`` of the Boltzmann policy ``softmax(beta * Q)`` (1).
        hidden: hidden-layer widths of every network (Table 1: two layers of 64).
        objective: one of :data:`OBJECTIVES`. ``"bc"`` and ``"iq_learn"`` train the Q ensemble
            alone (no reward network): they take ``per_demonstrator``, ``policy_distillation``
            (with ``beta``), ``inverse_temperature`` and ``hidden``; IQ-Learn also ``gamma``
            (default 0.99), ``terminal_mask`` (default on), ``next_action`` (only ``"soft"``) and
            ``chi2_weight``. Every AVRIL-only switch must keep its default there.
        chi2_weight: IQ-Learn's chi-squared regulariser weight ``1 / (4 alpha)`` (0.5).
    """

    name: str
    per_demonstrator: bool = True
    reward_distillation: bool = False
    policy_distillation: bool = False
    # the first nine in the order of the earlier config, so that positional use keeps working
    kl_all_actions: bool = False
    enhancement_2: bool = False
    kl_action_reduction: str = "anchored"
    alpha: float = 0.01
    beta: float = 0.001
    gamma: float | None = None
    terminal_mask: bool | None = None
    next_action: str | None = None
    lmbda: float = 1.0
    inverse_temperature: float = 1.0
    hidden: tuple[int, ...] = (64, 64)
    next_value_gradient: str = "through"
    objective: str = "avril"
    chi2_weight: float = 0.5

    def __post_init__(self) -> None:
        # normalise in place (frozen: object.__setattr__), so that equal configs compare equal
        def put(field: str, value: Any) -> None:
            object.__setattr__(self, field, value)

        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"name: expected a non-empty string, got {self.name!r}")
        for field in ("per_demonstrator", "reward_distillation", "policy_distillation",
                      "kl_all_actions", "enhancement_2"):
            put(field, check_bool(field, getattr(self, field)))
        if not self.per_demonstrator and (self.reward_distillation or self.policy_distillation):
            raise ConfigError(f"{self.name}: reward_distillation / policy_distillation need "
                              "per_demonstrator=True (distillation splits per-demonstrator models)")
        check_choice("kl_action_reduction", self.kl_action_reduction, KL_ACTION_REDUCTIONS)
        if self.gamma is not None:
            put("gamma", check_number("gamma", self.gamma, minimum=0.0, maximum=1.0))
        if self.terminal_mask is not None:
            put("terminal_mask", check_bool("terminal_mask", self.terminal_mask))
        if self.next_action is not None:
            check_choice("next_action", self.next_action, NEXT_ACTIONS)
        check_choice("next_value_gradient", self.next_value_gradient, NEXT_VALUE_GRADIENTS)
        put("lmbda", check_number("lmbda", self.lmbda, minimum=0.0))
        put("alpha", check_number("alpha", self.alpha, minimum=0.0))
        put("beta", check_number("beta", self.beta, minimum=0.0))
        put("inverse_temperature",
            check_number("inverse_temperature", self.inverse_temperature, minimum=0.0,
                         min_open=True))
        put("hidden", check_widths("hidden", self.hidden))
        check_choice("objective", self.objective, OBJECTIVES)
        put("chi2_weight", check_number("chi2_weight", self.chi2_weight, minimum=0.0))
        self._check_objective()

    def _check_objective(self) -> None:
        """The anchors train a Q ensemble only: an AVRIL-only switch away from its default would
        be silently ignored, so it is refused (docs/method.md#anchors)."""
        if self.objective == "avril":
            if self.chi2_weight != 0.5:
                raise ConfigError(f"chi2_weight: IQ-Learn's weight has no meaning for objective "
                                  f"'avril'; expected 0.5 (the default), got {self.chi2_weight!r}")
            return
        ignored = ["reward_distillation", "kl_all_actions", "enhancement_2",
                   "kl_action_reduction", "next_value_gradient", "lmbda", "alpha"]
        if self.objective == "bc":
            ignored += ["gamma", "terminal_mask", "next_action", "chi2_weight"]
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for field in ignored:
            default = defaults[field]
            if getattr(self, field) != default:
                raise ConfigError(
                    f"{field}: {getattr(self, field)!r} has no meaning for objective "
                    f"{self.objective!r} (a Q ensemble without a reward network); expected "
                    f"{default!r}")
        if self.objective == "iq_learn" and self.next_action not in (None, "soft"):
            raise ConfigError(f"next_action: IQ-Learn's next value is the soft value; expected "
                              f"'soft' or None, got {self.next_action!r}")

    # ---- the loss's switches, with what enhancement_2 implies filled in --------------------------

    def bellman_target(self) -> tuple[float, bool, str]:
        """``(gamma, terminal_mask, next_action)`` of the Bellman target, ``None`` resolved
        (IQ-Learn: 0.99, the mask and the soft value unless set; BC has no Bellman target and
        reports the reference AVRIL's)."""
        gamma, mask, nxt = _ENHANCEMENT_2[self.enhancement_2]
        if self.objective == "iq_learn":
            gamma, mask, nxt = 0.99, True, "soft"
        return (gamma if self.gamma is None else self.gamma,
                mask if self.terminal_mask is None else self.terminal_mask,
                nxt if self.next_action is None else self.next_action)

    def loss_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of the loss this config builds (:class:`~droid_rl.objectives.DROIDLoss`,
        :class:`~droid_rl.objectives.BCLoss` or :class:`~droid_rl.objectives.IQLearnLoss`)."""
        gamma, mask, nxt = self.bellman_target()
        if self.objective == "bc":
            return {"beta": self.beta, "inverse_temperature": self.inverse_temperature}
        if self.objective == "iq_learn":
            return {"gamma": gamma, "terminal_mask": mask, "chi2_weight": self.chi2_weight,
                    "beta": self.beta, "inverse_temperature": self.inverse_temperature}
        return {"alpha": self.alpha, "beta": self.beta, "kl_all_actions": self.kl_all_actions,
                "kl_action_reduction": self.kl_action_reduction, "gamma": gamma,
                "terminal_mask": mask, "next_action": nxt,
                "next_value_gradient": self.next_value_gradient, "lmbda": self.lmbda,
                "inverse_temperature": self.inverse_temperature}

    # ---- plain data ------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain data (``hidden`` as a list); :meth:`from_dict` gives back an equal config."""
        out = dataclasses.asdict(self)
        out["hidden"] = list(self.hidden)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MethodConfig:
        """A config from :meth:`to_dict`'s form; fields it lacks take their defaults (a file written
        before they existed). An unknown field raises :class:`ConfigError`."""
        if not isinstance(data, Mapping):
            raise ConfigError("method: expected a dict of MethodConfig fields, got "
                              f"{type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"method: unknown MethodConfig fields {unknown}")
        return cls(**data)

    # ---- building --------------------------------------------------------------------------------

    def create(
        self,
        demonstrations: TensorDictBase | Mapping[str, Any] | None = None,
        *,
        n_demonstrators: int | None = None,
        obs_dim: int | None = None,
        n_actions: int | None = None,
        feature_dim: int | None = None,
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
        feature_loc: torch.Tensor | None = None,
        feature_scale: torch.Tensor | None = None,
        hidden: Sequence[int] | None = None,
        gamma: float | None = None,
        device: torch.device | str = "cpu",
    ) -> LossModule:
        """Build this method's networks and the loss that trains them (the one builder).

        Either from ``demonstrations`` (a validated TensorDict, see
        :func:`~droid_rl.data.make_demonstrations`): the sizes and the input standardisation come
        from the data (:func:`network_inputs`); ``n_actions`` is needed only without
        ``action_features``, ``n_demonstrators`` only to ask for more than the data holds. Or from
        the sizes themselves (``n_demonstrators``, ``obs_dim`` (CartPole 4, Mars 9),
        ``n_actions`` (CartPole 2, Mars 4096), optionally ``feature_dim``, the per-action feature
        width of ``[state, features(s, a)]`` networks, and the ``*_loc`` / ``*_scale``
        standardisation of :func:`input_normalisation`; default: none).

        ``hidden`` and ``gamma``, when given and different from this config's, build the variant
        ``dataclasses.replace(self, hidden=..., gamma=...)`` instead (so ``loss.method`` and a
        saved file say what was built). ``device``: where the networks live (default the CPU;
        e.g. ``"cuda"``); the batches must be on the same device, and the saved config does not
        record it.

        Returns:
            A :class:`~droid_rl.objectives.DROIDLoss` whose ``reward_network`` / ``value_network``
            hold the method's networks (for the anchors a :class:`~droid_rl.objectives.BCLoss` or
            :class:`~droid_rl.objectives.IQLearnLoss` with a ``value_network`` only),
            ``loss.method`` this config and ``loss.build_config`` the plain data
            :func:`save_method` stores.
        """
        if demonstrations is not None:
            given = {k: v for k, v in (("obs_dim", obs_dim), ("feature_dim", feature_dim),
                                       ("obs_loc", obs_loc), ("obs_scale", obs_scale),
                                       ("feature_loc", feature_loc),
                                       ("feature_scale", feature_scale)) if v is not None}
            if given:
                raise ConfigError(f"{', '.join(given)}: taken from the demonstrations; pass either "
                                  "the demonstrations or the sizes and standardisation")
            net = network_inputs(demonstrations, n_actions=n_actions,
                                 n_demonstrators=n_demonstrators)
        else:
            net = {"n_demonstrators": n_demonstrators, "obs_dim": obs_dim, "n_actions": n_actions,
                   "feature_dim": feature_dim, "obs_loc": obs_loc, "obs_scale": obs_scale,
                   "feature_loc": feature_loc, "feature_scale": feature_scale}
        cfg = self
        changes: dict[str, Any] = {}
        if hidden is not None and (not isinstance(hidden, Sequence) or tuple(hidden) != cfg.hidden):
            changes["hidden"] = hidden
        if gamma is not None and gamma != cfg.bellman_target()[0]:
            changes["gamma"] = gamma
        if changes:
            cfg = dataclasses.replace(cfg, **changes)
        loss = _build(cfg, **net)
        move_to_device(loss, device)
        return loss


def _build(
    cfg: MethodConfig,
    *,
    n_demonstrators: int,
    obs_dim: int,
    n_actions: int,
    feature_dim: int | None = None,
    obs_loc: torch.Tensor | None = None,
    obs_scale: torch.Tensor | None = None,
    feature_loc: torch.Tensor | None = None,
    feature_scale: torch.Tensor | None = None,
) -> LossModule:
    sizes = {"n_demonstrators": check_positive_int("n_demonstrators", n_demonstrators),
             "obs_dim": check_positive_int("obs_dim", obs_dim),
             "n_actions": check_positive_int("n_actions", n_actions),
             "feature_dim": (None if feature_dim is None
                             else check_positive_int("feature_dim", feature_dim))}
    members = sizes["n_demonstrators"] if cfg.per_demonstrator else 1
    net_kwargs = {"feature_dim": sizes["feature_dim"], "hidden": cfg.hidden, "obs_loc": obs_loc,
                  "obs_scale": obs_scale, "feature_loc": feature_loc,
                  "feature_scale": feature_scale}

    def net(n_members: int, k: int) -> PerActionNet:
        return PerActionNet(n_members, sizes["obs_dim"], sizes["n_actions"], k, **net_kwargs)

    # the order of construction fixes the initial weights under a seed: keep it
    if cfg.objective == "avril":
        reward_head = RewardHead(net(members, 2), net(1, 2) if cfg.reward_distillation else None)
    q_head = QHead(net(members, 1), net(1, 1) if cfg.policy_distillation else None)
    if cfg.objective == "avril":
        loss = DROIDLoss(reward_module(reward_head), value_module(q_head), **cfg.loss_kwargs())
    else:
        loss = _ANCHOR_LOSS[cfg.objective](value_module(q_head), **cfg.loss_kwargs())
    loss.method = cfg
    # what it takes to rebuild the same networks (the normalisers come back with the state dict)
    loss.build_config = {"method": cfg.to_dict(), "build": sizes}
    return loss


_ANCHOR_LOSS = {"bc": BCLoss, "iq_learn": IQLearnLoss}


def _preset(name: str, *, enhancement_1: bool = False, **switches: Any) -> MethodConfig:
    return MethodConfig(name=name, kl_all_actions=enhancement_1, **switches)


#: docs/method.md#presets: name -> config. Ablation numbering follows supplement §3.2.7. Every
#: other field keeps its default (Table 1; Enhancement 1 anchored: AVRIL's KL at the demonstrated
#: action plus the mean over every action).
METHODS: dict[str, MethodConfig] = {m.name: m for m in [
    _preset("avril_batch", per_demonstrator=False),
    _preset("avril_single"),
    _preset("msrd", reward_distillation=True),
    _preset("droid", reward_distillation=True, policy_distillation=True, enhancement_1=True,
            enhancement_2=True),
    _preset("ablation_1", reward_distillation=True, policy_distillation=True),
    _preset("ablation_2", reward_distillation=True, policy_distillation=True, enhancement_2=True),
    _preset("ablation_3", reward_distillation=True, policy_distillation=True, enhancement_1=True),
    _preset("ablation_4", enhancement_1=True, enhancement_2=True),
    _preset("ablation_5", reward_distillation=True, enhancement_1=True, enhancement_2=True),
    _preset("ablation_6", policy_distillation=True, enhancement_1=True, enhancement_2=True),
    # anchors beyond the paper (docs/method.md#anchors): the same per-demonstrator Q networks
    _preset("bc", objective="bc"),
    _preset("bc_pooled", objective="bc", per_demonstrator=False),
    _preset("iq_learn", objective="iq_learn"),
]}
PAPER_METHODS = ("avril_batch", "avril_single", "msrd", "droid")
ABLATIONS = tuple(f"ablation_{i}" for i in range(1, 7))
#: What a researcher would try instead of an IRL method (docs/method.md#anchors).
ANCHORS = ("bc", "bc_pooled", "iq_learn")


def get_method(method: str | MethodConfig) -> MethodConfig:
    """Look a method up by name (or pass a :class:`MethodConfig` through)."""
    if isinstance(method, MethodConfig):
        return method
    if not isinstance(method, str) or method not in METHODS:
        raise ConfigError(f"method: expected one of {sorted(METHODS)}, got {method!r}")
    return METHODS[method]


def check_methods(methods: Sequence[str]) -> tuple[str, ...]:
    """Validate a list of method names (a benchmark's ``--methods``): every unknown name at once.

    Returns:
        The names, in the order given.

    Raises:
        ConfigError: ``methods: ...`` for an empty list, a repeated name or a name not in
            :data:`METHODS`.
    """
    if isinstance(methods, str) or not isinstance(methods, Sequence) or not methods:
        raise ConfigError(f"methods: expected a non-empty list of method names, got {methods!r}")
    unknown = [m for m in methods if not isinstance(m, str) or m not in METHODS]
    if unknown:
        raise ConfigError(
            f"methods: {unknown} are not methods; expected names from {sorted(METHODS)}")
    repeated = sorted({m for m in methods if list(methods).count(m) > 1})
    if repeated:
        raise ConfigError(
            f"methods: {repeated} are given more than once; expected each method once")
    return tuple(methods)


# ---- what the networks take from the data ------------------------------------------------------


def _float_tensor(name: str, value: Any) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    try:
        return torch.as_tensor(value, dtype=torch.float32)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ConfigError(f"{name}: expected a numeric array ({err})") from err


def input_normalisation(
    demonstrations: TensorDictBase | Mapping[str, Any],
) -> dict[str, torch.Tensor]:
    """The input standardisation of the networks, from the (training) demonstrations.

    ``obs_loc`` / ``obs_scale`` ``[obs_dim]``: mean and standard deviation of ``observation``
    ``[T, obs_dim]`` over the transitions; with ``action_features`` ``[T, A, F]``, ``feature_loc`` /
    ``feature_scale`` ``[F]`` over every (transition, action) row. A scale is the sample standard
    deviation (``torch.std``, Bessel-corrected) raised to at least 1e-3, and 1 where it is undefined
    (a single row), so that a constant input divides by 1e-3, not by zero.

    Args:
        demonstrations: a TensorDict of demonstrations, or a mapping with ``"observation"`` (and
            ``"action_features"``) arrays; non-tensors are read as float32.
    """
    if not isinstance(demonstrations, (TensorDictBase, Mapping)) or (
            "observation" not in demonstrations):
        raise ConfigError("demonstrations: expected a TensorDict or dict with an 'observation' "
                          "array")
    obs = _float_tensor("observation", demonstrations["observation"])
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise ConfigError("observation: expected shape [T, obs_dim] with T >= 1, got "
                          f"{list(obs.shape)}")
    out = {"obs_loc": obs.mean(0), "obs_scale": obs.std(0).nan_to_num(1.0).clamp_min(_MIN_SCALE)}
    if "action_features" in demonstrations:
        feats = _float_tensor("action_features", demonstrations["action_features"])
        if feats.ndim != 3:
            raise ConfigError("action_features: expected shape [T, n_actions, F], got "
                              f"{list(feats.shape)}")
        flat = feats.reshape(-1, feats.shape[-1])
        out["feature_loc"] = flat.mean(0)
        out["feature_scale"] = flat.std(0).nan_to_num(1.0).clamp_min(_MIN_SCALE)
    return out


def network_inputs(
    demonstrations: TensorDictBase | Mapping[str, Any],
    *,
    n_actions: int | None = None,
    n_demonstrators: int | None = None,
) -> dict[str, Any]:
    """The sizes and standardisation every method's networks take from the data.

    Returns the keyword arguments of :func:`build_loss` besides the method: ``n_demonstrators``
    (``max(demonstrator) + 1``, or the larger ``n_demonstrators`` given), ``obs_dim``,
    ``n_actions`` (the width ``A`` of ``action_features`` ``[T, A, F]``; required without them),
    ``feature_dim`` (``F`` or ``None``) and the :func:`input_normalisation`.
    """
    norm = input_normalisation(demonstrations)
    obs_dim = int(norm["obs_loc"].shape[0])
    if "demonstrator" not in demonstrations:
        raise ConfigError("demonstrator: the demonstrations have no 'demonstrator' ids")
    demonstrator = torch.as_tensor(demonstrations["demonstrator"])
    seen = int(demonstrator.max()) + 1 if demonstrator.numel() else 1
    n_demonstrators = seen if n_demonstrators is None else check_int(
        "n_demonstrators", n_demonstrators, minimum=seen)
    feature_dim = None
    if "feature_loc" in norm:
        feature_dim = int(norm["feature_loc"].shape[0])
        width = int(torch.as_tensor(demonstrations["action_features"]).shape[1])
        if n_actions is not None and n_actions != width:
            raise ConfigError(f"n_actions: {n_actions!r}, but action_features score {width} "
                              "actions")
        n_actions = width
    elif n_actions is None:
        raise ConfigError("n_actions: required for demonstrations without action_features (the "
                          "transitions do not say how many actions there are)")
    return {"n_demonstrators": int(n_demonstrators), "obs_dim": obs_dim,
            "n_actions": check_positive_int("n_actions", n_actions), "feature_dim": feature_dim,
            "obs_loc": norm["obs_loc"], "obs_scale": norm["obs_scale"],
            "feature_loc": norm.get("feature_loc"), "feature_scale": norm.get("feature_scale")}


def build_loss(method: str | MethodConfig, *args: Any, **kwargs: Any) -> LossModule:
    """``get_method(method).create(*args, **kwargs)``: :meth:`MethodConfig.create` for a method
    given by name (kept as the short form the docs use; it adds nothing of its own)."""
    return get_method(method).create(*args, **kwargs)


def _check_unchanged(loss: LossModule) -> MethodConfig:
    """The loss's config, after checking that its switches are still the ones it was built with."""
    cfg = getattr(loss, "method", None)
    built = getattr(loss, "build_config", None)
    if not isinstance(cfg, MethodConfig) or not isinstance(built, dict):
        raise ConfigError("loss: expected a loss built by MethodConfig.create or build_loss")
    for key, want in cfg.loss_kwargs().items():
        have = getattr(loss, key)
        if have != want:
            raise ConfigError(
                f"loss.{key}: {have!r}, but the loss was built with {want!r}; the file would not "
                "say what was trained. Build the variant instead: "
                f"dataclasses.replace(config, {key}={have!r}).create(...)")
    return cfg


def save_method(path: str | os.PathLike, loss: LossModule, **extra) -> Path:
    """Save a loss built by :meth:`MethodConfig.create` / :func:`build_loss`: its weights, its whole
    config and its sizes (loads with ``weights_only=True``). ``extra``: plain data kept alongside.

    Raises:
        ConfigError: a loss whose switches were changed after it was built.
    """
    _check_unchanged(loss)
    return save_model(path, loss, {**loss.build_config, "extra": extra})


def _method_from_file(config: dict) -> tuple[MethodConfig, dict]:
    """The config and sizes a file holds. A file from before the config held every switch kept
    ``hidden`` and a ``gamma`` override with the sizes: they move into the config."""
    method, build = dict(config["method"]), dict(config["build"])
    for key in ("hidden", "gamma"):
        value = build.pop(key, None)
        if key not in method and value is not None:
            method[key] = value
    return MethodConfig.from_dict(method), build


def load_method(path: str | os.PathLike) -> LossModule:
    """Rebuild and load a loss saved by :func:`save_method`, without executing pickled code.

    The loss is built from the saved config, so a variant comes back as that variant; a file
    written before configs held an ``objective`` loads as the AVRIL-type method it is.
    """
    config, state_dict = load_model(path)
    try:
        cfg, build = _method_from_file(config)
        loss = _build(cfg, **build)
        loss.load_state_dict(state_dict)
    except (KeyError, TypeError, RuntimeError, ConfigError) as err:
        raise CheckpointError(f"path: {path} does not hold a droid-rl method ({err})") from err
    return loss
