"""Offline IQ-Learn (Garg et al., NeurIPS 2021) for discrete actions, as a TorchRL loss
(docs/method.md#iq-learn).

Inverse soft-Q learning learns one soft Q function per demonstrator and reads the reward off it
through the soft Bellman identity. Per demonstrated transition ``(s, a, s', terminated)``::

    V(s)  = (1 / beta) logsumexp_b beta Q(s, b)                 # the soft value
    r     = Q(s, a) - gamma (1 - terminated) V(s')              # the implied reward
    L     = - r                                                 # loss_expert
            + V(s) - gamma (1 - terminated) V(s')               # loss_value
            + w * r^2                                           # loss_chi2

``loss_expert`` and ``loss_chi2`` are the expert term with the chi-squared regulariser
(``phi(r) = r - r^2 / (4 alpha)``, ``w = 1 / (4 alpha)``, ``alpha = 0.5``: ``w = 0.5``);
``loss_value`` is the value term in its offline form, over the demonstrations' own transitions
(the telescoped ``(1 - gamma) E[V(s0)]``). Gradients flow through ``V(s')`` (no target network):
the loss is then the exact IQ-Learn objective of ``Q``. Since ``-r + V(s) - gamma V(s') =
V(s) - Q(s, a) = -(1 / beta) log pi(a | s)``, the offline objective is the policy's scaled
negative log-likelihood plus the chi-squared pull of the implied reward towards 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.modules.ensemble import host_checks
from droid_rl.objectives.avril import next_key
from droid_rl.objectives.bc import check_soft_q_settings, reduce_terms

__all__ = ["IQ_LEARN_LOSS_KEYS", "IQLearnLoss", "soft_value"]

#: The loss entries of :class:`IQLearnLoss` (summed by trainers), besides a distillation term.
IQ_LEARN_LOSS_KEYS = ("loss_expert", "loss_value", "loss_chi2")


def soft_value(q: torch.Tensor, inverse_temperature: float = 1.0) -> torch.Tensor:
    """``V = (1 / beta) logsumexp_b beta Q(., b)`` over the last dimension: ``[..., A] -> [...]``."""
    return torch.logsumexp(inverse_temperature * q, dim=-1) / inverse_temperature


class IQLearnLoss(LossModule):
    """Offline inverse soft-Q learning with the chi-squared regulariser.

    Args:
        value_network: a TensorDictModule writing ``action_value`` (``[B, A]``), e.g.
            :func:`droid_rl.modules.value_module`. It is applied to the state and to the next
            state (the ``"next"`` sub-TensorDict, with the demonstrator id copied in).

    Keyword Args:
        gamma: discount of the soft Bellman identity (0.99).
        terminal_mask: terminal next states contribute no ``V(s')`` (default ``True``).
        chi2_weight: ``w = 1 / (4 alpha)`` of the chi-squared regulariser ``w * r^2`` (0.5, the
            reference implementation's ``alpha = 0.5``).
        beta: weight of the strategy-Q regulariser when the network is policy-distilled.
        inverse_temperature: ``beta`` of the soft value and the policy ``softmax(beta * Q)`` (1).
        reduction: ``"mean"`` (default) or ``"sum"`` over the batch.

    Input keys (``docs/schema.md``): ``action``, ``("next", "terminated")``, ``demonstrator`` and
    the network's ``in_keys`` at the state and, under ``"next"``, at the next state.

    Output: ``loss_expert``, ``loss_value``, ``loss_chi2`` (and ``loss_policy_distillation`` for a
    distilled network) and the diagnostics ``reward_mean`` (mean implied reward ``r`` at the
    demonstrated transitions), ``soft_value`` (mean ``V(s)``), ``policy_nll`` (mean
    ``-log pi(a | s)``) and ``policy_accuracy``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable TensorDict keys (set with :meth:`set_keys`).

        Attributes:
            action: the demonstrated action ``a`` (int64 ``[B]``).
            terminated: ``("next", terminated)`` marks terminal next states.
            demonstrator: demonstrator id, copied to the next state for the value network.
            action_value: ``Q_i(s, .)`` written by the value network.
            action_value_strategy: ``Q_strat_i(s, .)`` written by a distilled value network.
        """

        action: NestedKey = "action"
        terminated: NestedKey = "terminated"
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
        gamma: float = 0.99,
        terminal_mask: bool = True,
        chi2_weight: float = 0.5,
        beta: float = 0.001,
        inverse_temperature: float = 1.0,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        check_soft_q_settings(inverse_temperature, reduction, beta)
        if not 0.0 <= float(gamma) <= 1.0:
            raise ConfigError(f"gamma: expected a number in [0, 1], got {gamma!r}")
        if not float(chi2_weight) >= 0:
            raise ConfigError(f"chi2_weight: expected a non-negative weight, got {chi2_weight!r}")
        self.value_network = value_network
        self.gamma, self.terminal_mask = float(gamma), bool(terminal_mask)
        self.chi2_weight, self.beta = float(chi2_weight), float(beta)
        self.inverse_temperature, self.reduction = float(inverse_temperature), reduction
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
            net = set(self.value_network.in_keys)
            nxt = {next_key(k) for k in net if k != keys.demonstrator}
            self._in_keys = sorted({keys.action, next_key(keys.terminated), keys.demonstrator}
                                   | net | nxt, key=str)
        return self._in_keys

    @property
    def out_keys(self) -> list[str]:
        keys = list(IQ_LEARN_LOSS_KEYS)
        return keys + (["loss_policy_distillation"] if self.policy_distillation else [])

    def _reduce(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean() if self.reduction == "mean" else x.sum()

    def soft_value(self, q: torch.Tensor) -> torch.Tensor:
        """``V`` from ``Q [..., A]``: :func:`soft_value` at this loss's inverse temperature."""
        return soft_value(q, self.inverse_temperature)

    def _not_terminal(self, tensordict: TensorDictBase) -> torch.Tensor:
        key = next_key(self.tensor_keys.terminated)
        if key not in tensordict.keys(include_nested=True):
            raise DroidInputError(f"{'/'.join(key)}: missing; the soft Bellman identity needs "
                                  "to know which next states are terminal")
        return ~tensordict.get(key).reshape(-1).bool()

    def next_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``(1 - terminated) V(s') [B]``: the soft value of each next state, 0 at terminal next
        states with the terminal mask. The network runs on the non-terminal rows only where
        reading the mask is free (eager, CPU), otherwise on every row, masked after."""
        if "next" not in tensordict.keys():
            raise DroidInputError("next: missing; IQ-Learn reads the next state of every "
                                  "transition (docs/schema.md)")
        alive = self._not_terminal(tensordict)
        nxt = tensordict.get("next").clone(False)
        demo = self.tensor_keys.demonstrator
        if demo in tensordict.keys(include_nested=True):
            nxt.set(demo, tensordict.get(demo))
        skip = self.terminal_mask and host_checks(alive) and not bool(alive.all())
        if skip:
            nxt = nxt[alive]
        if nxt.batch_size[0] == 0:
            return torch.zeros(alive.shape[0], device=alive.device)
        v = self.soft_value(self.value_network(nxt).get(self.tensor_keys.action_value))
        if skip:
            v = v.new_zeros(alive.shape[0]).index_copy(0, alive.nonzero().squeeze(-1), v)
        elif self.terminal_mask:
            v = v * alive.to(v.dtype)
        return v

    def _parts(self, tensordict: TensorDictBase):
        """``(td, q [B, A], action [B, 1], r [B], v_next [B])``: the networks' outputs at the
        state and the implied reward of each transition."""
        td = self.value_network(tensordict.clone(False))
        q = td.get(self.tensor_keys.action_value)
        action = td.get(self.tensor_keys.action).long().reshape(-1, 1)
        v_next = self.next_values(tensordict)
        r = q.gather(-1, action).squeeze(-1) - self.gamma * v_next
        return td, q, action, r, v_next

    def reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The implied reward ``r = Q(s, a) - gamma (1 - terminated) V(s') [B]`` of each
        transition of ``tensordict`` (the same keys as :meth:`forward`): a point estimate, with no
        posterior."""
        return self._parts(tensordict)[3]

    def q_reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The Q-implied reward ``r_Q = Q(s, a) - gamma (1 - terminated) V(s') [B]``, with the
        soft ``V``, under the name every method with a Bellman identity answers to
        (:meth:`droid_rl.objectives.AVRILLoss.q_reward`): IQ-Learn's reward itself (:meth:`reward`)
        with the terminal mask on, as every preset has it. A terminal next state's value is 0
        here whatever the mask (docs/method.md, "The Q-implied reward r_Q"): without the mask,
        :meth:`reward`, the training's reward, still bootstraps from it."""
        if self.terminal_mask:
            return self.reward(tensordict)
        q = self.value_network(tensordict.clone(False)).get(self.tensor_keys.action_value)
        action = tensordict.get(self.tensor_keys.action).long().reshape(-1, 1)
        alive = self._not_terminal(tensordict).to(q.dtype)
        return q.gather(-1, action).squeeze(-1) - self.gamma * alive * self.next_values(tensordict)

    def state_value(self, q: torch.Tensor) -> torch.Tensor:
        """The value ``V(s)`` this loss reads from ``Q(s, .)``: the soft value, ``[..., A] ->
        [...]`` (:meth:`soft_value`; the name the AVRIL losses share)."""
        return self.soft_value(q)

    def terms(self, tensordict: TensorDictBase) -> TensorDict:
        """The loss's terms per transition, before the reduction over the batch: a TensorDict of
        batch ``[B]`` with the ``loss_*`` entries of :meth:`forward` and the diagnostics
        (detached). :meth:`forward` is their mean (``reduction="sum"``: the losses' sum)."""
        td, q, action, r, v_next = self._parts(tensordict)
        v = self.soft_value(q)
        out = {
            "loss_expert": -r,
            "loss_value": v - self.gamma * v_next,
            "loss_chi2": self.chi2_weight * r.pow(2),
        }
        if self.policy_distillation:
            strategy = td.get(self.tensor_keys.action_value_strategy)
            out["loss_policy_distillation"] = self.beta * strategy.pow(2).mean(-1)
        with torch.no_grad():
            log_pi = torch.log_softmax(self.inverse_temperature * q, dim=-1)
            out["reward_mean"] = r.detach()
            out["soft_value"] = v.detach()
            out["policy_nll"] = -log_pi.gather(-1, action).squeeze(-1)
            out["policy_accuracy"] = (q.argmax(-1) == action.squeeze(-1)).float()
        return TensorDict(out, batch_size=q.shape[:1])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The IQ-Learn loss on a batch of demonstrated transitions (batch ``[B]``)."""
        return reduce_terms(self.terms(tensordict), self._reduce)
