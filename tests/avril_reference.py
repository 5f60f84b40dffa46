"""The oracle for :class:`~droid_rl.objectives.AVRILLoss` and
:class:`~droid_rl.objectives.DROIDLoss` (docs/method.md#avril, #droid).

A plain, readable version of the same losses: each network, through its TensorDictModule, runs at
the state and at every next state (a terminal one is masked afterwards), at every action; every
term is then gathered at the actions it reads and written from docs/method.md's formulas. The
loss reads each network only where a term needs it and skips terminal next states (docs/speed.md);
the tests hold it to this version on the same batch and the same weights, losses and gradients
alike.

The ensemble layers run with the kernels they ran with before the loss read only what each term
needs (:func:`~droid_rl.modules.ensemble.reference_kernels`), so this is also the reference step
that ``benchmarks/mars_step.py`` times. There it runs with ``skip_terminal=True``: under the
terminal mask the value network sees the non-terminal next states only, as the losses ran before
the fast path (``benchmarks/terminal_skip.py``), so that its reference step stays the one
docs/speed.md's figures were measured against.

``ReferenceAVRILLoss(loss)`` runs on ``loss``'s own parameters: its ``parameters()`` are
``loss.parameters()``, in the same order.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from droid_rl.modules.ensemble import reference_kernels
from droid_rl.modules.heads import LOG_STD_BOUND
from droid_rl.objectives import AVRILLoss, DROIDLoss
from droid_rl.objectives.avril import AT_BOUND_MARGIN, next_key


def _outputs(loss: AVRILLoss, tensordict: TensorDictBase,
             skip_terminal: bool) -> tuple[TensorDict, torch.Tensor]:
    """Both networks at the state, and ``Q(s', .) [B, A]`` from the value network at every next
    state (the demonstrator copied in from the root), every action. ``skip_terminal`` (with the
    terminal mask on): at the non-terminal next states only, 0 at the others."""
    keys = loss.tensor_keys
    with reference_kernels(loss):
        at_s = tensordict.clone(False)
        loss.reward_network(at_s)
        loss.value_network(at_s)
        at_next = tensordict["next"].clone(False)
        if keys.demonstrator in tensordict.keys(include_nested=True):
            at_next.set(keys.demonstrator, tensordict[keys.demonstrator])
        if not (skip_terminal and loss.terminal_mask):
            return at_s, loss.value_network(at_next)[keys.action_value]
        live = ~tensordict[next_key(keys.terminated)].reshape(-1).bool()
        q_next = at_s[keys.action_value].new_zeros(at_s[keys.action_value].shape)
        if bool(live.any()):
            q_live = loss.value_network(at_next[live])[keys.action_value]
            q_next = q_next.index_copy(0, live.nonzero().squeeze(-1), q_live)
        return at_s, q_next


def reference_terms(loss: AVRILLoss, tensordict: TensorDictBase, *,
                    skip_terminal: bool = False) -> TensorDict:
    """``loss.terms(tensordict)``, computed the plain way: batch ``[B]``."""
    keys = loss.tensor_keys
    at_s, q_next = _outputs(loss, tensordict, skip_terminal)
    a = tensordict[keys.action].long().reshape(-1, 1)
    a_next = tensordict[next_key(keys.action)].long().reshape(-1, 1)
    terminated = tensordict[next_key(keys.terminated)].reshape(-1).float()
    beta, gamma = loss.inverse_temperature, loss.gamma

    def at_a(x: torch.Tensor) -> torch.Tensor:  # [B, A] -> [B] at the demonstrated action
        return x.gather(-1, a).squeeze(-1)

    q = at_s[keys.action_value]  # [B, A]
    mu, log_sigma = at_s[keys.reward_mean], at_s[keys.reward_log_std]  # [B, A]

    # policy: - log softmax(beta Q(s, .))[a]
    policy = -at_a(torch.log_softmax(beta * q, dim=-1))

    # KL(N(mu, sigma^2) || N(0, 1)) = (mu^2 + sigma^2 - 1) / 2 - log sigma, at every action
    kl_each = 0.5 * (mu ** 2 + torch.exp(log_sigma) ** 2 - 1.0) - log_sigma
    if not loss.kl_all_actions:
        kl = at_a(kl_each)
    elif loss.kl_action_reduction == "mean":
        kl = kl_each.mean(-1)
    elif loss.kl_action_reduction == "sum":
        kl = kl_each.sum(-1)
    else:  # anchored: AVRIL's own KL at a, plus the mean over every action
        kl = at_a(kl_each) + kl_each.mean(-1)

    # V(s')
    if loss.next_action == "demonstrated":
        v_next = q_next.gather(-1, a_next).squeeze(-1)
    elif loss.next_action == "expected":
        v_next = (torch.softmax(beta * q_next, dim=-1) * q_next).sum(-1)
    else:  # soft
        v_next = torch.logsumexp(beta * q_next, dim=-1) / beta
    if loss.next_value_gradient == "detached":
        v_next = v_next.detach()
    not_terminal = 1.0 - terminated if loss.terminal_mask else torch.ones_like(terminated)

    # td = Q(s, a) - gamma (1 - terminated) V(s');  Bellman: - lambda log N(td; mu(s,a), sigma(s,a))
    td = at_a(q) - gamma * not_terminal.to(v_next.dtype) * v_next
    mu_a, log_sigma_a = at_a(mu), at_a(log_sigma)
    log_density = (-0.5 * ((td - mu_a) / torch.exp(log_sigma_a)) ** 2 - log_sigma_a
                   - 0.5 * math.log(2 * math.pi))
    out = {"loss_policy": policy, "loss_kl": kl, "loss_bellman": -loss.lmbda * log_density}

    # DROID's regularisers: the strategy parts squared, averaged over every action
    if isinstance(loss, DROIDLoss) and loss.reward_distillation:
        out["loss_reward_distillation"] = (
            loss.alpha * at_s[keys.reward_strategy_mean].pow(2).mean(-1))
    if isinstance(loss, DROIDLoss) and loss.policy_distillation:
        out["loss_policy_distillation"] = (
            loss.beta * at_s[keys.action_value_strategy].pow(2).mean(-1))

    out.update({
        "reward_mean": mu_a.detach(),
        "reward_log_std": log_sigma_a.detach(),
        "reward_log_std_at_bound": (log_sigma_a.detach() <= AT_BOUND_MARGIN - LOG_STD_BOUND
                                    ).to(log_sigma_a.dtype),
        "policy_accuracy": (q.argmax(-1) == a.squeeze(-1)).float(),
        "td_mean": td.detach(),
    })
    return TensorDict(out, batch_size=a.shape[:1])


def reference_avril(loss: AVRILLoss, tensordict: TensorDictBase, *,
                    skip_terminal: bool = False) -> TensorDict:
    """``loss(tensordict)``'s outputs, computed the plain way: the losses reduced over the batch
    as ``loss.reduction`` says, the diagnostics averaged."""
    terms = reference_terms(loss, tensordict, skip_terminal=skip_terminal)
    reduce = torch.mean if loss.reduction == "mean" else torch.sum
    return TensorDict({k: reduce(v) if k.startswith("loss_") else v.mean()
                       for k, v in terms.items()}, batch_size=[])


class ReferenceAVRILLoss(nn.Module):
    """:func:`reference_avril` as a module on ``loss``'s parameters (``forward(tensordict)``)."""

    def __init__(self, loss: AVRILLoss, *, skip_terminal: bool = False) -> None:
        super().__init__()
        self.loss, self.skip_terminal = loss, skip_terminal

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        return reference_avril(self.loss, tensordict, skip_terminal=self.skip_terminal)


class _Opaque(nn.Module):
    """A module the loss cannot call at given actions: it calls ``head`` at every action."""

    def __init__(self, head: nn.Module) -> None:
        super().__init__()
        self.head = head

    def forward(self, *inputs: torch.Tensor):
        return self.head(*inputs)


def opaque_networks(loss: AVRILLoss) -> AVRILLoss:
    """``loss`` with its two networks behind modules that take no ``action=``: the same function
    on the same parameters (in the same order), which the loss then evaluates at every action and
    reads where its terms need it (its path for any TensorDictModule)."""
    reward, value = loss.reward_network, loss.value_network
    loss.reward_network = TensorDictModule(_Opaque(reward.module), in_keys=reward.in_keys,
                                           out_keys=reward.out_keys)
    loss.value_network = TensorDictModule(_Opaque(value.module), in_keys=value.in_keys,
                                          out_keys=value.out_keys)
    return loss
