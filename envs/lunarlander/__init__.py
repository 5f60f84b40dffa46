"""Heterogeneous Lunar Lander: Gymnasium's discrete LunarLander, pilots with known rewards.

- :mod:`envs.lunarlander.env` -- ``HeteroLunarLanderEnv`` (registered as
  ``droid/HeteroLunarLander-v0``).
- :mod:`envs.lunarlander.pilots` -- the pilots' Boltzmann controllers (``action_probabilities``)
  and ground-truth rewards (``true_reward``).

This package never imports ``droid_rl``.
"""

from envs.lunarlander.env import MAX_EPISODE_STEPS, HeteroLunarLanderEnv
from envs.lunarlander.pilots import (
    DEFAULT_BETA,
    DEFAULT_PILOTS,
    N_ACTIONS,
    N_PILOTS,
    OBS_DIM,
    PilotSpec,
    action_probabilities,
    get_pilot,
    true_reward,
)

__all__ = [
    "DEFAULT_BETA",
    "DEFAULT_PILOTS",
    "MAX_EPISODE_STEPS",
    "N_ACTIONS",
    "N_PILOTS",
    "OBS_DIM",
    "HeteroLunarLanderEnv",
    "PilotSpec",
    "action_probabilities",
    "get_pilot",
    "true_reward",
]
