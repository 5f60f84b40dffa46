"""Heterogeneous Lunar Lander: Gymnasium's discrete LunarLander, pilots with known rewards.

- :mod:`envs.lunarlander.env` -- ``HeteroLunarLanderEnv`` (registered as
  ``droid/HeteroLunarLander-v0``).
- :mod:`envs.lunarlander.pilots` -- the pilots' Boltzmann controllers (``action_probabilities``)
  and ground-truth rewards (``true_reward``).
- :mod:`envs.lunarlander.dataset` -- ``generate_demonstrations`` in the schema of
  ``docs/schema.md``, and the perturbed ``generate_coverage`` / ``coverage_dataset``.
- :mod:`envs.lunarlander.measure` -- ``python -m envs.lunarlander.measure``: the rationality
  matrix and the landing and crash rates (docs/lunarlander.md).

This package never imports ``droid_rl``.
"""

from envs.lunarlander.dataset import (
    DEFAULT_MAX_STEPS,
    SCHEMA_KEYS,
    coverage_dataset,
    generate_coverage,
    generate_demonstrations,
    rollout_pilots,
)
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
    "DEFAULT_MAX_STEPS",
    "DEFAULT_PILOTS",
    "MAX_EPISODE_STEPS",
    "N_ACTIONS",
    "N_PILOTS",
    "OBS_DIM",
    "SCHEMA_KEYS",
    "HeteroLunarLanderEnv",
    "PilotSpec",
    "action_probabilities",
    "coverage_dataset",
    "generate_coverage",
    "generate_demonstrations",
    "get_pilot",
    "rollout_pilots",
    "true_reward",
]
