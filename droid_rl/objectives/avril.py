"""AVRIL (Chan & van der Schaar, ICLR 2021) as a TorchRL loss, with DROID's two enhancements.

Per demonstrated transition ``(s, a, s', a', terminated)`` (docs/method.md#avril)::

    L = - log softmax(beta * Q(s, .))[a]                        # loss_policy
        + KL(q(R(s, a)) || N(0, 1))                             # loss_kl
        - lambda * log N(td ; mu(s, a), sigma(s, a))            # loss_bellman
    td = Q(s, a) - gamma * (1 - terminated) * V(s')

with ``V(s') = Q(s', a')`` for the demonstrated next action (reference AVRIL: ``gamma = 1``, no
terminal mask) or ``V(s') = sum_b pi(b | s') Q(s', b)`` ("expected").

Enhancement 1 applies the KL to every action at the demonstrated state, averaged over the actions. Enhancement 2 — which the
supplement names but does not define — is droid-rl's interpretation: the discounted, terminal-aware,
policy-expected target ``td = Q(s,a) - gamma (1 - terminated) E_{a'~pi}[Q(s',a')]``, gamma 0.99,
i.e. the Bellman identity the supplement writes for AVRIL with terminal states handled. The three
parts (``gamma``, ``terminal_mask``, ``next_action``) can be set one by one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from droid_rl.errors import ConfigError

__all__ = ["AVRIL_LOSS_KEYS", "AVRILLoss", "gaussian_kl_to_standard_normal", "next_key"]

#: The loss entries every AVRIL-type loss returns (summed by trainers).
AVRIL_LOSS_KEYS = ("loss_policy", "loss_kl", "loss_bellman")

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def next_key(key: NestedKey) -> tuple:
    """The ``("next", ...)`` twin of a key."""
    return ("next", key) if isinstance(key, str) else ("next", *key)


def gaussian_kl_to_standard_normal(mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """``KL(N(mean, exp(log_std)^2) || N(0, 1))``, elementwise."""
    return 0.5 * (mean.pow(2) + torch.exp(2 * log_std) - 1.0) - log_std


class AVRILLoss(LossModule):
    """Approximate variational reward imitation learning, as a TorchRL :class:`LossModule`.

    Args:
        reward_network: a TensorDictModule writing ``reward_mean`` and ``reward_log_std``
            (``[B, A]``) from the observation (and demonstrator), e.g.
            :func:`droid_rl.modules.reward_module`.
        value_network: a TensorDictModule writing ``action_value`` (``[B, A]``), e.g.
            :func:`droid_rl.modules.value_module`. It is applied to the state and to the next state
            (the ``"next"`` sub-TensorDict, with the demonstrator id copied in).

    Keyword Args:
        kl_all_actions: Enhancement 1: KL on every action at the demonstrated state.
        kl_action_reduction: how Enhancement 1 combines the per-action KLs: ``"mean"`` (the
            default, docs/method.md#avril: the reference AVRIL's KL is a mean per transition, and the
            mean keeps the prior's weight independent of the action count) or ``"sum"`` (``A`` times
            the mean; at Mars's 4096 actions hundreds of times the policy NLL).
        enhancement_2: shorthand setting ``gamma=0.99``, ``terminal_mask=True``,
            ``next_action="expected"``; ``False`` sets the reference ``gamma=1``, no mask,
            ``"demonstrated"``. Explicit values of the three parts override it.
        gamma: discount of the Bellman target.
        terminal_mask: no bootstrapping from terminal next states.
        next_action: ``"demonstrated"`` (``Q(s', a')``) or ``"expected"`` (``E_pi[Q(s', .)]``).
        lmbda: weight ``lambda`` of the Bellman-consistency term (Table 1: 1).
        inverse_temperature: ``beta`` of the Boltzmann policy ``softmax(beta * Q)`` (1).
        reduction: ``"mean"`` (default) or ``"sum"`` over the batch.

    Input keys (see ``docs/schema.md``): ``action``, ``("next", "action")``,
    ``("next", "terminated")``, ``demonstrator`` and the networks' ``in_keys`` at the state and, under
    ``"next"``, at the next state.

    Output: ``loss_policy``, ``loss_kl``, ``loss_bellman`` and the diagnostics ``reward_mean``
    (posterior mean at the demonstrated pairs), ``reward_log_std``, ``policy_accuracy`` (share of
    demonstrated actions that are the policy's argmax) and ``td_mean``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable TensorDict keys (set with :meth:`set_keys`).

        Attributes:
            action: the demonstrated action ``a`` (int64 ``[B]``). Its ``("next", ...)`` twin is
                AVRIL's demonstrated next action ``a'``.
            terminated: ``("next", terminated)`` marks terminal next states.
            demonstrator: demonstrator id, copied to the next state for the value network.
            reward_mean, reward_log_std: written by the reward network.
            action_value: written by the value network.
        """

        action: NestedKey = "action"
        terminated: NestedKey = "terminated"
        demonstrator: NestedKey = "demonstrator"
        reward_mean: NestedKey = "reward_mean"
        reward_log_std: NestedKey = "reward_log_std"
        action_value: NestedKey = "action_value"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = list(AVRIL_LOSS_KEYS)

    reward_network: TensorDictModule
    value_network: TensorDictModule

    def __init__(
        self,
        reward_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        kl_all_actions: bool = False,
        kl_action_reduction: str = "mean",
        enhancement_2: bool = False,
        gamma: float | None = None,
        terminal_mask: bool | None = None,
        next_action: str | None = None,
        lmbda: float = 1.0,
        inverse_temperature: float = 1.0,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        self.reward_network = reward_network
        self.value_network = value_network
        self.kl_all_actions = bool(kl_all_actions)
        if kl_action_reduction not in ("sum", "mean"):
            raise ConfigError(f"kl_action_reduction: expected 'sum' or 'mean', got {kl_action_reduction!r}")
        self.kl_action_reduction = kl_action_reduction
        self.gamma = float(gamma if gamma is not None else (0.99 if enhancement_2 else 1.0))
        self.terminal_mask = bool(terminal_mask if terminal_mask is not None else enhancement_2)
        self.next_action = next_action or ("expected" if enhancement_2 else "demonstrated")
        if self.next_action not in ("demonstrated", "expected"):
            raise ConfigError(f"next_action: expected 'demonstrated' or 'expected', got {next_action!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ConfigError(f"gamma: expected a number in [0, 1], got {gamma!r}")
        if reduction not in ("mean", "sum"):
            raise ConfigError(f"reduction: expected 'mean' or 'sum', got {reduction!r}")
        self.lmbda, self.inverse_temperature, self.reduction = float(lmbda), float(inverse_temperature), reduction
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None  # recomputed from the new keys on next access

    @property
    def in_keys(self) -> list:
        if self._in_keys is None:
            keys = self.tensor_keys
            net_keys = set(self.reward_network.in_keys) | set(self.value_network.in_keys)
            next_keys = {next_key(k) for k in self.value_network.in_keys if k != keys.demonstrator}
            self._in_keys = sorted(
                {keys.action, next_key(keys.action), next_key(keys.terminated), keys.demonstrator}
                | net_keys | next_keys,
                key=str,
            )
        return self._in_keys

    def _reduce(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean() if self.reduction == "mean" else x.sum()

    def _next_tensordict(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = tensordict.get("next").clone(False)
        key = self.tensor_keys.demonstrator
        if key in tensordict.keys(include_nested=True):
            nxt.set(key, tensordict.get(key))
        return nxt

    def _evaluate(
        self, tensordict: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase, torch.Tensor | None]:
        """Run the networks at the state and the next state.

        Returns ``(td, nxt, live)``. With the terminal mask on, the value network runs only on the
        non-terminal next states (their values are multiplied by 0 otherwise): ``nxt`` then holds
        those rows and ``live`` ``[B]`` marks them; ``live`` is ``None`` when ``nxt`` has every row.
        On Mars half the next states are terminal and each is 4096 actions wide.
        """
        td = tensordict.clone(False)
        self.reward_network(td)
        self.value_network(td)
        nxt = self._next_tensordict(tensordict)
        live = None
        if self.terminal_mask:
            mask = ~tensordict.get(next_key(self.tensor_keys.terminated)).reshape(-1).bool()
            if not bool(mask.all()):
                live, nxt = mask, nxt[mask]
        if nxt.batch_size[0] > 0:
            self.value_network(nxt)
        return td, nxt, live

    def _avril_terms(self, td: TensorDictBase, nxt: TensorDictBase, live: torch.Tensor | None = None):
        """Per-sample AVRIL loss terms and diagnostics: two dicts of ``[B]`` tensors.

        ``nxt`` holds the next states marked by ``live`` (every row when ``None``), see ``_evaluate``.
        """
        keys = self.tensor_keys
        action = td.get(keys.action).long().reshape(-1, 1)
        q = td.get(keys.action_value)  # [B, A]
        mean, log_std = td.get(keys.reward_mean), td.get(keys.reward_log_std)

        log_pi = torch.log_softmax(self.inverse_temperature * q, dim=-1)
        nll = -log_pi.gather(-1, action).squeeze(-1)

        mean_a, log_std_a = mean.gather(-1, action).squeeze(-1), log_std.gather(-1, action).squeeze(-1)
        if self.kl_all_actions:
            kl = gaussian_kl_to_standard_normal(mean, log_std)
            kl = kl.sum(-1) if self.kl_action_reduction == "sum" else kl.mean(-1)
        else:
            kl = gaussian_kl_to_standard_normal(mean_a, log_std_a)

        if live is not None and nxt.batch_size[0] == 0:  # every next state is terminal
            v_next = q.new_zeros(q.shape[0])
        else:
            q_next = nxt.get(keys.action_value)
            if self.next_action == "demonstrated":
                next_action = td.get(next_key(keys.action)).long().reshape(-1, 1)
                if live is not None:
                    next_action = next_action[live]
                v_next = q_next.gather(-1, next_action).squeeze(-1)
            else:
                pi_next = torch.softmax(self.inverse_temperature * q_next, dim=-1)
                v_next = (pi_next * q_next).sum(-1)
            if live is not None:  # terminal rows: 0, as the mask below would make them
                v_next = v_next.new_zeros(q.shape[0]).index_copy(0, live.nonzero().squeeze(-1), v_next)
        if self.terminal_mask:
            not_terminal = (~td.get(next_key(keys.terminated)).reshape(-1)).to(v_next.dtype)
            v_next = v_next * not_terminal
        td_err = q.gather(-1, action).squeeze(-1) - self.gamma * v_next
        # -log N(td; mu, sigma)
        bellman = _HALF_LOG_2PI + log_std_a + 0.5 * ((td_err - mean_a) * torch.exp(-log_std_a)).pow(2)

        losses = {"policy": nll, "kl": kl, "bellman": self.lmbda * bellman}
        diagnostics = {
            "reward_mean": mean_a.detach(),
            "reward_log_std": log_std_a.detach(),
            "policy_accuracy": (q.argmax(-1) == action.squeeze(-1)).float(),
            "td_mean": td_err.detach(),
        }
        return losses, diagnostics

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the AVRIL loss on a batch of demonstrated transitions (batch ``[B]``)."""
        return self._output(*self._avril_terms(*self._evaluate(tensordict)))

    def _output(self, losses: dict[str, torch.Tensor], diagnostics: dict[str, torch.Tensor]) -> TensorDict:
        out = {f"loss_{k}": self._reduce(v) for k, v in losses.items()}
        out.update({k: v.mean().detach() for k, v in diagnostics.items()})
        return TensorDict(out, batch_size=[])
