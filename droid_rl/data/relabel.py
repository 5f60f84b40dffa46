"""Writing a (learned or true) reward into demonstrations, for downstream offline RL.

Reward generalisability (docs/method.md, docs/protocol.md) trains a policy by offline RL on the demonstrations relabelled
with a method's learned reward: the posterior mean of demonstrator ``i``'s ``R_i(s, a)``, or of the
task part alone. :func:`relabel_rewards` writes it once into ``("next", "reward")``, through a
TorchRL transform: :class:`RewardRelabel` (any reward function) or :class:`LearnedRewardTransform`
(a trained model's posterior mean or a posterior sample). Either one relabels every sampled batch of
a replay buffer (``buffer.append_transform``); :class:`LearnedRewardTransform` also works inside a
``TransformedEnv``, so that any TorchRL algorithm can train online on a learned reward.

The Q-implied reward ``r_Q = Q(s, a) - gamma (1 - terminated) V(s')`` (docs/method.md, "The
Q-implied reward r_Q"; IQ-Learn's reward, and ``source="q"`` for the AVRIL-type methods) needs the
next state: it reaches the data through :class:`LearnedRewardTransform`, which reads
``("next", "observation")`` and ``("next", "terminated")`` of each transition (and, in a
``TransformedEnv``, of each step). ``source=None`` everywhere gives each method's default: the
posterior mean for AVRIL-type methods, ``r_Q`` for IQ-Learn.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import Transform

from droid_rl.errors import DroidInputError

__all__ = ["LearnedRewardTransform", "RewardFn", "RewardRelabel", "TransitionRewardFn",
           "TransitionRewardRelabel", "learned_reward_fn", "relabel_rewards", "scale_rewards"]

# reward_fn(observation [B, d], demonstrator [B], action_features [B, A, F] | None) -> [B, A]
RewardFn = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]


def learned_reward_fn(model, demonstrator: int | str = "own", *, source: str | None = None) -> RewardFn:
    """The posterior-mean reward of a :class:`~droid_rl.evaluation.model.LearnedModel`.

    Args:
        model: the trained method.
        demonstrator: ``"own"`` (each transition's own demonstrator), an id ``i`` (everyone's
            transitions scored with ``R_i``), or ``"task"`` (the shared task reward; methods with
            reward distillation only).
        source: ``"posterior"`` or ``None`` (the posterior mean of ``R_i(s, .)``). The
            Q-implied reward (``"q"``) reads each transition's next state, which a
            :data:`RewardFn` (state, demonstrator, features) does not see: use
            :class:`LearnedRewardTransform` (``source="q"``).

    Raises:
        DroidInputError: a method without a reward posterior (behavioural cloning; IQ-Learn, whose
            transition reward :class:`LearnedRewardTransform` writes); ``source="q"`` or a bad
            ``source``.
    """
    if source is not None:
        model.reward_source(source)  # a bad value, or a source the method lacks, raises
    if source == "q":
        raise DroidInputError(
            "source: 'q' (the Q-implied reward Q(s, a) - gamma (1 - terminated) V(s')) reads each "
            "transition's next state, which a reward_fn(observation, demonstrator, "
            "action_features) does not see; use LearnedRewardTransform(model, demonstrator, "
            "source='q'), which reads next/observation")
    if not model.has_reward:
        model.reward(None, None)  # raises the model's own explanation
    if demonstrator == "task":
        if not model.has_task_reward:
            raise DroidInputError("demonstrator: 'task' needs a method with reward distillation")
        return lambda obs, who, feats: model.task_reward(obs, feats)[0]
    if demonstrator == "own":
        return lambda obs, who, feats: model.reward(obs, who, feats)[0]
    if isinstance(demonstrator, (int, np.integer)) and demonstrator >= 0:
        return lambda obs, who, feats: model.reward(obs, int(demonstrator), feats)[0]
    raise DroidInputError(f"demonstrator: expected 'own', 'task' or an id >= 0, got {demonstrator!r}")


def _rewards(td: TensorDictBase, reward_fn: RewardFn) -> torch.Tensor:
    """``reward_fn`` at the demonstrated actions: ``[B, 1]`` float32."""
    feats = td.get("action_features", None)
    values = reward_fn(
        td.get("observation").numpy(),
        td.get("demonstrator").numpy(),
        None if feats is None else feats.numpy(),
    )
    values = torch.as_tensor(np.asarray(values), dtype=torch.float32)
    if values.ndim != 2 or values.shape[0] != td.shape[0]:
        raise DroidInputError(f"reward_fn: expected a [B, n_actions] array, got shape {list(values.shape)}")
    action = td.get("action").long().reshape(-1, 1)
    if len(action) and values.shape[1] <= int(action.max()):
        raise DroidInputError(f"reward_fn: expected a [B, n_actions] array, got {values.shape[1]} values per "
                              f"transition for data with action {int(action.max())}")
    return values.gather(-1, action)


def scale_rewards(demos: TensorDictBase) -> TensorDictBase:
    """A shallow copy of relabelled ``demos`` with ``("next", "reward")`` divided by its largest magnitude.

    The rewards then lie in [-1, 1]. A positive rescaling keeps every optimal policy optimal, but
    the downstream CQL is not scale-invariant: its C51 support follows the rewards' range, and
    with it the conservative term's pull (``studies/cql_reward_scale.py``). Rescaling gives every
    reward the same range. Rewards that are 0 everywhere have no scale and are returned unchanged.

    Raises:
        DroidInputError: ``demos`` has no ``("next", "reward")`` or non-finite rewards.
    """
    reward = demos.get(("next", "reward"), None)
    if reward is None:
        raise DroidInputError("('next', 'reward'): missing; relabel the demonstrations first")
    if not bool(torch.isfinite(reward).all()):
        raise DroidInputError("('next', 'reward'): expected finite rewards, found NaN or inf")
    out = demos.copy()  # shallow, like relabel_rewards: only the reward entry is new
    peak = reward.abs().max()
    if peak > 0:
        out.set(("next", "reward"), reward / peak)
    return out


def relabel_rewards(demos: TensorDictBase, reward_fn: RewardFn | Transform) -> TensorDictBase:
    """A shallow copy of ``demos`` with ``("next", "reward")`` = the reward at ``(s, a)``,
    ``[T, 1]``: ``demos`` is left as it was, and every other entry is the same tensor in both.

    Args:
        demos: demonstrations, batch ``[T]``.
        reward_fn: a :data:`RewardFn` (applied as :class:`RewardRelabel`) or a transform that
            writes ``("next", "reward")`` (e.g. :class:`LearnedRewardTransform`).
    """
    transform = reward_fn if isinstance(reward_fn, Transform) else RewardRelabel(reward_fn)
    # a shallow copy: the new reward replaces one entry, so the other tensors (on Mars the
    # [T, 4096, 13] action features, twice) are shared with ``demos`` rather than copied
    return transform(demos.copy())


class RewardRelabel(Transform):
    """A replay-buffer transform writing ``reward_fn(s)[a]`` into ``("next", "reward")``.

    Use with ``buffer.append_transform(RewardRelabel(fn))`` to relabel on the fly (e.g. when the
    reward model is still changing); for a fixed reward, :func:`relabel_rewards` once is cheaper.
    """

    def __init__(self, reward_fn: RewardFn) -> None:
        # action_features is read too when present (Mars)
        super().__init__(in_keys=["observation", "action", "demonstrator"], out_keys=[("next", "reward")])
        self.reward_fn = reward_fn

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(("next", "reward"), _rewards(tensordict, self.reward_fn))
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)


#: reward_fn(observation [B, d], action [B], next_observation [B, d], terminated [B]) -> [B]
TransitionRewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class TransitionRewardRelabel(Transform):
    """A replay-buffer transform writing ``reward_fn(s, a, s', terminated)`` into
    ``("next", "reward")``: a reward that reads the step's outcome as well as its state and action
    (a Lunar Lander pilot's lands, crashes, ends on its side of the pad), which :class:`RewardRelabel`'s
    ``[B, n_actions]`` at the state cannot say.

    Reads ``observation``, ``action`` (indices), ``("next", "observation")`` and
    ``("next", "terminated")`` of a batch ``[B]``.
    """

    def __init__(self, reward_fn: TransitionRewardFn) -> None:
        super().__init__(in_keys=["observation", "action", ("next", "observation"),
                                  ("next", "terminated")], out_keys=[("next", "reward")])
        self.reward_fn = reward_fn

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = tensordict.shape[0]
        values = np.asarray(self.reward_fn(
            tensordict.get("observation").numpy(), tensordict.get("action").numpy().reshape(-1),
            tensordict.get(("next", "observation")).numpy(),
            tensordict.get(("next", "terminated")).numpy().reshape(-1).astype(bool)))
        if values.shape != (n,):
            raise DroidInputError(f"reward_fn: expected a [B] = [{n}] array, got shape {list(values.shape)}")
        tensordict.set(("next", "reward"), torch.as_tensor(values, dtype=torch.float32).reshape(n, 1))
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)


def _action_index(action: torch.Tensor, n_actions: int, lead: torch.Size) -> torch.Tensor:
    """Index actions ``[*lead]`` from indices (``[*lead]`` / ``[*lead, 1]``) or one-hot ``[*lead, A]``."""
    if action.shape == (*lead, n_actions) and n_actions > 1 and not action.is_floating_point():
        return action.argmax(-1)
    if action.shape in (lead, (*lead, 1)) and not action.is_floating_point():
        return action.reshape(lead).long()
    raise DroidInputError(f"action: expected indices of shape {list(lead)} or one-hot actions of shape "
                          f"{[*lead, n_actions]}, got {action.dtype} {list(action.shape)}")


class LearnedRewardTransform(Transform):
    """A trained model's reward of each transition, written into ``("next", "reward")``.

    Two rewards (``source``, docs/method.md "The Q-implied reward r_Q"):

    - ``"posterior"`` (AVRIL-type methods): ``R_i(s, a)`` read at the state ``s`` and action
      ``a``: the posterior mean or, with ``sample=True``, a draw from the Gaussian posterior
      ``N(mu, sigma^2)``, independent per transition;
    - ``"q"`` (AVRIL-type methods and IQ-Learn): the Q-implied reward
      ``r_Q = Q_i(s, a) - gamma (1 - terminated) V_i(s')`` with the method's own ``gamma`` and
      ``V``, a terminal next state at value 0 for every method whatever its terminal mask
      (:meth:`~droid_rl.evaluation.LearnedModel.transition_reward`), a
      point estimate that also reads the next state: ``("next", "observation")``,
      ``("next", "terminated")`` (and ``("next", "action_features")``) of a transition, or the
      observation and ``terminated`` an env step returns;
    - ``None`` (default): the method's own reward, the posterior for AVRIL-type methods and
      ``r_Q`` for IQ-Learn (docs/method.md#iq-learn).

    It works in two places:

    - a replay buffer (``buffer.append_transform(t)``) or a tensordict of transitions
      (``t(td)``, :func:`relabel_rewards`): ``observation``, ``action`` (and ``action_features``,
      ``demonstrator`` for ``"own"``) of batch ``[*B]`` -> ``("next", "reward") [*B, 1]``;
    - a ``TransformedEnv``: at every step the env's reward is replaced by the learned one for the
      state the step started from and the action taken (and, for ``r_Q``, the state it reached),
      so any TorchRL algorithm trains online on it. ``"own"`` is not available there (an env has
      no demonstrator entry).

    Args:
        model: a :class:`~droid_rl.evaluation.LearnedModel`.
        demonstrator: an id ``i``, ``"own"`` (each transition's own ``demonstrator``) or
            ``"task"``: the shared task reward (the posterior: methods with reward distillation)
            or, for ``source="q"``, the task Q's implied reward, ``V`` read from the task Q
            (methods with policy distillation).
        source: ``"posterior"``, ``"q"`` or ``None`` (the method's default).
        sample: a posterior sample instead of the posterior mean (the posterior only).
        generator: the ``torch.Generator`` of the samples (default: torch's global one).
        observation_key, action_key, action_features_key, demonstrator_key: input keys. Actions
            are indices or one-hot vectors (TorchRL's ``GymEnv`` default).
    """

    def __init__(
        self,
        model,
        demonstrator: int | str = 0,
        *,
        source: str | None = None,
        sample: bool = False,
        generator: torch.Generator | None = None,
        observation_key="observation",
        action_key="action",
        action_features_key="action_features",
        demonstrator_key="demonstrator",
    ) -> None:
        if source is not None:
            model.reward_source(source)  # a bad value raises, naming source
        if not (model.has_reward or model.has_transition_reward):
            model.reward(None, None)  # behavioural cloning: raises the model's own explanation
        source = model.reward_source(source)
        if sample and not model.has_reward:
            raise DroidInputError(f"sample: {model.method_name}'s reward is a point estimate with "
                                  "no posterior to sample from")
        if sample and source != "posterior":
            raise DroidInputError("sample: the Q-implied reward (source='q') is a point estimate "
                                  "with no posterior to sample from; use source='posterior'")
        if demonstrator == "task":
            if source == "posterior" and not model.has_task_reward:
                raise DroidInputError("demonstrator: 'task' needs a method with reward distillation")
            if source == "q" and not model.has_task_policy:
                raise DroidInputError("demonstrator: 'task' with source='q' needs a method with "
                                      "policy distillation (a task Q whose implied reward it is)")
        elif demonstrator != "own" and (isinstance(demonstrator, bool) or not isinstance(demonstrator, (int, np.integer))
                                        or demonstrator < 0 or (model.n_members > 1 and demonstrator >= model.n_members)):
            raise DroidInputError(f"demonstrator: expected 'own', 'task' or an id in 0..{model.n_members - 1}, "
                                  f"got {demonstrator!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise DroidInputError(f"generator: expected a torch.Generator or None, got {type(generator).__name__}")
        # out_keys name the env's reward entry (its spec is unchanged); a tensordict of transitions
        # gets ("next", "reward") from forward
        super().__init__(in_keys=[observation_key, action_key], out_keys=["reward"])
        self.model, self.demonstrator, self.sample, self.generator = model, demonstrator, bool(sample), generator
        self.source = source
        self._keys = (observation_key, action_key, action_features_key, demonstrator_key)
        head = model.reward_head if source == "posterior" else model.q_head
        self._features = getattr(head.members, "feature_dim", None) is not None

    def _features_of(self, td: TensorDictBase, feat_key) -> torch.Tensor | None:
        if not self._features:
            return None
        feats = td.get(feat_key, None)
        if feats is None:
            name = feat_key if isinstance(feat_key, str) else "/".join(feat_key)
            raise DroidInputError(f"{name}: required by this model's per-action-feature reward")
        return feats.reshape(-1, *feats.shape[-2:]).to(torch.float32)

    def _who(self, td: TensorDictBase, n: int) -> torch.Tensor:
        who_key = self._keys[3]
        if self.demonstrator == "own":
            who = td.get(who_key, None)
            if who is None:
                name = who_key if isinstance(who_key, str) else "/".join(who_key)
                raise DroidInputError(f"{name}: missing; demonstrator='own' reads each transition's "
                                      "demonstrator (in an env, give an id or 'task')")
            who = who.reshape(-1).long()
        else:
            who = torch.full((n,), int(self.demonstrator), dtype=torch.int64)
        if self.model.n_members == 1:  # a pooled model answers the same for everyone
            who = torch.zeros_like(who)
        return who

    @torch.no_grad()
    def reward(self, td: TensorDictBase, next_td: TensorDictBase | None = None) -> torch.Tensor:
        """The reward of each transition of ``td`` (batch ``[*B]``): ``[*B, 1]`` float32.

        ``next_td``: where the next state is read for ``source="q"`` (default ``td["next"]``)."""
        obs_key, act_key, feat_key, _ = self._keys
        obs = td.get(obs_key)
        lead = obs.shape[:-1]
        flat = obs.reshape(-1, obs.shape[-1]).to(torch.float32)
        feats = self._features_of(td, feat_key)
        if self.source == "q":
            return self._transition_reward(td, next_td, flat, feats, lead)
        head = self.model.reward_head
        if self.demonstrator == "task":
            mean, log_std = head.task_part(flat, feats)
        else:
            mean, log_std = head(flat, self._who(td, flat.shape[0]), feats)[:2]
        action = _action_index(td.get(act_key), self.model.n_actions, lead).reshape(-1, 1)
        r = mean.gather(-1, action)
        if self.sample:
            noise = torch.randn(r.shape, generator=self.generator, dtype=r.dtype)
            r = r + log_std.gather(-1, action).exp() * noise
        return r.reshape(*lead, 1)

    def _transition_reward(self, td, next_td, flat, feats, lead) -> torch.Tensor:
        """The Q-implied reward ``Q(s, a) - gamma (1 - terminated) V(s')`` of each transition."""
        obs_key, act_key, feat_key, _ = self._keys
        nxt = td.get("next", None) if next_td is None else next_td
        if nxt is None or obs_key not in nxt.keys(include_nested=True) or (
                "terminated" not in nxt.keys()):
            name = obs_key if isinstance(obs_key, str) else "/".join(obs_key)
            raise DroidInputError(f"next/{name}, next/terminated: required by "
                                  f"{self.model.method_name}'s reward, which reads the next state")
        n = flat.shape[0]
        action = _action_index(td.get(act_key), self.model.n_actions, lead).reshape(-1)
        next_obs = nxt.get(obs_key).reshape(n, -1).to(torch.float32)
        done = nxt.get("terminated").reshape(n, 1).bool()
        next_feats = None if feats is None else self._features_of(nxt, feat_key)
        if self.demonstrator == "task":
            return self._task_q_reward(flat, action, next_obs, done, feats, next_feats).reshape(*lead, 1)
        root = {"observation": flat, "action": action, "demonstrator": self._who(td, n)}
        nexts = {"observation": next_obs, "terminated": done}
        if feats is not None:
            root["action_features"], nexts["action_features"] = feats, next_feats
        batch = TensorDict({**root, "next": TensorDict(nexts, [n])}, [n])
        return self.model.loss.q_reward(batch).reshape(*lead, 1)

    def _task_q_reward(self, obs, action, next_obs, done, feats, next_feats) -> torch.Tensor:
        """``Q_task(s, a) - gamma (1 - d) V_task(s')`` ``[n]``, ``V`` read from the task Q as the
        method reads its own (policy distillation); a terminal next state has the value 0 whatever
        the method's terminal mask, as in every ``r_Q``."""
        model = self.model
        q_a = model.q_head.task_part(obs, feats).gather(-1, action.reshape(-1, 1)).squeeze(-1)
        v = model.loss.state_value(model.q_head.task_part(next_obs, next_feats))
        v = v * (~done.reshape(-1)).to(v.dtype)
        return q_a - model.discount * v

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(("next", "reward"), self.reward(tensordict))
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:  # reset: nothing to relabel
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # R(s, a): the state the step started from and the action taken, both in the root
        # tensordict (IQ-Learn also reads the state the step reached)
        reward = self.reward(tensordict, next_tensordict)
        old = next_tensordict.get("reward", None)
        next_tensordict.set("reward", reward if old is None else reward.reshape(old.shape).to(old.dtype))
        return next_tensordict
