"""AVRIL (Chan & van der Schaar, ICLR 2021) as a TorchRL loss, with DROID's two enhancements.

Per demonstrated transition ``(s, a, s', a', terminated)`` (docs/method.md#avril)::

    L = - log softmax(beta * Q(s, .))[a]                        # loss_policy
        + KL(q(R(s, a)) || N(0, 1))                             # loss_kl
        - lambda * log N(td ; mu(s, a), sigma(s, a))            # loss_bellman
    td = Q(s, a) - gamma * (1 - terminated) * V(s')

with ``V(s') = Q(s', a')`` for the demonstrated next action (reference AVRIL: ``gamma = 1``, no
terminal mask), ``V(s') = sum_b pi(b | s') Q(s', b)`` ("expected") or the soft value
``V(s') = (1 / beta) logsumexp_b beta Q(s', b)`` ("soft": the exact identity
``R = Q - gamma V(s')`` of a soft-optimal, maximum-entropy demonstrator; it exceeds the expected
value by the policy's entropy over ``beta`` and tends to ``max_b Q(s', b)`` as ``beta`` grows).

Enhancement 1 adds the KL at every action of the demonstrated state, averaged over the actions, to
AVRIL's own KL at the demonstrated action ("anchored", docs/method.md#avril). Enhancement 2 —
which the supplement names but does not define — is droid-rl's interpretation: the discounted,
terminal-aware, policy-expected target
``td = Q(s,a) - gamma (1 - terminated) E_{a'~pi}[Q(s',a')]``, gamma 0.99, i.e. the Bellman identity
the supplement writes for AVRIL with terminal states handled. The three parts (``gamma``,
``terminal_mask``, ``next_action``) can be set one by one, and ``next_value_gradient`` says whether
the Bellman term's gradient flows through ``V(s')``.

The identity the Bellman term fits also makes ``Q`` a reward of its own, the Q-implied reward
``r_Q(s, a, s') = Q(s, a) - gamma (1 - terminated) V(s')`` (:meth:`AVRILLoss.q_reward`,
docs/method.md "The Q-implied reward r_Q"): a terminal next state has the value 0 there whatever
``terminal_mask``, since r_Q is a reward for the real, episodic environment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import LossModule

from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.modules.ensemble import host_checks
from droid_rl.modules.heads import LOG_STD_BOUND, PerActionNet, QHead, RewardHead
from droid_rl.validation import removed_keywords

__all__ = [
    "AT_BOUND_MARGIN",
    "AVRIL_LOSS_KEYS",
    "KL_ACTION_REDUCTIONS",
    "NEXT_VALUE_GRADIENTS",
    "AVRILLoss",
    "gaussian_kl_to_standard_normal",
    "next_key",
    "takes_actions",
]

#: The loss entries every AVRIL-type loss returns (summed by trainers).
AVRIL_LOSS_KEYS = ("loss_policy", "loss_kl", "loss_bellman")
#: How Enhancement 1 combines the per-action KLs (docs/method.md#avril): ``"anchored"``
#: (AVRIL's KL at the demonstrated action plus the mean over every action), ``"mean"`` (the mean
#: alone) or ``"sum"``.
KL_ACTION_REDUCTIONS = ("anchored", "mean", "sum")
#: Whether the Bellman term's gradient flows through the next value ``V(s')`` (``"through"``, as
#: in the reference AVRIL, whose TD term differentiates through both Q values) or stops there
#: (``"detached"``, the semi-gradient of TD learning; docs/method.md#avril).
NEXT_VALUE_GRADIENTS = ("through", "detached")
#: A demonstrated pair's reward log-std counts as at its bound within this margin of
#: ``-LOG_STD_BOUND`` (the ``reward_log_std_at_bound`` diagnostic,
#: docs/method.md#the-posterior-diagnostic).
AT_BOUND_MARGIN = 0.1

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def next_key(key: NestedKey) -> tuple:
    """The ``("next", ...)`` twin of a key."""
    return ("next", key) if isinstance(key, str) else ("next", *key)


def gaussian_kl_to_standard_normal(mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """``KL(N(mean, exp(log_std)^2) || N(0, 1))``, elementwise."""
    return 0.5 * (mean.pow(2) + torch.exp(2 * log_std) - 1.0) - log_std


def takes_actions(network: TensorDictModule) -> bool:
    """Whether the loss can call ``network``'s module at given actions (``action=`` ``[B, K]``):
    a :class:`~droid_rl.modules.RewardHead` or :class:`~droid_rl.modules.QHead` whose parts are
    :class:`~droid_rl.modules.PerActionNet` s. Its in-keys are the head's positional inputs
    (observation, demonstrator and, for per-action features, the features), as
    :func:`~droid_rl.modules.reward_module` and :func:`~droid_rl.modules.value_module` set them."""
    head = network.module
    if not isinstance(head, (RewardHead, QHead)):
        return False
    return all(p is None or isinstance(p, PerActionNet) for p in (head.members, head.task))


@dataclass
class _Reads:
    """What the AVRIL terms read from the networks on a batch ``[B]`` (``A`` actions)."""

    q: torch.Tensor  # Q(s, .) [B, A]
    values: dict  # the value network's outputs at s by unravelled key, [B, A] each
    mean_a: torch.Tensor  # posterior mean at the demonstrated pair [B]
    log_std_a: torch.Tensor  # posterior log-std at the demonstrated pair [B]
    kl: torch.Tensor  # the KL term [B]
    reward_strategy: torch.Tensor | None  # the strategy reward mean [B, A], when asked for
    v_next: torch.Tensor  # V(s') [B], 0 at skipped terminal rows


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
        kl_action_reduction: how Enhancement 1 combines the per-action KLs (one of
            :data:`KL_ACTION_REDUCTIONS`): ``"anchored"`` (the default,
            docs/method.md#avril): ``KL(s, a) + (1 / A) sum_b KL(s, b)``, AVRIL's own KL at
            the demonstrated action at weight 1 plus the mean over every action; ``"mean"``:
            ``(1 / A) sum_b KL(s, b)`` alone, which leaves the demonstrated pair's KL at weight
            ``1 / A`` and lets its posterior collapse to the log-std bound; ``"sum"``: ``A`` times
            the mean (at Mars's 4096 actions hundreds of times the policy NLL).
        enhancement_2: shorthand setting ``gamma=0.99``, ``terminal_mask=True``,
            ``next_action="expected"``; ``False`` sets the reference ``gamma=1``, no mask,
            ``"demonstrated"``. Explicit values of the three parts override it.
        gamma: discount of the Bellman target.
        terminal_mask: no bootstrapping from terminal next states in the training loss's
            Bellman target (:meth:`q_reward` gives them the value 0 either way).
        next_action: ``"demonstrated"`` (``Q(s', a')``), ``"expected"`` (``E_pi[Q(s', .)]``) or
            ``"soft"`` (the soft value ``(1 / beta) logsumexp_b beta Q(s', b)``, the value of a
            maximum-entropy demonstrator; it tends to ``max_b Q(s', b)`` as ``beta`` grows).
        next_value_gradient: ``"through"`` (default, the reference AVRIL) lets the Bellman term's
            gradient flow into the value network through ``V(s')`` as well as ``Q(s, a)``;
            ``"detached"`` treats ``V(s')`` as a constant target (the semi-gradient of TD
            learning). The policy term is the same either way.
        lmbda: weight ``lambda`` of the Bellman-consistency term (Table 1: 1).
        inverse_temperature: ``beta`` of the Boltzmann policy ``softmax(beta * Q)`` (1).
        reduction: ``"mean"`` (default) or ``"sum"`` over the batch.

    Each network runs only at the actions its terms read (docs/speed.md "What each term reads")
    when it takes ``action=`` (:func:`takes_actions`: a :class:`~droid_rl.modules.RewardHead` /
    :class:`~droid_rl.modules.QHead` of :class:`~droid_rl.modules.PerActionNet` parts, as
    :func:`~droid_rl.modules.reward_module` and :func:`~droid_rl.modules.value_module` wrap them);
    any other TensorDictModule writing the same keys runs at every action, and the terms read its
    outputs where they need them. ``tests/avril_reference.py`` is the plain version the tests hold
    the loss to: every network at every action, the terms written from docs/method.md.

    Input keys (see ``docs/schema.md``): ``action``, ``("next", "action")``,
    ``("next", "terminated")``, ``demonstrator`` and the networks' ``in_keys`` at the state and, under
    ``"next"``, at the next state.

    Output: ``loss_policy``, ``loss_kl``, ``loss_bellman`` and the diagnostics ``reward_mean``
    (posterior mean at the demonstrated pairs), ``reward_log_std`` (the posterior's mean log-std at
    the demonstrated pairs), ``reward_log_std_at_bound`` (the share of demonstrated pairs whose
    log-std lies within :data:`AT_BOUND_MARGIN` of the reward head's lower bound
    ``-LOG_STD_BOUND``: a posterior collapsed onto it, docs/method.md#the-posterior-diagnostic),
    ``policy_accuracy`` (share of demonstrated actions that are the policy's argmax) and
    ``td_mean``.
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

    @removed_keywords(fast="leaving it out: one path remains, the former fast=True")
    def __init__(
        self,
        reward_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        kl_all_actions: bool = False,
        kl_action_reduction: str = "anchored",
        enhancement_2: bool = False,
        gamma: float | None = None,
        terminal_mask: bool | None = None,
        next_action: str | None = None,
        next_value_gradient: str = "through",
        lmbda: float = 1.0,
        inverse_temperature: float = 1.0,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        self.reward_network = reward_network
        self.value_network = value_network
        self.kl_all_actions = bool(kl_all_actions)
        if kl_action_reduction not in KL_ACTION_REDUCTIONS:
            raise ConfigError(f"kl_action_reduction: expected one of {KL_ACTION_REDUCTIONS}, got "
                              f"{kl_action_reduction!r}")
        self.kl_action_reduction = kl_action_reduction
        self.gamma = float(gamma if gamma is not None else (0.99 if enhancement_2 else 1.0))
        self.terminal_mask = bool(terminal_mask if terminal_mask is not None else enhancement_2)
        self.next_action = next_action or ("expected" if enhancement_2 else "demonstrated")
        if self.next_action not in ("demonstrated", "expected", "soft"):
            raise ConfigError(
                f"next_action: expected 'demonstrated', 'expected' or 'soft', got {next_action!r}")
        if next_value_gradient not in NEXT_VALUE_GRADIENTS:
            raise ConfigError(f"next_value_gradient: expected one of {NEXT_VALUE_GRADIENTS}, got "
                              f"{next_value_gradient!r}")
        self.next_value_gradient = next_value_gradient
        if not float(inverse_temperature) > 0:
            raise ConfigError(
                f"inverse_temperature: expected a number > 0, got {inverse_temperature!r}")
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

    def _run(self, network: TensorDictModule, tensordict: TensorDictBase, *,
             at_next: bool = False, rows: torch.Tensor | None = None,
             action: torch.Tensor | None = None) -> dict:
        """``network``'s outputs by (unravelled) out-key, at the state or, ``at_next``, at the next
        state (the demonstrator read at the root), on the batch rows ``rows`` (a bool ``[B]``
        selection; every row for ``None``): each ``[L, A]``, or ``[L, K]`` at ``action [L, K]``.

        A head that takes ``action=`` (:func:`takes_actions`) runs at those actions only; any
        other module runs at every action and its outputs are gathered there (the same function).
        """
        demo = self.tensor_keys.demonstrator
        inputs = [tensordict[next_key(k) if at_next and k != demo else k]
                  for k in network.in_keys]
        if rows is not None:  # index the inputs only, not the whole batch
            inputs = [t[rows] for t in inputs]
        if takes_actions(network):
            args = inputs + [None] * (3 - len(inputs))  # vector input: no action features
            outputs = network.module(*args) if action is None else network.module(*args, action)
        else:
            td = TensorDict(batch_size=inputs[0].shape[:1])
            for k, t in zip(network.in_keys, inputs):
                td.set(k, t)
            td = network(td)
            outputs = [td[k] for k in network.out_keys]
            if action is not None:
                outputs = [t.gather(-1, action) for t in outputs]
        return {unravel_key(k): t for k, t in zip(network.out_keys, outputs)}

    def _live_rows(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``[B]`` bool: the non-terminal next states, when the terminal mask is on and some are
        terminal; ``None`` when every next state is evaluated.

        A terminal next state's value is multiplied by 0, so the value network skips those rows
        (on Mars half of them, each 4096 actions wide). Skipping them (a data-dependent shape)
        happens only where reading the mask is free (eager, CPU:
        :func:`~droid_rl.modules.ensemble.host_checks`); elsewhere every row is evaluated and the
        mask multiplies the terminal values by 0, which gives the same loss.
        """
        if not self.terminal_mask:
            return None
        mask = ~tensordict[next_key(self.tensor_keys.terminated)].reshape(-1).bool()
        if not host_checks(mask) or bool(mask.all()):
            return None
        return mask

    def _evaluate(self, tensordict: TensorDictBase,
                  reward_strategy: NestedKey | None = None) -> _Reads:
        """What the terms read from the two networks on a batch ``[B]``, each network at the
        actions those terms need (docs/speed.md "What each term reads"):

        - ``Q(s, .)`` at every action (the policy likelihood normalises over them);
        - the reward posterior at every action with Enhancement 1, otherwise at the demonstrated
          action, and the strategy mean ``reward_strategy`` (a key; ``None``: not read) at every
          action (the reward-distillation regulariser reads it there);
        - ``Q(s', .)`` at the demonstrated next action for ``next_action="demonstrated"``, at every
          action for the expected and soft values, and on the live rows only
          (:meth:`_live_rows`).
        """
        keys = self.tensor_keys
        action = tensordict[keys.action].long().reshape(-1, 1)
        batch = action.shape[0]
        values = self._run(self.value_network, tensordict)
        q = values[unravel_key(keys.action_value)]
        mean_a, log_std_a, kl, strategy = self._posterior(tensordict, action, reward_strategy)

        live = self._live_rows(tensordict)
        next_action = tensordict[next_key(keys.action)].long().reshape(-1, 1)
        if live is not None:
            next_action = next_action[live]
        if next_action.shape[0] == 0:  # every next state is terminal
            v_next = q.new_zeros(batch)
        else:
            value_key = unravel_key(keys.action_value)
            if self.next_action == "demonstrated":
                v_next = self._run(self.value_network, tensordict, at_next=True, rows=live,
                                   action=next_action)[value_key].squeeze(-1)
            else:
                v_next = self._next_value(
                    self._run(self.value_network, tensordict, at_next=True, rows=live)[value_key])
            if live is not None:  # back to [B], 0 at the terminal rows (as the mask makes them)
                v_next = v_next.new_zeros(batch).index_copy(0, live.nonzero().squeeze(-1), v_next)
        return _Reads(q, values, mean_a, log_std_a, kl, strategy, v_next)

    def _posterior(self, tensordict: TensorDictBase, action: torch.Tensor,
                   strategy_key: NestedKey | None):
        """``(mean [B], log_std [B])`` at the demonstrated action ``[B, 1]``, the KL ``[B]``, and
        the strategy mean ``[B, A]`` under ``strategy_key`` (``None`` when not asked for)."""
        keys = self.tensor_keys
        network = self.reward_network
        if self.kl_all_actions or (strategy_key is not None and not takes_actions(network)):
            out = self._run(network, tensordict)
            mean, log_std = out[unravel_key(keys.reward_mean)], out[unravel_key(keys.reward_log_std)]
            mean_a = mean.gather(-1, action).squeeze(-1)
            log_std_a = log_std.gather(-1, action).squeeze(-1)
            strategy = None if strategy_key is None else out[unravel_key(strategy_key)]
            if self.kl_all_actions:
                return mean_a, log_std_a, self._kl_all(mean, log_std, mean_a, log_std_a), strategy
        elif strategy_key is not None:  # the task part at one action, the strategy everywhere
            inputs = [tensordict[k] for k in network.in_keys]
            mean_a, log_std_a, strategy = network.module.at_action_with_strategy(
                *inputs, *[None] * (3 - len(inputs)), action.squeeze(-1))
        else:
            out = self._run(network, tensordict, action=action)
            mean_a = out[unravel_key(keys.reward_mean)].squeeze(-1)
            log_std_a = out[unravel_key(keys.reward_log_std)].squeeze(-1)
            strategy = None
        return mean_a, log_std_a, gaussian_kl_to_standard_normal(mean_a, log_std_a), strategy

    def _kl_all(self, mean: torch.Tensor, log_std: torch.Tensor, mean_a: torch.Tensor,
                log_std_a: torch.Tensor) -> torch.Tensor:
        """Enhancement 1's KL ``[B]`` from the posterior at every action (``[B, A]``) and at the
        demonstrated one (``[B]``): summed, averaged, or averaged plus AVRIL's own KL at the
        demonstrated action ("anchored": its ``-log sigma`` keeps cancelling the Bellman term's
        ``+log sigma``, docs/method.md#avril)."""
        kl = gaussian_kl_to_standard_normal(mean, log_std)
        if self.kl_action_reduction == "sum":
            return kl.sum(-1)
        if self.kl_action_reduction == "mean":
            return kl.mean(-1)
        return gaussian_kl_to_standard_normal(mean_a, log_std_a) + kl.mean(-1)

    def _next_value(self, q_next: torch.Tensor) -> torch.Tensor:
        """``V(s') [...]`` from ``Q(s', .) [..., A]``: the soft maximum
        ``(1 / beta) logsumexp_b beta Q(s', b)`` for ``next_action="soft"``, otherwise the policy's
        expectation ``sum_b softmax(beta Q(s', .))_b Q(s', b)`` (for ``"demonstrated"`` too: the
        value of the policy whose draw the demonstrated next action is, see :meth:`q_reward`)."""
        beta = self.inverse_temperature
        if self.next_action == "soft":
            return torch.logsumexp(beta * q_next, dim=-1) / beta
        pi_next = torch.softmax(beta * q_next, dim=-1)
        return (pi_next * q_next).sum(-1)

    def state_value(self, q: torch.Tensor) -> torch.Tensor:
        """The value ``V(s)`` this loss reads from ``Q(s, .)``: ``[..., A] -> [...]`` (the units of
        ``Q``): the soft value for ``next_action="soft"``, the policy's expectation
        ``E_{b ~ softmax(beta Q(s, .))} Q(s, b)`` otherwise (``"demonstrated"`` included,
        :meth:`q_reward`)."""
        return self._next_value(q)

    def _non_terminal_rows(self, not_terminal: torch.Tensor) -> torch.Tensor | None:
        """``not_terminal [B]`` (bool) as the rows to evaluate ``V(s')`` on, for :meth:`q_reward`:
        ``None`` (every row) where reading it is not free (not eager CPU,
        :func:`~droid_rl.modules.ensemble.host_checks`) or where no next state is terminal.
        Unlike :meth:`_live_rows` (the training loss's) it does not depend on the terminal mask:
        ``r_Q`` always gives a terminal next state the value 0."""
        if not host_checks(not_terminal) or bool(not_terminal.all()):
            return None
        return not_terminal

    def q_reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The reward the Q network implies through the Bellman identity this loss trains,
        ``r_Q(s, a, s') = Q(s, a) - gamma (1 - d) V(s')``, ``[B]`` (docs/method.md,
        "The Q-implied reward r_Q"), with ``d = ("next", "terminated")``.

        ``gamma`` and ``V`` are the loss's own (:meth:`state_value`); a terminal next state has
        the value 0 whatever the loss's ``terminal_mask``. ``r_Q`` is a reward for the real,
        episodic environment, where nothing follows a terminal state: with ``V(terminal) = 0``
        the value of the policy ``softmax(beta Q)`` under ``r_Q`` there is ``Q`` itself (the
        Bellman identity telescopes along every path up to its terminal step), which is what
        makes ``r_Q`` the reward ``Q`` implies. Bootstrapping from a terminal state, as the
        training without the mask does (AVRIL Batch, AVRIL Single, MSRD, Ablations 1 and 3),
        would give a reward whose value in that environment is not ``Q``. The training loss
        itself is unchanged.

        With ``next_action="demonstrated"`` (AVRIL Batch, AVRIL Single, MSRD) ``V(s')`` is the
        policy's expectation ``E_{a' ~ softmax(beta Q(s', .))} Q(s', a')``, not ``Q`` at the
        recorded next action: a reward is a function of ``(s, a, s')`` alone, and the
        demonstrated next action is a draw from the very policy ``softmax(beta Q)`` the loss
        fits, whose expected value is what that reading estimates.

        Args:
            tensordict: batch ``[B]`` of transitions with ``action`` (int64 ``[B]``),
                ``demonstrator``, the value network's in-keys (``observation``, and
                ``action_features [B, A, F]`` for per-action features) at the state and under
                ``"next"``, and ``("next", "terminated")``. The demonstrated next action is not
                read.

        Returns:
            ``r_Q [B]``, in the units of ``Q``. Gradients flow as through any forward pass (wrap
            the call in ``torch.no_grad()`` to read it).

        Raises:
            DroidInputError: a key it reads is missing.
        """
        keys = self.tensor_keys
        needed = [keys.action, keys.demonstrator] + [
            k for k in self.value_network.in_keys if k != keys.demonstrator]
        needed += [next_key(k) for k in self.value_network.in_keys if k != keys.demonstrator]
        needed.append(next_key(keys.terminated))
        present = set(tensordict.keys(include_nested=True))
        for k in needed:
            if unravel_key(k) not in present:
                name = k if isinstance(k, str) else "/".join(k)
                raise DroidInputError(f"{name}: missing; the Q-implied reward "
                                      "Q(s, a) - gamma (1 - terminated) V(s') reads it")
        action = tensordict[keys.action].long().reshape(-1, 1)
        batch = action.shape[0]
        value_key = unravel_key(keys.action_value)
        q_a = self._run(self.value_network, tensordict)[value_key].gather(-1, action).squeeze(-1)
        not_terminal = ~tensordict[next_key(keys.terminated)].reshape(-1).bool()
        live = self._non_terminal_rows(not_terminal)
        if live is not None and not bool(live.any()):  # every next state is terminal
            return q_a
        v_next = self._next_value(
            self._run(self.value_network, tensordict, at_next=True, rows=live)[value_key])
        if live is not None:  # back to [B], 0 at the terminal rows
            v_next = v_next.new_zeros(batch).index_copy(0, live.nonzero().squeeze(-1), v_next)
        else:  # where the rows could not be skipped (or none is terminal)
            v_next = v_next * not_terminal.to(v_next.dtype)
        return q_a - self.gamma * v_next

    def _terms(self, tensordict: TensorDictBase, reads: _Reads):
        """The AVRIL losses and diagnostics per transition (two dicts of ``[B]`` tensors) from
        what :meth:`_evaluate` read."""
        keys = self.tensor_keys
        q, mean_a, log_std_a, v_next = reads.q, reads.mean_a, reads.log_std_a, reads.v_next
        action = tensordict[keys.action].long().reshape(-1, 1)
        log_pi = torch.log_softmax(self.inverse_temperature * q, dim=-1)
        nll = -log_pi.gather(-1, action).squeeze(-1)
        if self.next_value_gradient == "detached":
            v_next = v_next.detach()
        if self.terminal_mask:
            not_terminal = (~tensordict[next_key(keys.terminated)].reshape(-1)).to(v_next.dtype)
            v_next = v_next * not_terminal
        td_err = q.gather(-1, action).squeeze(-1) - self.gamma * v_next
        # -log N(td; mu, sigma)
        bellman = _HALF_LOG_2PI + log_std_a + 0.5 * ((td_err - mean_a) * torch.exp(-log_std_a)).pow(2)

        losses = {"policy": nll, "kl": reads.kl, "bellman": self.lmbda * bellman}
        diagnostics = {
            "reward_mean": mean_a.detach(),
            "reward_log_std": log_std_a.detach(),
            "reward_log_std_at_bound": (log_std_a.detach()
                                        <= AT_BOUND_MARGIN - LOG_STD_BOUND).to(log_std_a.dtype),
            "policy_accuracy": (q.argmax(-1) == action.squeeze(-1)).float(),
            "td_mean": td_err.detach(),
        }
        return losses, diagnostics

    def _per_transition(self, tensordict: TensorDictBase):
        """The losses and diagnostics per transition, two dicts of ``[B]`` tensors."""
        return self._terms(tensordict, self._evaluate(tensordict))

    def terms(self, tensordict: TensorDictBase) -> TensorDict:
        """The loss's terms per transition, before the reduction over the batch.

        Returns:
            a TensorDict of batch ``[B]`` with the ``loss_*`` entries of :meth:`forward` (here
            ``loss_policy``, ``loss_kl``, ``loss_bellman``, ``lmbda`` included) and the
            diagnostics (detached). :meth:`forward` is their mean over the batch
            (``reduction="sum"``: their sum; the diagnostics are always means).
        """
        losses, diagnostics = self._per_transition(tensordict)
        out = {f"loss_{k}": v for k, v in losses.items()}
        out.update({k: v.detach() for k, v in diagnostics.items()})
        return TensorDict(out, batch_size=losses["policy"].shape[:1])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the AVRIL loss on a batch of demonstrated transitions (batch ``[B]``)."""
        return self._output(*self._per_transition(tensordict))

    def _output(self, losses: dict[str, torch.Tensor], diagnostics: dict[str, torch.Tensor]) -> TensorDict:
        out = {f"loss_{k}": self._reduce(v) for k, v in losses.items()}
        out.update({k: v.mean().detach() for k, v in diagnostics.items()})
        return TensorDict(out, batch_size=[])
