"""A trained method seen from outside: rewards, Q values and policies per demonstrator.

:class:`LearnedModel` wraps the networks of a loss built by :func:`droid_rl.methods.build_loss` and
answers in numpy-friendly form, without gradients. Demonstrator ``i``'s policy is
``argmax_a Q_i(s, a)`` for rollouts (supplement Eq. 2) and ``softmax(beta * Q_i(s, .))`` for
likelihoods; the task parts alone (when the method distils) give the demonstrator-agnostic reward
and policy. The anchors (docs/method.md#anchors) have no reward posterior: behavioural cloning has
no reward at all, and IQ-Learn's reward ``Q(s, a) - gamma (1 - terminated) V(s')`` is a point
estimate read at a transition (:meth:`LearnedModel.transition_reward`). :meth:`LearnedModel.policy` gives either policy as a TorchRL actor (a
``TensorDictModule``) for ``env.rollout(..., policy=...)`` and TorchRL's collectors.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn

from droid_rl.errors import DroidInputError

__all__ = ["LearnedModel"]


def _tensor(x, dtype=torch.float32, device: torch.device | None = None) -> torch.Tensor | None:
    if x is None:
        return None
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=dtype,
                           device=device)


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.cpu().numpy()


_ACTION_SPACES = ("one_hot", "categorical")


class _PolicyLogits(nn.Module):
    """``beta * Q_i(s, .)`` (or ``beta * Q_task``) for any leading batch shape, without gradients.

    ``observation [..., d]`` and ``action_features [..., A, F]`` (feature networks) -> ``[..., A]``.
    TorchRL envs without a batch size give ``[d]``; the heads take ``[B, d]``, hence the reshape.
    """

    def __init__(self, q_head: nn.Module, demonstrator: int | None, inverse_temperature: float) -> None:
        super().__init__()
        self.q_head, self.demonstrator, self.beta = q_head, demonstrator, float(inverse_temperature)

    def forward(self, observation: torch.Tensor, action_features: torch.Tensor | None = None) -> torch.Tensor:
        lead = observation.shape[:-1]
        obs = observation.reshape(-1, observation.shape[-1]).to(torch.float32)
        feats = None
        if action_features is not None:
            feats = action_features.reshape(-1, *action_features.shape[-2:]).to(torch.float32)
        with torch.no_grad():
            if self.demonstrator is None and self.q_head.distilled:
                q = self.q_head.task_part(obs, feats)
            else:  # a demonstrator's policy, or the one pooled policy of a one-member model
                who = torch.full((obs.shape[0],), self.demonstrator or 0, dtype=torch.int64)
                q = self.q_head(obs, who, feats)[0]
        return (self.beta * q).reshape(*lead, q.shape[-1])


class LearnedModel:
    """Numpy-friendly, gradient-free access to a trained method.

    Args:
        loss: a loss from :func:`~droid_rl.methods.build_loss`: a
            :class:`~droid_rl.objectives.DROIDLoss`, or an anchor's
            :class:`~droid_rl.objectives.BCLoss` / :class:`~droid_rl.objectives.IQLearnLoss`
            (``reward_head`` is then ``None``).
        device: where the networks run (default: where the loss's parameters are, the CPU unless
            moved); inputs are moved there and answers come back as numpy arrays.
    """

    def __init__(self, loss, device: torch.device | str | None = None) -> None:
        if device is not None:
            loss = loss.to(torch.device(device))
        self.device = next(loss.parameters()).device
        self.loss = loss
        reward_network = getattr(loss, "reward_network", None)
        self.reward_head = None if reward_network is None else reward_network.module
        self.q_head = loss.value_network.module
        self.n_members = self.q_head.members.n_members
        self.n_actions = self.q_head.members.n_actions
        self.inverse_temperature = loss.inverse_temperature

    @property
    def method_name(self) -> str:
        method = getattr(self.loss, "method", None)
        return method.name if method is not None else type(self.loss).__name__

    @property
    def has_reward(self) -> bool:
        """Whether the method has a reward posterior ``R_i(s, .)`` (:meth:`reward`)."""
        return self.reward_head is not None

    @property
    def has_transition_reward(self) -> bool:
        """Whether the method's reward is read at transitions (IQ-Learn,
        :meth:`transition_reward`)."""
        return callable(getattr(self.loss, "reward", None)) and not self.has_reward

    def _no_reward(self, what: str) -> DroidInputError:
        if self.has_transition_reward:
            return DroidInputError(
                f"{what}: {self.method_name} has no reward posterior R(s, .): its reward "
                "Q(s, a) - gamma (1 - terminated) V(s') needs the next state of each transition; "
                "use transition_reward(...), or LearnedRewardTransform / relabel_rewards on "
                "transitions")
        return DroidInputError(f"{what}: {self.method_name} has no reward (behavioural cloning "
                               "learns a policy only)")

    @property
    def has_task_reward(self) -> bool:
        return self.reward_head is not None and self.reward_head.distilled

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
        """Posterior ``(mean, log_std)`` of ``R_i(s, .)``, each ``[B, A]``.

        Raises:
            DroidInputError: the method has no reward posterior: behavioural cloning has no
                reward, and IQ-Learn's reward is a point estimate, with no posterior, that needs
                each transition's next state (:meth:`transition_reward`).
        """
        if not self.has_reward:
            raise self._no_reward("reward")
        out = self.reward_head(*self._inputs(observation, demonstrator, action_features))
        return _numpy(out[0]), _numpy(out[1])

    @torch.no_grad()
    def transition_reward(self, observation, action, next_observation, terminated, demonstrator,
                          action_features=None, next_action_features=None) -> np.ndarray:
        """IQ-Learn's reward ``r_i(s, a, s') = Q_i(s, a) - gamma (1 - terminated) V_i(s')``, ``[B]``.

        A point estimate, with no posterior (no ``log_std``). ``observation`` / ``next_observation``
        ``[B, obs_dim]``, ``action`` ``[B]`` indices, ``terminated`` ``[B]`` bools, ``demonstrator``
        one id or ``[B]`` ids, ``action_features`` / ``next_action_features`` ``[B, A, F]`` for
        per-action-feature networks (Mars).

        Raises:
            DroidInputError: the method's reward is not read at transitions (an AVRIL-type
                method: :meth:`reward`; behavioural cloning: no reward).
        """
        if not self.has_transition_reward:
            if self.has_reward:
                raise DroidInputError(f"transition_reward: {self.method_name} has a reward "
                                      "posterior R(s, .); use reward(...)")
            raise self._no_reward("transition_reward")
        obs, who, feats = self._inputs(observation, demonstrator, action_features)
        nxt, _, next_feats = self._inputs(next_observation, demonstrator, next_action_features)
        act = torch.as_tensor(np.asarray(action), dtype=torch.int64, device=self.device).reshape(-1)
        done = torch.as_tensor(np.asarray(terminated), dtype=torch.bool, device=self.device)
        if act.numel() != obs.shape[0] or done.numel() != obs.shape[0] or nxt.shape != obs.shape:
            raise DroidInputError(f"action, terminated, next_observation: expected {obs.shape[0]} "
                                  "transitions like observation")
        root = {"observation": obs, "action": act, "demonstrator": who}
        nexts = {"observation": nxt, "terminated": done.reshape(-1, 1)}
        if feats is not None:
            root["action_features"], nexts["action_features"] = feats, next_feats
        td = TensorDict({**root, "next": TensorDict(nexts, [obs.shape[0]])}, [obs.shape[0]])
        return _numpy(self.loss.reward(td))

    @torch.no_grad()
    def task_reward(self, observation, action_features=None) -> tuple[np.ndarray, np.ndarray]:
        """Posterior ``(mean, log_std)`` of the shared task reward (distilling methods only)."""
        if not self.has_reward:
            raise self._no_reward("task_reward")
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

    def policy(
        self,
        demonstrator: int | None = None,
        *,
        sample: bool = False,
        action_spec=None,
        observation_key="observation",
        action_features_key="action_features",
    ) -> TensorDictModule:
        """Demonstrator ``i``'s policy (or the task policy) as a TorchRL actor.

        The actor reads ``observation`` (and ``action_features`` for per-action-feature networks,
        Mars) from a tensordict of any batch shape, writes ``logits = beta * Q_i(s, .)`` and
        ``action``: greedy ``argmax_a Q_i(s, a)`` (supplement Eq. 2) by default, or sampled from
        ``softmax(beta * Q_i(s, .))`` (Boltzmann, inverse temperature ``beta``) with
        ``sample=True``. TorchRL's ``set_exploration_type`` overrides the choice per call. It runs
        without gradients. Use it as ``env.rollout(n, policy=model.policy(0, action_spec=env.action_spec))``
        or in a collector.

        Args:
            demonstrator: whose policy; ``None`` for the demonstrator-agnostic task policy (methods
                with policy distillation, and AVRIL Batch's one pooled policy).
            sample: Boltzmann sampling instead of greedy actions.
            action_spec: how ``action`` is written: a TorchRL spec (pass ``env.action_spec``: a
                ``OneHot`` spec gives one-hot actions, a ``Categorical`` one indices), or
                ``"one_hot"`` (default, what TorchRL's ``GymEnv`` expects for ``Discrete``
                spaces) or ``"categorical"`` (int64 indices, as in docs/schema.md and
                ``GymEnv(..., categorical_action_encoding=True)``).
            observation_key, action_features_key: the input keys.

        Returns:
            A ``ProbabilisticActor`` (a ``TensorDictModule``).
        """
        from torchrl.data import OneHot
        from torchrl.data import TensorSpec as _Spec
        from torchrl.modules import OneHotCategorical, ProbabilisticActor

        if demonstrator is None:
            if not (self.has_task_policy or self.n_members == 1):
                raise DroidInputError("demonstrator: this method has no task policy (no policy "
                                      "distillation); give a demonstrator id")
        elif isinstance(demonstrator, bool) or not isinstance(demonstrator, (int, np.integer)) or \
                demonstrator < 0 or (self.n_members > 1 and demonstrator >= self.n_members):
            raise DroidInputError(f"demonstrator: expected an id in 0..{self.n_members - 1} or None (task "
                                  f"policy), got {demonstrator!r}")
        if isinstance(action_spec, _Spec):
            n = getattr(getattr(action_spec, "space", None), "n", None)
            if n != self.n_actions:
                raise DroidInputError(f"action_spec: expected a discrete spec of {self.n_actions} actions, "
                                      f"got {type(action_spec).__name__} with n={n}")
            one_hot, spec = isinstance(action_spec, OneHot), action_spec
        elif action_spec is None or action_spec in _ACTION_SPACES:
            one_hot, spec = action_spec in (None, "one_hot"), None
        else:
            raise DroidInputError(f"action_spec: expected a TorchRL spec or one of {list(_ACTION_SPACES)}, "
                                  f"got {action_spec!r}")
        features = getattr(self.q_head.members, "feature_dim", None) is not None
        in_keys = [observation_key, action_features_key] if features else [observation_key]
        who = None if demonstrator is None or self.n_members == 1 else int(demonstrator)
        logits = TensorDictModule(_PolicyLogits(self.q_head, who, self.inverse_temperature),
                                  in_keys=in_keys, out_keys=["logits"])
        return ProbabilisticActor(
            logits, in_keys=["logits"], spec=spec,
            distribution_class=OneHotCategorical if one_hot else torch.distributions.Categorical,
            default_interaction_type=InteractionType.RANDOM if sample else InteractionType.MODE,
        )
