"""Reward encoders and Q networks that score every action, with the task + strategy decomposition.

Input side (pluggable, docs/method.md#networks):

- *vector* input: ``observation [B, obs_dim]`` -> an MLP with ``n_actions * k`` outputs
  (CartPole);
- *per-action features*: ``observation [B, obs_dim]`` and ``action_features [B, A, F]`` -> the same
  MLP applied to ``[observation, features(s, a)]`` for all ``A`` actions at once, ``k`` outputs per
  action (Mars, ``A = 4096``); the weights are shared across actions, so the network carries over to
  unseen terrain.

Decomposition (docs/method.md#droid), for demonstrator ``i``::

    mu_i = mu_task + mu_strat_i,   sigma_i^2 = sigma_task^2 + sigma_strat_i^2,   Q_i = Q_task + Q_strat_i

A head without a task part is either one network on pooled data (``n_members = 1``, AVRIL Batch) or
an independent network per demonstrator (AVRIL Single).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.modules.ensemble import GATHER_MIN_ROWS, EnsembleMLP, host_checks

__all__ = [
    "LOG_STD_BOUND",
    "PerActionNet",
    "QHead",
    "RewardHead",
    "reward_module",
    "value_module",
]

# log sigma is squashed to (-5, 5) (a distilled total, 0.5 log(sigma_t^2 + sigma_s^2), to at most
# 5 + 0.5 log 2): sigma^-2 <= e^10 keeps the Bellman likelihood and the KL finite in float32, while
# log sigma = 0 (the N(0, 1) prior, Enhancement 1) sits in the linear middle.
LOG_STD_BOUND = 5.0


def _buffer(value: torch.Tensor | None, size: int, fill: float, name: str) -> torch.Tensor:
    """A standardisation vector: ``size`` finite numbers (positive for a scale)."""
    if value is None:
        return torch.full((size,), fill)
    try:
        value = torch.as_tensor(value, dtype=torch.float32).flatten()
    except (TypeError, ValueError, RuntimeError) as err:
        raise ConfigError(f"{name}: expected {size} numbers ({err})") from err
    if value.numel() != size:
        raise ConfigError(f"{name}: expected {size} values, got {value.numel()}")
    if not bool(torch.isfinite(value).all()) or (name.endswith("scale") and not bool((value > 0).all())):
        raise ConfigError(f"{name}: expected finite values{' > 0' if name.endswith('scale') else ''}")
    return value.clone()


class PerActionNet(nn.Module):
    """An (ensemble) MLP giving ``k`` numbers for every action of a state.

    Inputs are standardised with fixed ``loc``/``scale`` buffers (set them from the training data;
    they travel with the state dict).

    Args:
        n_members: ensemble size ``E``; sample ``b`` uses member ``member[b]``.
        obs_dim: observation width ``d``.
        n_actions: number of actions ``A``.
        n_outputs: numbers per action ``k``.
        feature_dim: ``F`` for per-action-feature input; ``None`` for vector input.
        hidden: hidden widths.
        obs_loc, obs_scale: ``[d]`` standardisation of observations.
        feature_loc, feature_scale: ``[F]`` standardisation of the per-action features.
    """

    def __init__(
        self,
        n_members: int,
        obs_dim: int,
        n_actions: int,
        n_outputs: int,
        *,
        feature_dim: int | None = None,
        hidden: Sequence[int] = (64, 64),
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
        feature_loc: torch.Tensor | None = None,
        feature_scale: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.n_members, self.obs_dim, self.n_actions = n_members, obs_dim, n_actions
        self.n_outputs, self.feature_dim = n_outputs, feature_dim
        self.register_buffer("obs_loc", _buffer(obs_loc, obs_dim, 0.0, "obs_loc"))
        self.register_buffer("obs_scale", _buffer(obs_scale, obs_dim, 1.0, "obs_scale"))
        if feature_dim is None:
            self.mlp = EnsembleMLP(n_members, obs_dim, n_actions * n_outputs, hidden)
        else:
            self.register_buffer("feature_loc", _buffer(feature_loc, feature_dim, 0.0, "feature_loc"))
            self.register_buffer("feature_scale", _buffer(feature_scale, feature_dim, 1.0, "feature_scale"))
            self.mlp = EnsembleMLP(n_members, obs_dim + feature_dim, n_outputs, hidden)

    def forward(
        self,
        observation: torch.Tensor,
        member: torch.Tensor | None = None,
        action_features: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``observation [B, d]``, ``member [B]``, ``action_features [B, A, F]`` -> ``[B, A, k]``.

        With ``action`` (int64 ``[B, K]``) the network is evaluated at those ``K`` actions of each
        state only and returns ``[B, K, k]``: the same numbers as gathering them from the
        all-action output, at ``K / A`` of its cost for per-action-feature input (``Q(s, a) =
        f([s, features(s, a)])`` needs no other action). Vector input computes every action in
        one output layer anyway and gathers.
        """
        if observation.shape[-1] != self.obs_dim:
            raise DroidInputError(f"observation: expected [B, {self.obs_dim}], got {list(observation.shape)}")
        # a range check reads values: only where that is free (eager, CPU), see host_checks
        if member is not None and self.n_members > 1 and member.numel() and host_checks(member):
            lo, hi = torch.aminmax(member)
            if int(lo) < 0 or int(hi) >= self.n_members:
                raise DroidInputError(f"demonstrator: ids must lie in 0..{self.n_members - 1}, got "
                                      f"[{int(lo)}, {int(hi)}]")
        # any number of candidate rows is fine (weights are shared across actions); the width is not
        if action_features is not None and self.feature_dim is not None and (
                action_features.ndim != observation.ndim + 1 or action_features.shape[-1] != self.feature_dim):
            raise DroidInputError(f"action_features: expected [B, n_actions, {self.feature_dim}], "
                                  f"got {list(action_features.shape)}")
        obs = (observation - self.obs_loc) / self.obs_scale
        if self.feature_dim is None:
            out = self.mlp(obs.unsqueeze(-2), member)  # [B, 1, A*k]
            out = out.reshape(*obs.shape[:-1], self.n_actions, self.n_outputs)
            if action is None:
                return out
            return out.gather(-2, action.unsqueeze(-1).expand(*action.shape, self.n_outputs))
        if action_features is None:
            raise ValueError("action_features: required by a per-action-feature network")
        if action is not None:
            # the K feature rows of the chosen actions; the gathered routing has no host sync
            action_features = action_features.gather(
                -2, action.unsqueeze(-1).expand(*action.shape, self.feature_dim))
            return self.mlp.forward_shared(obs, action_features, member, self.feature_loc,
                                           self.feature_scale)
        if action_features.shape[-2] >= GATHER_MIN_ROWS or member is None or self.n_members == 1:
            return self.mlp.forward_shared(obs, action_features, member, self.feature_loc, self.feature_scale)
        feats = (action_features - self.feature_loc) / self.feature_scale
        obs = obs.unsqueeze(-2).expand(*feats.shape[:-1], self.obs_dim)
        return self.mlp(torch.cat([obs, feats], dim=-1), member)


