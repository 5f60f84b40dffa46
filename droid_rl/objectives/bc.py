"""Behavioural cloning over the per-demonstrator Q ensemble, as a TorchRL loss (docs/method.md#bc).

Per demonstrated transition ``(s, a)`` of demonstrator ``i``::

    L = - log softmax(beta * Q_i(s, .))[a]                      # loss_policy

and nothing else: no reward, no Bellman term. ``Q_i`` is read as the logits of demonstrator
``i``'s policy; the networks are the same ones the AVRIL-type methods use for their Q ensemble
(one member per demonstrator, or one member on pooled data). With a policy-distilled network
(``Q_i = Q_task + Q_strat_i``) the strategy part is kept small by DROID's regulariser
``loss_policy_distillation = beta_distil * mean(Q_strat_i(s, .)^2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from droid_rl.errors import ConfigError

__all__ = ["BCLoss", "check_soft_q_settings", "reduce_terms"]


def reduce_terms(terms: TensorDictBase, reduce) -> TensorDict:
    """A loss's output from its per-transition ``terms`` (batch ``[B]``): ``reduce`` (the mean or
    the sum) of each ``loss_*`` entry, the mean of each diagnostic."""
    return TensorDict({k: reduce(v) if k.startswith("loss_") else v.mean()
                       for k, v in terms.items()}, batch_size=[])


def check_soft_q_settings(inverse_temperature: float, reduction: str, beta: float) -> None:
    """The settings every policy-from-Q loss shares: ``beta > 0`` of the Boltzmann policy, the
    batch reduction and a non-negative policy-distillation weight."""
    if not float(inverse_temperature) > 0:
        raise ConfigError(
            f"inverse_temperature: expected a number > 0, got {inverse_temperature!r}")
    if reduction not in ("mean", "sum"):
        raise ConfigError(f"reduction: expected 'mean' or 'sum', got {reduction!r}")
    if not float(beta) >= 0:
        raise ConfigError(f"beta: expected a non-negative weight, got {beta!r}")


class BCLoss(LossModule):
    """Behavioural cloning: the policy negative log-likelihood of the demonstrated actions.

    Args:
        value_network: a TensorDictModule writing ``action_value`` (``[B, A]``) from the
            observation and demonstrator (and ``action_features``), e.g.
            :func:`droid_rl.modules.value_module`; a distilled head also writes
            ``action_value_strategy``.

    Keyword Args:
        beta: weight of the strategy-Q regulariser when the network is policy-distilled (DROID's
            0.001); unused otherwise.
        inverse_temperature: ``beta`` of the Boltzmann policy ``softmax(beta * Q)`` (1).
        reduction: ``"mean"`` (default) or ``"sum"`` over the batch.

    Input keys (``docs/schema.md``): ``action``, ``demonstrator`` and the network's ``in_keys``.

    Output: ``loss_policy`` (and ``loss_policy_distillation`` for a distilled network) and the
    diagnostics ``policy_accuracy`` (share of demonstrated actions that are the policy's argmax)
    and ``policy_entropy`` (mean entropy of the policy at the demonstrated states, in nats).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable TensorDict keys (set with :meth:`set_keys`).

        Attributes:
            action: the demonstrated action ``a`` (int64 ``[B]``).
            demonstrator: demonstrator id (int64 ``[B]``).
            action_value: ``Q_i(s, .)`` written by the value network.
            action_value_strategy: ``Q_strat_i(s, .)`` written by a distilled value network.
        """

        action: NestedKey = "action"
        demonstrator: NestedKey = "demonstrator"
        action_value: NestedKey = "action_value"
        action_value_strategy: NestedKey = "action_value_strategy"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    value_network: TensorDictModule

    def __init__(
        self,
        value_network: TensorDictModule,
        *,
        beta: float = 0.001,
        inverse_temperature: float = 1.0,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        check_soft_q_settings(inverse_temperature, reduction, beta)
        self.value_network = value_network
        self.beta, self.inverse_temperature = float(beta), float(inverse_temperature)
        self.reduction = reduction
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None

    @property
    def policy_distillation(self) -> bool:
        return self.tensor_keys.action_value_strategy in self.value_network.out_keys

    @property
    def in_keys(self) -> list:
        if self._in_keys is None:
            keys = self.tensor_keys
            self._in_keys = sorted({keys.action, keys.demonstrator, *self.value_network.in_keys},
                                   key=str)
        return self._in_keys

    @property
    def out_keys(self) -> list[str]:
        return ["loss_policy"] + (["loss_policy_distillation"] if self.policy_distillation else [])

    def _reduce(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean() if self.reduction == "mean" else x.sum()

    def terms(self, tensordict: TensorDictBase) -> TensorDict:
        """The loss's terms per transition, before the reduction over the batch: a TensorDict of
        batch ``[B]`` with the ``loss_*`` entries of :meth:`forward` and the diagnostics
        (detached). :meth:`forward` is their mean (``reduction="sum"``: the losses' sum)."""
        keys = self.tensor_keys
        td = self.value_network(tensordict.clone(False))
        q = td.get(keys.action_value)  # [B, A]
        action = td.get(keys.action).long().reshape(-1, 1)
        log_pi = torch.log_softmax(self.inverse_temperature * q, dim=-1)
        out = {"loss_policy": -log_pi.gather(-1, action).squeeze(-1)}
        if self.policy_distillation:
            strategy = td.get(keys.action_value_strategy)
            out["loss_policy_distillation"] = self.beta * strategy.pow(2).mean(-1)
        with torch.no_grad():
            out["policy_accuracy"] = (q.argmax(-1) == action.squeeze(-1)).float()
            out["policy_entropy"] = -(log_pi.exp() * log_pi).sum(-1)
        return TensorDict(out, batch_size=q.shape[:1])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The BC loss on a batch of demonstrated transitions (batch ``[B]``)."""
        return reduce_terms(self.terms(tensordict), self._reduce)
