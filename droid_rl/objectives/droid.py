"""DROID: AVRIL per demonstrator with reward and policy distillation (docs/method.md#droid).

Each transition is scored with its own demonstrator's ``(mu_i, sigma_i, Q_i)`` — the networks route
every sample to its demonstrator — in the AVRIL loss, plus two regularisers that push what the
demonstrators share into the task parts::

    loss_reward_distillation = alpha * mean(mu_strat_i(s, .)^2)    alpha = 0.01 (MSRD, DROID)
    loss_policy_distillation = beta  * mean(Q_strat_i(s, .)^2)     beta  = 0.001 (DROID)

The means run over the batch and over *every* action at the demonstrated states: the strategy part
should stay small wherever the data speaks, not only at the demonstrated action. A regulariser is
present exactly when its network has a task part (a distilled head writes a ``*_strategy`` entry).
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key

from droid_rl.errors import ConfigError
from droid_rl.objectives.avril import AVRIL_LOSS_KEYS, AVRILLoss
from droid_rl.validation import removed_keywords

__all__ = ["DROIDLoss"]


class DROIDLoss(AVRILLoss):
    """AVRIL with per-demonstrator task + strategy decomposition and distillation regularisers.

    Args:
        reward_network, value_network: as for :class:`AVRILLoss`; a distilled network also writes
            its strategy part (``reward_strategy_mean`` / ``action_value_strategy``, ``[B, A]``).

    Keyword Args:
        alpha: weight of the strategy-reward regulariser (reward distillation).
        beta: weight of the strategy-Q regulariser (policy distillation).
        **avril_kwargs: the switches of :class:`AVRILLoss` (``kl_all_actions``, ``enhancement_2``, ...).

    Output: the entries of :class:`AVRILLoss`, plus ``loss_reward_distillation`` and/or
    ``loss_policy_distillation`` for the distilled parts.

    :meth:`~AVRILLoss.q_reward` (the Q-implied reward of each demonstrator's total ``Q_i``) and
    :meth:`~AVRILLoss.state_value` are :class:`AVRILLoss`'s.
    """

    @dataclass
    class _AcceptedKeys(AVRILLoss._AcceptedKeys):
        """AVRIL's keys plus the strategy parts written by distilled networks.

        Attributes:
            reward_strategy_mean: ``mu_strat_i(s, .)`` written by a distilled reward network.
            action_value_strategy: ``Q_strat_i(s, .)`` written by a distilled value network.
        """

        reward_strategy_mean: NestedKey = "reward_strategy_mean"
        action_value_strategy: NestedKey = "action_value_strategy"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    @removed_keywords(fast="leaving it out: one path remains, the former fast=True")
    def __init__(
        self,
        reward_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        alpha: float = 0.01,
        beta: float = 0.001,
        **avril_kwargs,
    ) -> None:
        super().__init__(reward_network, value_network, **avril_kwargs)
        if alpha < 0 or beta < 0:
            raise ConfigError(f"alpha, beta: expected non-negative weights, got {alpha!r}, {beta!r}")
        self.alpha, self.beta = float(alpha), float(beta)

    @property
    def reward_distillation(self) -> bool:
        return self.tensor_keys.reward_strategy_mean in self.reward_network.out_keys

    @property
    def policy_distillation(self) -> bool:
        return self.tensor_keys.action_value_strategy in self.value_network.out_keys

    @property
    def out_keys(self) -> list[str]:
        keys = list(AVRIL_LOSS_KEYS)
        if self.reward_distillation:
            keys.append("loss_reward_distillation")
        if self.policy_distillation:
            keys.append("loss_policy_distillation")
        return keys

    def _per_transition(self, tensordict: TensorDictBase):
        """AVRIL's losses and diagnostics per transition, plus the distillation regularisers
        (``[B]`` each; :meth:`~AVRILLoss.terms` and :meth:`~AVRILLoss.forward` read them)."""
        keys = self.tensor_keys
        reads = self._evaluate(
            tensordict, keys.reward_strategy_mean if self.reward_distillation else None)
        losses, diagnostics = self._terms(tensordict, reads)
        if self.reward_distillation:
            losses["reward_distillation"] = self.alpha * reads.reward_strategy.pow(2).mean(-1)
        if self.policy_distillation:
            q_strategy = reads.values[unravel_key(keys.action_value_strategy)]
            losses["policy_distillation"] = self.beta * q_strategy.pow(2).mean(-1)
        return losses, diagnostics