def _run(net: nn.Module, observation, member, action_features, action):
    """Call a part with ``action`` only when there is one (any module taking the first three
    arguments works as a part for every action)."""
    if action is None:
        return net(observation, member, action_features)
    return net(observation, member, action_features, action)


class RewardHead(nn.Module):
    """Gaussian reward posterior ``q(R(s, a)) = N(mu, sigma^2)`` for every action.

    Args:
        members: a :class:`PerActionNet` with ``k = 2`` (mean, raw log-std) and one member per
            demonstrator (or one member for a pooled model). With a task part it is the strategy
            part; without one it is each demonstrator's whole reward.
        task: an optional one-member :class:`PerActionNet` with ``k = 2``: the shared task part
            (reward distillation). ``None``: no decomposition.
    """

    def __init__(self, members: nn.Module, task: nn.Module | None = None) -> None:
        super().__init__()
        self.members, self.task = members, task

    @property
    def distilled(self) -> bool:
        return self.task is not None

    @staticmethod
    def _gaussian(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-std squashed into ``(-LOG_STD_BOUND, LOG_STD_BOUND)``."""
        return raw[..., 0], LOG_STD_BOUND * torch.tanh(raw[..., 1] / LOG_STD_BOUND)

    @staticmethod
    def _strategy_gaussian(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A strategy part's log-std is bounded above only (``LOG_STD_BOUND - softplus(B - raw)``):
        the total ``sigma^2 = sigma_task^2 + sigma_strat^2`` is already bounded below by the task
        part, and a strategy that contributes nothing (``raw = -inf``) is then exactly zero."""
        return raw[..., 0], LOG_STD_BOUND - torch.nn.functional.softplus(LOG_STD_BOUND - raw[..., 1])

    def task_part(self, observation: torch.Tensor, action_features: torch.Tensor | None = None,
                  action: torch.Tensor | None = None):
        """``(mu_task, log_sigma_task)``, each ``[B, A]`` (``[B, K]`` at ``action [B, K]``;
        requires a task part)."""
        return self._gaussian(_run(self.task, observation, None, action_features, action))

    @staticmethod
    def _combine(task: tuple[torch.Tensor, torch.Tensor],
                 strategy: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu_task + mu_strat, 0.5 log(sigma_task^2 + sigma_strat^2))``, in log space for
        stability."""
        return task[0] + strategy[0], 0.5 * torch.logaddexp(2 * task[1], 2 * strategy[1])

    def forward(
        self,
        observation: torch.Tensor,
        demonstrator: torch.Tensor,
        action_features: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """Returns ``(mean, log_std)`` — plus ``strategy_mean`` when distilled — each ``[B, A]``.

        With ``action`` (int64 ``[B, K]``) each is ``[B, K]``, at those actions only.
        """
        raw = _run(self.members, observation, demonstrator, action_features, action)
        if self.task is None:
            return self._gaussian(raw)
        strategy = self._strategy_gaussian(raw)
        total = self._combine(self.task_part(observation, action_features, action), strategy)
        return *total, strategy[0]

    def at_action_with_strategy(
        self,
        observation: torch.Tensor,
        demonstrator: torch.Tensor,
        action_features: torch.Tensor | None,
        action: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(mean [B], log_std [B])`` at ``action [B]``, ``strategy_mean [B, A]`` at every action.

        What reward distillation without Enhancement 1 reads (docs/method.md#droid): the
        regulariser sees the strategy part everywhere, the likelihood the total at the
        demonstrated action, so the task part runs at one action per state (requires a task part).
        """
        strategy = self._strategy_gaussian(self.members(observation, demonstrator, action_features))
        index = action.reshape(-1, 1)
        at = (strategy[0].gather(-1, index), strategy[1].gather(-1, index))
        mean, log_std = self._combine(self.task_part(observation, action_features, index), at)
        return mean.squeeze(-1), log_std.squeeze(-1), strategy[0]


class QHead(nn.Module):
    """Q values ``Q_i(s, .)`` for every action; ``softmax(Q_i)`` is demonstrator ``i``'s policy.

    Args:
        members: a :class:`PerActionNet` with ``k = 1``, one member per demonstrator (or one): the
            strategy part with a task part, each demonstrator's whole Q network without one.
        task: an optional one-member :class:`PerActionNet` with ``k = 1``: the shared task part
            (policy distillation).
    """

    def __init__(self, members: nn.Module, task: nn.Module | None = None) -> None:
        super().__init__()
        self.members, self.task = members, task

    @property
    def distilled(self) -> bool:
        return self.task is not None

    def task_part(self, observation: torch.Tensor, action_features: torch.Tensor | None = None,
                  action: torch.Tensor | None = None):
        """``Q_task [B, A]`` (``[B, K]`` at ``action [B, K]``; requires a task part)."""
        return _run(self.task, observation, None, action_features, action)[..., 0]

    def forward(
        self,
        observation: torch.Tensor,
        demonstrator: torch.Tensor,
        action_features: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """Returns ``(action_value,)`` — plus ``strategy_value`` when distilled — each ``[B, A]``.

        With ``action`` (int64 ``[B, K]``) each is ``[B, K]``, at those actions only.
        """
        q = _run(self.members, observation, demonstrator, action_features, action)[..., 0]
        if self.task is None:
            return (q,)
        return self.task_part(observation, action_features, action) + q, q


def _in_keys(features: bool, observation_key, demonstrator_key, features_key) -> list:
    keys = [observation_key, demonstrator_key]
    return keys + [features_key] if features else keys


def reward_module(
    head: RewardHead,
    *,
    observation_key="observation",
    demonstrator_key="demonstrator",
    features_key="action_features",
    out_prefix: str = "reward",
) -> TensorDictModule:
    """Wrap a :class:`RewardHead` as a TensorDictModule.

    Writes ``reward_mean`` and ``reward_log_std`` (``[B, A]``), and ``reward_strategy_mean`` when the
    head is distilled.
    """
    features = getattr(head.members, "feature_dim", None) is not None
    out = [f"{out_prefix}_mean", f"{out_prefix}_log_std"]
    if head.distilled:
        out.append(f"{out_prefix}_strategy_mean")
    return TensorDictModule(
        head, in_keys=_in_keys(features, observation_key, demonstrator_key, features_key), out_keys=out
    )


def value_module(
    head: QHead,
    *,
    observation_key="observation",
    demonstrator_key="demonstrator",
    features_key="action_features",
    out_key: str = "action_value",
) -> TensorDictModule:
    """Wrap a :class:`QHead` as a TensorDictModule.

    Writes ``action_value`` (``[B, A]``, TorchRL's key for Q values) and ``action_value_strategy``
    when the head is distilled.
    """
    features = getattr(head.members, "feature_dim", None) is not None
    out = [out_key] + ([f"{out_key}_strategy"] if head.distilled else [])
    return TensorDictModule(
        head, in_keys=_in_keys(features, observation_key, demonstrator_key, features_key), out_keys=out
    )
