"""A trained method seen from outside: rewards, Q values and policies per demonstrator.

:class:`LearnedModel` wraps the networks of a loss built by :func:`droid_rl.methods.build_loss` and
answers in numpy-friendly form, without gradients. Demonstrator ``i``'s policy is
``argmax_a Q_i(s, a)`` for rollouts (supplement Eq. 2) and ``softmax(beta * Q_i(s, .))`` for
likelihoods; the task parts alone (when the method distils) give the demonstrator-agnostic reward
and policy.
"""

from __future__ import annotations

import numpy as np
import torch

from droid_rl.errors import DroidInputError

__all__ = ["LearnedModel"]


def _tensor(x, dtype=torch.float32, device: torch.device | None = None) -> torch.Tensor | None:
    if x is None:
        return None
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=dtype,
                           device=device)


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.cpu().numpy()


class LearnedModel:
    """Numpy-friendly, gradient-free access to a trained method.

    Args:
        loss: a :class:`~droid_rl.objectives.DROIDLoss` from :func:`~droid_rl.methods.build_loss`.
        device: where the networks run (default: where the loss's parameters are, the CPU unless
            moved); inputs are moved there and answers come back as numpy arrays.
    """

    def __init__(self, loss, device: torch.device | str | None = None) -> None:
        if device is not None:
            loss = loss.to(torch.device(device))
        self.device = next(loss.parameters()).device
        self.loss = loss
        self.reward_head = loss.reward_network.module
        self.q_head = loss.value_network.module
        self.n_members = self.q_head.members.n_members
        self.n_actions = self.q_head.members.n_actions
        self.inverse_temperature = loss.inverse_temperature

    @property
    def has_task_reward(self) -> bool:
        return self.reward_head.distilled

    @property
    def has_task_policy(self) -> bool:
        return self.q_head.distilled

    def _inputs(self, observation, demonstrator, action_features):
        obs = _tensor(observation, device=self.device)
        if obs.ndim != 2:
            raise DroidInputError(f"observation: expected shape [B, obs_dim], got {list(obs.shape)}")
        feats = _tensor(action_features, device=self.device)
        demo = torch.as_tensor(np.asarray(demonstrator), dtype=torch.int64, device=self.device)
        demo = demo.reshape(-1)
        if demo.numel() == 1:
            demo = demo.expand(obs.shape[0])
        if demo.numel() != obs.shape[0]:
            raise DroidInputError(f"demonstrator: expected one id or {obs.shape[0]} ids, got {demo.numel()}")
        if self.n_members > 1 and bool(((demo < 0) | (demo >= self.n_members)).any()):
            raise DroidInputError(f"demonstrator: ids must lie in 0..{self.n_members - 1}")
        # a pooled model (AVRIL Batch) answers the same for every demonstrator
        return obs, (demo if self.n_members > 1 else torch.zeros_like(demo)), feats

    @torch.no_grad()
    def reward(self, observation, demonstrator, action_features=None) -> tuple[np.ndarray, np.ndarray]:
        """Posterior ``(mean, log_std)`` of ``R_i(s, .)``, each ``[B, A]``."""
        out = self.reward_head(*self._inputs(observation, demonstrator, action_features))
        return _numpy(out[0]), _numpy(out[1])

    @torch.no_grad()
    def task_reward(self, observation, action_features=None) -> tuple[np.ndarray, np.ndarray]:
        """Posterior ``(mean, log_std)`` of the shared task reward (distilling methods only)."""
        if not self.has_task_reward:
            raise DroidInputError("task_reward: this method has no task reward (no reward distillation)")
        mean, log_std = self.reward_head.task_part(_tensor(observation, device=self.device),
                                                   _tensor(action_features, device=self.device))
        return _numpy(mean), _numpy(log_std)

    @torch.no_grad()
    def q_values(self, observation, demonstrator, action_features=None) -> np.ndarray:
        """``Q_i(s, .)``, ``[B, A]``."""
        return _numpy(self.q_head(*self._inputs(observation, demonstrator, action_features))[0])

    @torch.no_grad()
    def task_q_values(self, observation, action_features=None) -> np.ndarray:
        """``Q_task(s, .)`` (policy-distilling methods only), ``[B, A]``."""
        if not self.has_task_policy:
            raise DroidInputError("task_q_values: this method has no task Q (no policy distillation)")
        return _numpy(self.q_head.task_part(_tensor(observation, device=self.device),
                                            _tensor(action_features, device=self.device)))

    def log_probs(self, observation, demonstrator, action_features=None) -> np.ndarray:
        """``log softmax(beta * Q_i(s, .))``, ``[B, A]``."""
        q = torch.from_numpy(self.q_values(observation, demonstrator, action_features))
        return torch.log_softmax(self.inverse_temperature * q, dim=-1).numpy()

    def act(self, observation, demonstrator, action_features=None) -> np.ndarray:
        """Greedy actions ``argmax_a Q_i(s, a)``, int64 ``[B]``."""
        return self.q_values(observation, demonstrator, action_features).argmax(-1)
