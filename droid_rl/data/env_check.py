"""Whether an environment is one a user's demonstrations could come from (docs/own_data.md).

:func:`check_env` compares a Gymnasium env's spaces with a
:class:`~droid_rl.data.sources.DemonstrationSet` and refuses data that lies outside its bounds.
"""

from __future__ import annotations

import numpy as np
import torch

from droid_rl.data.sources import DemonstrationSet
from droid_rl.errors import ConfigError, DemonstrationError

__all__ = ["check_env"]


def check_env(dset: DemonstrationSet, env):
    """Check that an environment is one the demonstrations could come from, and return it made.

    The env's action space must be ``Discrete(n_actions)`` (numbered from 0, as the data's actions
    are), its observation space a 1-D ``Box`` of ``obs_dim`` (or a ``Dict`` of ``"observation"``
    and ``"action_features"`` where the data has per-action features), and every observation of
    the data must lie inside that ``Box``: the data of another env of the same shapes (CartPole's
    pole angle beyond its ±0.42 rad bound, say) is refused too.

    Args:
        dset: the demonstrations.
        env: a Gymnasium env id (``"CartPole-v1"``), an ``EnvSpec``, or a ``gymnasium.Env``.

    Returns:
        The ``gymnasium.Env`` (made from the id or spec; the one given otherwise).

    Raises:
        ConfigError: ``env`` is no Gymnasium env, or its id is not registered.
        DemonstrationError: ``env: ...`` naming the space that does not match the data.
    """
    import gymnasium as gym
    from gymnasium import spaces

    if isinstance(env, (str, gym.envs.registration.EnvSpec)):
        try:
            made = gym.make(env)
        except gym.error.Error as err:
            raise ConfigError(
                f"env: {env if isinstance(env, str) else env.id!r} is not a Gymnasium "
                f"environment that can be made here ({err})"
            ) from None
    elif isinstance(env, gym.Env):
        made = env
    else:
        raise ConfigError(
            f"env: expected a Gymnasium env id, EnvSpec or Env, got {type(env).__name__}"
        )
    act = made.action_space
    if not isinstance(act, spaces.Discrete) or int(act.n) != dset.n_actions or int(act.start) != 0:
        raise DemonstrationError(
            f"env: its action space is {act}; the data has Discrete({dset.n_actions}) actions"
        )
    obs_space = made.observation_space
    feats = dset.feature_shape
    if isinstance(obs_space, spaces.Dict):
        box = obs_space.spaces.get("observation")
        fbox = obs_space.spaces.get("action_features")
        env_feats = None if fbox is None else tuple(fbox.shape)
    else:
        box, env_feats = obs_space, None
    if not isinstance(box, spaces.Box) or tuple(box.shape) != (dset.obs_dim,) or env_feats != feats:
        expected = f"a Box of shape ({dset.obs_dim},)" + (
            "" if feats is None else f" with action_features {feats}"
        )
        raise DemonstrationError(
            f"env: its observation space is {obs_space}; the data has {expected}"
        )
    obs = torch.cat([dset.demos["observation"], dset.demos["next", "observation"]]).numpy()
    low, high = np.asarray(box.low, np.float32), np.asarray(box.high, np.float32)
    outside = ~((obs >= low) & (obs <= high))
    if outside.any():
        dim = int(np.flatnonzero(outside.any(0))[0])
        worst = obs[outside[:, dim], dim]
        worst = float(worst[np.abs(worst).argmax()])
        raise DemonstrationError(
            f"env: observation dimension {dim} of the data reaches {worst:.4g}, outside the env's "
            f"bounds [{float(low[dim]):.4g}, {float(high[dim]):.4g}] "
            f"({int(outside.any(1).sum())} of {len(obs)} observations); the data does not come "
            "from this environment"
        )
    return made
