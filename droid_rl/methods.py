"""The methods and ablations of the paper as presets of one set of switches (docs/method.md#presets).

Every method is a :class:`MethodConfig`; :func:`build_loss` turns any of them into the reward and
value networks and the :class:`~droid_rl.objectives.DROIDLoss` that trains them. No method has code
of its own.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.modules import PerActionNet, QHead, RewardHead, reward_module, value_module
from droid_rl.objectives import DROIDLoss
from droid_rl.training import load_model, save_model

__all__ = ["MethodConfig", "METHODS", "PAPER_METHODS", "ABLATIONS", "get_method", "build_loss", "save_method", "load_method"]


@dataclass(frozen=True)
class MethodConfig:
    """The switches that define a method.

    Attributes:
        name: key in :data:`METHODS`.
        per_demonstrator: one model per demonstrator (``False``: one model on pooled data).
        reward_distillation: shared task reward + per-demonstrator strategy reward, regulariser
            ``alpha``; ``False``: each demonstrator has its own full reward network.
        policy_distillation: shared task Q + per-demonstrator strategy Q, regulariser ``beta``.
        kl_all_actions: Enhancement 1.
        kl_action_reduction: how Enhancement 1 combines the per-action KLs: ``"mean"`` (every
            preset, docs/method.md#avril) or ``"sum"``.
        enhancement_2: Enhancement 2 (discount, terminal mask, policy-expected next value).
        alpha: strategy-reward regularisation weight (Table 1: 0.01).
        beta: strategy-Q regularisation weight (Table 1: 0.001).
    """

    name: str
    per_demonstrator: bool = True
    reward_distillation: bool = False
    policy_distillation: bool = False
    kl_all_actions: bool = False
    enhancement_2: bool = False
    kl_action_reduction: str = "mean"
    alpha: float = 0.01
    beta: float = 0.001

    def __post_init__(self) -> None:
        if not self.per_demonstrator and (self.reward_distillation or self.policy_distillation):
            raise ConfigError(f"{self.name}: distillation needs per_demonstrator=True")
        if self.kl_action_reduction not in ("sum", "mean"):
            raise ConfigError(f"kl_action_reduction: expected 'sum' or 'mean', got {self.kl_action_reduction!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _m(name, per, rd, pd, e1, e2) -> MethodConfig:
    return MethodConfig(name, per, rd, pd, e1, e2)


#: docs/method.md#droid: name -> switches. Ablation numbering follows supplement §3.2.7.
METHODS: dict[str, MethodConfig] = {
    m.name: m
    for m in [
        #  name          per    reward  policy  enh1   enh2
        _m("avril_batch", False, False, False, False, False),
        _m("avril_single", True, False, False, False, False),
        _m("msrd", True, True, False, False, False),
        _m("droid", True, True, True, True, True),
        _m("ablation_1", True, True, True, False, False),
        _m("ablation_2", True, True, True, False, True),
        _m("ablation_3", True, True, True, True, False),
        _m("ablation_4", True, False, False, True, True),
        _m("ablation_5", True, True, False, True, True),
        _m("ablation_6", True, False, True, True, True),
    ]
}
PAPER_METHODS = ("avril_batch", "avril_single", "msrd", "droid")
ABLATIONS = tuple(f"ablation_{i}" for i in range(1, 7))


def get_method(method: str | MethodConfig) -> MethodConfig:
    """Look a method up by name (or pass a :class:`MethodConfig` through)."""
    if isinstance(method, MethodConfig):
        return method
    if not isinstance(method, str) or method not in METHODS:
        raise ConfigError(f"method: expected one of {sorted(METHODS)}, got {method!r}")
    return METHODS[method]


def build_loss(
    method: str | MethodConfig,
    *,
    n_demonstrators: int,
    obs_dim: int,
    n_actions: int,
    feature_dim: int | None = None,
    hidden: Sequence[int] = (64, 64),
    obs_loc: torch.Tensor | None = None,
    obs_scale: torch.Tensor | None = None,
    feature_loc: torch.Tensor | None = None,
    feature_scale: torch.Tensor | None = None,
    gamma: float | None = None,
    device: torch.device | str = "cpu",
) -> DROIDLoss:
    """Build the networks of ``method`` and the loss that trains them.

    Args:
        method: a key of :data:`METHODS` or a :class:`MethodConfig`.
        n_demonstrators: number of demonstrators ``N``.
        obs_dim: observation width (CartPole 4, Mars 9).
        n_actions: action count (CartPole 2, Mars 4096).
        feature_dim: per-action feature width for ``[state, features(s, a)]`` networks (Mars);
            ``None`` for vector-input networks.
        hidden: hidden widths (Table 1: two layers of 64).
        obs_loc, obs_scale, feature_loc, feature_scale: input standardisation (from the data).
        gamma: overrides the discount that ``enhancement_2`` implies (0.99 with it, 1 without).
        device: where the networks live (default the CPU; e.g. ``"cuda"``). The batches must be on
            the same device; the saved config does not record it.

    Returns:
        A :class:`~droid_rl.objectives.DROIDLoss` whose ``reward_network`` / ``value_network``
        hold the method's networks, with ``loss.method`` set to the config.
    """
    cfg = get_method(method)
    sizes = {"n_demonstrators": n_demonstrators, "obs_dim": obs_dim, "n_actions": n_actions}
    if feature_dim is not None:
        sizes["feature_dim"] = feature_dim
    for key, value in sizes.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{key}: expected a positive integer, got {value!r}")
    if not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden):
        raise ConfigError(f"hidden: expected positive integer widths, got {tuple(hidden)!r}")
    members = n_demonstrators if cfg.per_demonstrator else 1
    net_kwargs = dict(
        feature_dim=feature_dim, hidden=tuple(hidden), obs_loc=obs_loc, obs_scale=obs_scale,
        feature_loc=feature_loc, feature_scale=feature_scale,
    )

    def net(n_members: int, k: int) -> PerActionNet:
        return PerActionNet(n_members, obs_dim, n_actions, k, **net_kwargs)

    reward_head = RewardHead(net(members, 2), net(1, 2) if cfg.reward_distillation else None)
    q_head = QHead(net(members, 1), net(1, 1) if cfg.policy_distillation else None)
    loss = DROIDLoss(
        reward_module(reward_head),
        value_module(q_head),
        alpha=cfg.alpha,
        beta=cfg.beta,
        kl_all_actions=cfg.kl_all_actions,
        kl_action_reduction=cfg.kl_action_reduction,
        enhancement_2=cfg.enhancement_2,
        gamma=gamma,
    )
    try:
        loss.to(torch.device(device))
    except (RuntimeError, TypeError) as err:  # unknown device string, or no such device here
        raise ConfigError(
            f"device: expected an available torch device, got {device!r} ({err})") from err
    loss.method = cfg
    # what it takes to rebuild the same networks (the normalisers come back with the state dict)
    loss.build_config = {
        "method": cfg.to_dict(),
        "build": {"n_demonstrators": n_demonstrators, "obs_dim": obs_dim, "n_actions": n_actions,
                  "feature_dim": feature_dim, "hidden": list(hidden), "gamma": gamma},
    }
    return loss


def save_method(path: str | os.PathLike, loss: DROIDLoss, **extra) -> Path:
    """Save a loss built by :func:`build_loss` (weights + config; loads with ``weights_only=True``)."""
    return save_model(path, loss, {**loss.build_config, "extra": extra})


def load_method(path: str | os.PathLike) -> DROIDLoss:
    """Rebuild and load a loss saved by :func:`save_method`, without executing pickled code."""
    config, state_dict = load_model(path)
    try:
        loss = build_loss(MethodConfig(**config["method"]), **config["build"])
        loss.load_state_dict(state_dict)
    except (KeyError, TypeError, RuntimeError) as err:
        raise CheckpointError(f"path: {path} does not hold a droid-rl method ({err})") from err
    return loss
