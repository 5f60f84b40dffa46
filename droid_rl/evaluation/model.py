"""A trained method seen from outside: rewards, Q values and policies per demonstrator.

:class:`LearnedModel` wraps the networks of a loss built by :func:`droid_rl.methods.build_loss` and
answers in numpy-friendly form, without gradients. Demonstrator ``i``'s policy is
``argmax_a Q_i(s, a)`` for rollouts (supplement Eq. 2) and ``softmax(beta * Q_i(s, .))`` for
likelihoods; the task parts alone (when the method distils) give the demonstrator-agnostic reward
and policy.

Two rewards can be read (docs/method.md, "The Q-implied reward r_Q"):

- ``"posterior"``: the reward head's posterior ``R_i(s, .)`` (:meth:`LearnedModel.reward`), read
  at a state; AVRIL-type methods only (AVRIL Batch / Single, MSRD, DROID, the ablations);
- ``"q"``: the Q-implied reward ``r_Q(s, a, s') = Q_i(s, a) - gamma (1 - terminated) V_i(s')``, a
  point estimate read at a transition (:meth:`LearnedModel.transition_reward`), for every method
  with a Bellman identity: the AVRIL-type methods and IQ-Learn, whose reward it is. A terminal
  next state has the value 0 there for every method, whatever it trained with
  (:attr:`LearnedModel.terminal_mask`): ``r_Q`` is a reward for the real, episodic environment.

Behavioural cloning has neither. Each method's default (``source=None``) is its reward as the
protocol uses it: the posterior for AVRIL-type methods, ``r_Q`` for IQ-Learn.
:meth:`LearnedModel.policy` gives either policy as a TorchRL actor (a ``TensorDictModule``) for
``env.rollout(..., policy=...)`` and TorchRL's collectors.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn

from droid_rl.errors import DroidInputError

__all__ = ["REWARD_SOURCES", "LearnedModel"]


def _tensor(x, dtype=torch.float32, device: torch.device | None = None) -> torch.Tensor | None:
    if x is None:
        return None
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=dtype,
                           device=device)


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.cpu().numpy()


_ACTION_SPACES = ("one_hot", "categorical")
#: The rewards a model can be read for (``source=``; ``None``: the method's default).
REWARD_SOURCES = ("posterior", "q")
# q_reward_every_action evaluates Q(s', .) on at most this many (next state, action) pairs at
# once: [rows, A, hidden] activations stay near 16 MiB for 64-wide layers
_PAIRS_PER_CHUNK = 1 << 16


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
    def has_q_reward(self) -> bool:
        """Whether the method has a Bellman identity, hence a Q-implied reward ``r_Q``
        (``transition_reward(..., source="q")``): the AVRIL-type methods and IQ-Learn, not
        behavioural cloning."""
        return callable(getattr(self.loss, "q_reward", None))

    @property
    def reward_sources(self) -> tuple[str, ...]:
        """Every reward the method gives, as :meth:`transition_reward`'s ``source`` names them:
        ``"posterior"`` (the reward head's mean; AVRIL-type methods) and ``"q"`` (``r_Q``; every
        method with a Bellman identity); none for behavioural cloning."""
        return tuple(s for s, has in (("posterior", self.has_reward), ("q", self.has_q_reward)) if has)

    @property
    def has_transition_reward(self) -> bool:
        """Whether :meth:`transition_reward` answers with the method's default reward: every
        method with a reward (the AVRIL-type methods' posterior mean, IQ-Learn's ``r_Q``), not
        behavioural cloning."""
        return self.has_reward or self.has_q_reward

    def reward_source(self, source: str | None = None) -> str:
        """The reward a call with ``source`` reads: ``"posterior"`` or ``"q"`` (``None``: the
        method's default, the posterior where there is one, else ``r_Q``).

        Raises:
            DroidInputError: ``source`` is none of ``'posterior'``, ``'q'``, ``None``; the method
                has no such reward (IQ-Learn has no posterior; behavioural cloning has no reward).
        """
        if source is not None and (not isinstance(source, str) or source not in REWARD_SOURCES):
            raise DroidInputError(f"source: expected 'posterior', 'q' or None, got {source!r}")
        if not self.has_transition_reward:
            raise self._no_reward("reward")
        if source is None:
            return "posterior" if self.has_reward else "q"
        if source == "posterior" and not self.has_reward:
            raise DroidInputError(f"source: {self.method_name} has no reward posterior R(s, .); its "
                                  "reward is the Q-implied reward: use source='q' or None")
        if source == "q" and not self.has_q_reward:
            raise self._no_bellman("source")
        return source

    def _no_bellman(self, what: str) -> DroidInputError:
        return DroidInputError(f"{what}: {self.method_name} has no Bellman identity, hence no "
                               "Q-implied reward and no next-state value (behavioural cloning fits "
                               "softmax(beta Q) alone)")

    def _no_reward(self, what: str) -> DroidInputError:
        if self.has_q_reward and not self.has_reward:
            return DroidInputError(
                f"{what}: {self.method_name} has no reward posterior R(s, .): its reward "
                "Q(s, a) - gamma (1 - terminated) V(s') needs the next state of each transition; "
                "use transition_reward(...), or LearnedRewardTransform / relabel_rewards on "
                "transitions")
        return DroidInputError(f"{what}: {self.method_name} has no reward (behavioural cloning "
                               "learns a policy only)")

    @property
    def discount(self) -> float:
        """``gamma`` of the method's Bellman identity (AVRIL Batch / Single, MSRD: 1; DROID and
        IQ-Learn: 0.99 unless built otherwise)."""
        if not self.has_q_reward:
            raise self._no_bellman("discount")
        return float(self.loss.gamma)

    @property
    def terminal_mask(self) -> bool:
        """Whether a terminal next state contributed no ``V(s')`` to the Bellman identity the
        method trained with (off for AVRIL Batch / Single and MSRD). What the method trained
        with only: the Q-implied reward (:meth:`transition_reward` with ``source="q"``,
        :meth:`q_reward_every_action`) gives a terminal next state the value 0 whatever this
        says, since ``r_Q`` is a reward for the real, episodic environment, where nothing follows
        a terminal state."""
        if not self.has_q_reward:
            raise self._no_bellman("terminal_mask")
        return bool(self.loss.terminal_mask)

    @torch.no_grad()
    def next_values(self, q_next) -> np.ndarray:
        """The method's own value ``V(s')`` from ``Q(s', .)``: ``[..., A] -> [...]`` (the units of
        Q). The policy's expectation ``E_{a' ~ softmax(beta Q(s', .))} Q(s', a')`` for the
        "expected" and "demonstrated" readings (AVRIL Batch / Single, MSRD, DROID), the soft value
        ``(1 / beta) logsumexp_b beta Q(s', b)`` for "soft" and IQ-Learn. No terminal mask: apply
        ``discount`` and ``(1 - terminated)`` yourself (as ``r_Q`` does for every method).

        Raises:
            DroidInputError: behavioural cloning (no Bellman identity); ``q_next`` is not
                ``[..., n_actions]``.
        """
        if not self.has_q_reward:
            raise self._no_bellman("next_values")
        q = _tensor(q_next, device=self.device)
        if q.ndim < 1 or q.shape[-1] != self.n_actions:
            raise DroidInputError(f"q_next: expected shape [..., {self.n_actions}] (Q(s', .) at "
                                  f"every action), got {list(q.shape)}")
        return _numpy(self.loss.state_value(q))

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

    def _transitions(self, observation, action, next_observation, terminated, demonstrator,
                     action_features, next_action_features) -> TensorDict:
        """A checked TensorDict of ``B`` transitions in the losses' keys (docs/schema.md)."""
        obs, who, feats = self._inputs(observation, demonstrator, action_features)
        if next_observation is None or terminated is None:
            raise DroidInputError("next_observation, terminated: expected one next state and one "
                                  f"terminated flag per transition, got {type(next_observation).__name__} "
                                  f"and {type(terminated).__name__}")
        nxt, _, next_feats = self._inputs(next_observation, demonstrator, next_action_features)
        act = torch.as_tensor(np.asarray(action), dtype=torch.int64, device=self.device).reshape(-1)
        done = torch.as_tensor(np.asarray(terminated), dtype=torch.bool, device=self.device)
        if act.numel() != obs.shape[0] or done.numel() != obs.shape[0] or nxt.shape != obs.shape:
            raise DroidInputError(f"action, terminated, next_observation: expected {obs.shape[0]} "
                                  "transitions like observation")
        if bool(((act < 0) | (act >= self.n_actions)).any()):
            raise DroidInputError(f"action: expected indices in 0..{self.n_actions - 1}")
        if self._features and (feats is None or next_feats is None):
            raise DroidInputError("action_features, next_action_features: required by this "
                                  "model's per-action-feature networks ([B, A, F] each)")
        root = {"observation": obs, "action": act, "demonstrator": who}
        nexts = {"observation": nxt, "terminated": done.reshape(-1, 1)}
        if feats is not None:
            root["action_features"], nexts["action_features"] = feats, next_feats
        return TensorDict({**root, "next": TensorDict(nexts, [obs.shape[0]])}, [obs.shape[0]])

    @property
    def _features(self) -> bool:
        return getattr(self.q_head.members, "feature_dim", None) is not None

    @torch.no_grad()
    def transition_reward(self, observation, action, next_observation, terminated, demonstrator,
                          action_features=None, next_action_features=None, *,
                          source: str | None = None) -> np.ndarray:
        """The reward of each transition ``(s, a, s')``, ``[B]`` float32.

        ``source="q"``: the Q-implied reward ``r_Q = Q_i(s, a) - gamma (1 - terminated)
        V_i(s')`` with the method's own ``gamma`` and ``V`` (:meth:`next_values`; the loss's
        ``q_reward``), for AVRIL-type methods and IQ-Learn. A terminal next state has the value 0
        for every method, also those trained without the terminal mask (:attr:`terminal_mask`):
        ``r_Q`` is a reward for the real, episodic environment, where nothing follows a terminal
        state, and there the value of ``softmax(beta Q)`` under it is ``Q`` itself. ``source="posterior"``: the
        posterior mean of ``R_i(s, .)`` at ``a`` (:meth:`reward`; AVRIL-type methods; the next
        state is checked but not read). ``None``: the method's default, the posterior for
        AVRIL-type methods, ``r_Q`` for IQ-Learn (its reward). A point estimate either way (no
        ``log_std``).

        Args:
            observation, next_observation: ``[B, obs_dim]``.
            action: ``[B]`` indices.
            terminated: ``[B]`` bools (whether ``s'`` is terminal).
            demonstrator: one id or ``[B]`` ids.
            action_features, next_action_features: ``[B, A, F]`` each, for per-action-feature
                networks (Mars).
            source: ``"posterior"``, ``"q"`` or ``None``.

        Raises:
            DroidInputError: behavioural cloning (no reward, no Bellman identity); a ``source``
                the method lacks or none of ``'posterior'``, ``'q'``, ``None``; inputs of the
                wrong shapes.
        """
        if source is not None and (not isinstance(source, str) or source not in REWARD_SOURCES):
            self.reward_source(source)  # raises, naming source
        if not self.has_transition_reward:
            raise (self._no_bellman if source == "q" else self._no_reward)("transition_reward")
        source = self.reward_source(source)
        td = self._transitions(observation, action, next_observation, terminated, demonstrator,
                               action_features, next_action_features)
        if source == "q":
            return _numpy(self.loss.q_reward(td))
        mean = self.reward_head(td["observation"], td["demonstrator"], td.get("action_features", None))[0]
        return _numpy(mean.gather(-1, td["action"].reshape(-1, 1)).squeeze(-1))

    @torch.no_grad()
    def q_reward_every_action(self, observation, demonstrator, next_observation, next_terminated,
                              action_features=None, next_action_features=None) -> np.ndarray:
        """``r_Q(s, a, s'_a)`` at every action ``a`` of each state, where the caller knows the
        next state ``s'_a`` each action leads to (Mars: the chosen waypoint), ``[B, A]``.

        The same reward as ``transition_reward(..., source="q")`` at each action: a terminal
        ``s'_a`` has the value 0 for every method. ``Q_i(s', .)`` is evaluated on the non-terminal
        next states only and in chunks of at most 65536 (next state, action) pairs, so memory
        stays bounded beyond the inputs.

        Args:
            observation: ``[B, obs_dim]``.
            demonstrator: one id or ``[B]`` ids.
            next_observation: ``[B, A, obs_dim]``: the state action ``a`` leads to.
            next_terminated: ``[B, A]`` bools.
            action_features: ``[B, A, F]`` at ``s`` (per-action-feature networks).
            next_action_features: ``[B, A, A, F]``: the features of every action at each
                ``s'_a``.

        Raises:
            DroidInputError: behavioural cloning (no Bellman identity); inputs of the wrong
                shapes.
        """
        if not self.has_q_reward:
            raise self._no_bellman("q_reward_every_action")
        obs, who, feats = self._inputs(observation, demonstrator, action_features)
        b, d, a = obs.shape[0], obs.shape[1], self.n_actions
        nxt = _tensor(next_observation, device=self.device)
        if nxt is None or tuple(nxt.shape) != (b, a, d):
            raise DroidInputError(f"next_observation: expected shape [{b}, {a}, {d}] (the next state "
                                  f"of every action), got {None if nxt is None else list(nxt.shape)}")
        done = None if next_terminated is None else torch.as_tensor(
            np.asarray(next_terminated), dtype=torch.bool, device=self.device)
        if done is None or tuple(done.shape) != (b, a):
            raise DroidInputError(f"next_terminated: expected shape [{b}, {a}] bools, got "
                                  f"{None if done is None else list(done.shape)}")
        next_feats = _tensor(next_action_features, device=self.device)
        if self._features:
            f = self.q_head.members.feature_dim
            if feats is None or tuple(feats.shape) != (b, a, f):
                raise DroidInputError(f"action_features: expected shape [{b}, {a}, {f}], got "
                                      f"{None if feats is None else list(feats.shape)}")
            if next_feats is None or tuple(next_feats.shape) != (b, a, a, f):
                raise DroidInputError(f"next_action_features: expected shape [{b}, {a}, {a}, {f}] "
                                      "(every action's features at each next state), got "
                                      f"{None if next_feats is None else list(next_feats.shape)}")
            next_feats = next_feats.reshape(b * a, a, f)
        else:
            feats = next_feats = None  # vector networks read no features
        q = self.q_head(obs, who, feats)[0]  # [B, A]
        flat_nxt, flat_who = nxt.reshape(b * a, d), who.repeat_interleave(a)
        v = q.new_zeros(b * a)
        # a terminal next state has the value 0 (for every method, whatever its terminal_mask)
        rows = (~done.reshape(-1)).nonzero().squeeze(-1)
        step = max(1, _PAIRS_PER_CHUNK // a)
        for start in range(0, rows.numel(), step):
            idx = rows[start:start + step]
            q_next = self.q_head(flat_nxt[idx], flat_who[idx],
                                 None if next_feats is None else next_feats[idx])[0]
            v[idx] = self.loss.state_value(q_next)
        return _numpy(q - self.loss.gamma * v.reshape(b, a))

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

    def add_demonstrator(self, demos, *, iterations: int = 300, batch_size: int | None = None,
                         lr: float = 1e-3, seed: int = 0, progress: bool = False) -> LearnedModel:
        """A new model with one more demonstrator, ``N`` (the number it was built for: the old
        ``n_members`` of a per-demonstrator method; a pooled model keeps its one member and
        answers the same for every id), trained on ``demos`` (``[T]`` transitions of
        the newcomer; their ids are ignored) with the method's own loss; this model is not
        changed. Task parts and old members stay frozen; a network without a task part gets a
        new member trained from scratch (AVRIL Single, BC, IQ-Learn: the honest baseline); a
        pooled model (AVRIL Batch, BC Pooled) is fine-tuned whole. The new member starts from a
        ``seed``-ed fresh draw of the members' initialiser. :func:`droid_rl.adaptation.adapt_loss`
        says more."""
        from droid_rl.adaptation import add_demonstrator

        return add_demonstrator(self, demos, iterations=iterations, batch_size=batch_size, lr=lr,
                                seed=seed, progress=progress)

    def closest_demonstrator(self, demos) -> list[tuple[int, float]]:
        """``[(member, mean log-likelihood per transition of demos' actions under its policy)]``
        over every member, best first: whose style the new demonstrations are closest to
        (:func:`droid_rl.adaptation.closest_demonstrator`)."""
        from droid_rl.adaptation import closest_demonstrator

        return closest_demonstrator(self, demos)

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
