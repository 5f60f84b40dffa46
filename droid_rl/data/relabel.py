"""Writing a (learned or true) reward into demonstrations, for downstream offline RL.

Reward generalisability (docs/method.md, docs/protocol.md) trains a policy by offline RL on the demonstrations relabelled
with a method's learned reward: the posterior mean of demonstrator ``i``'s ``R_i(s, a)``, or of the
task part alone. :func:`relabel_rewards` writes it once into ``("next", "reward")``;
:class:`RewardRelabel` does the same as a TorchRL transform on every sampled batch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from droid_rl.errors import DroidInputError

__all__ = ["RewardFn", "learned_reward_fn", "relabel_rewards", "scale_rewards", "RewardRelabel"]

# reward_fn(observation [B, d], demonstrator [B], action_features [B, A, F] | None) -> [B, A]
RewardFn = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]


def learned_reward_fn(model, demonstrator: int | str = "own") -> RewardFn:
    """The posterior-mean reward of a :class:`~droid_rl.evaluation.model.LearnedModel`.

    Args:
        model: the trained method.
        demonstrator: ``"own"`` (each transition's own demonstrator), an id ``i`` (everyone's
            transitions scored with ``R_i``), or ``"task"`` (the shared task reward; methods with
            reward distillation only).
    """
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
    return values.gather(-1, action)


def scale_rewards(demos: TensorDictBase) -> TensorDictBase:
    """A copy of relabelled ``demos`` with ``("next", "reward")`` divided by its largest magnitude.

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
    out = demos.clone()
    peak = reward.abs().max()
    if peak > 0:
        out.set(("next", "reward"), reward / peak)
    return out


def relabel_rewards(demos: TensorDictBase, reward_fn: RewardFn) -> TensorDictBase:
    """A copy of ``demos`` with ``("next", "reward")`` = ``reward_fn`` at ``(s, a)``, ``[T, 1]``."""
    out = demos.clone()
    out.set(("next", "reward"), _rewards(demos, reward_fn))
    return out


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
