"""The oracle for :class:`~droid_rl.objectives.cql.DistributionalCQLLoss` (docs/method.md#cql).

A plain, readable version of the same loss: every network at every action, through the TorchRL
actor (``value_network`` with the online or target parameters swapped in), every next state
evaluated (a terminal one is masked afterwards), the log-probabilities exponentiated for the
expected values. The loss reads only what each term needs (docs/speed.md); the tests hold it to
this version on the same batch and the same weights, losses and gradients alike.

``ReferenceCQLLoss(loss)`` runs on ``loss``'s own parameters: its ``parameters()`` are
``loss.parameters()``, in the same order.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives.utils import distance_loss

from droid_rl.objectives.cql import DistributionalCQLLoss, categorical_projection


def _action_values(loss: DistributionalCQLLoss, td: TensorDictBase, params) -> torch.Tensor:
    """The actor's ``action_value`` on ``td``: ``[B, n_atoms, A]`` log-probs or ``[B, A]`` Q."""
    with params.to_module(loss.value_network):
        return loss.value_network(td.select(*loss.value_network.in_keys).clone())["action_value"]


def reference_cql(loss: DistributionalCQLLoss, tensordict: TensorDictBase) -> TensorDict:
    """``loss(tensordict)``'s outputs, computed the plain way; writes the priority as it does."""
    keys = loss.tensor_keys
    action = tensordict[keys.action].reshape(-1).long()
    reward = tensordict["next", keys.reward].reshape(-1)
    not_terminal = (~tensordict["next", keys.terminated].reshape(-1).bool()).to(reward.dtype)
    rows = torch.arange(action.shape[0], device=action.device)
    online = _action_values(loss, tensordict, loss.value_network_params)
    with torch.no_grad():
        target_av = _action_values(loss, tensordict["next"], loss.target_value_network_params)
        double = loss.double and loss.delay_value
        pick_av = target_av
        if double:
            pick_av = _action_values(loss, tensordict["next"], loss.value_network_params)

        if loss.distributional:
            z = loss.support
            picked = (pick_av.exp().transpose(-1, -2) @ z).argmax(-1)
            next_probs = target_av.exp().transpose(-1, -2)[rows, picked]  # [B, n_atoms]
            target = categorical_projection(next_probs, reward, not_terminal, loss.gamma, z)
            target_value = target @ z
        else:
            picked = pick_av.argmax(-1)
            target = target_value = reward + loss.gamma * not_terminal * target_av[rows, picked]

    if loss.distributional:
        log_p = online.transpose(-1, -2)  # [B, A, n_atoms]
        q_all = log_p.exp() @ loss.support
        per_sample = -(target * log_p[rows, action]).sum(-1)
        priority = per_sample.detach()
    else:
        q_all = online
        per_sample = 0.5 * distance_loss(q_all[rows, action], target, loss.loss_function)
        priority = (q_all[rows, action].detach() - target).pow(2)
    q_a = q_all[rows, action]
    gap = torch.logsumexp(q_all, dim=-1) - q_a
    reduce = {"mean": torch.mean, "sum": torch.sum, "none": lambda x: x}[loss.reduction]
    tensordict.set(keys.priority, priority.unsqueeze(-1))
    return TensorDict({
        "loss_qvalue": reduce(per_sample),
        "loss_cql": loss.cql_weight * reduce(gap),
        "td_error": (q_a.detach() - target_value).pow(2).mean().reshape(1),
        "pred_value": q_all.detach().mean(),
        "target_value": target_value.mean(),
    }, batch_size=[])


class ReferenceCQLLoss(nn.Module):
    """:func:`reference_cql` as a module on ``loss``'s parameters (``forward(tensordict)``)."""

    def __init__(self, loss: DistributionalCQLLoss) -> None:
        super().__init__()
        self.loss = loss

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        return reference_cql(self.loss, tensordict)
