"""Heterogeneous CartPole: CartPole-v1 dynamics, demonstrators with known ground-truth rewards.

- :mod:`envs.cartpole.env` -- ``HeteroCartPoleEnv`` (registered as ``droid/HeteroCartPole-v0``).
- :mod:`envs.cartpole.dynamics` -- vectorised CartPole-v1 dynamics.
- :mod:`envs.cartpole.demonstrators` -- demonstrator strategies and ``true_reward``.
- :mod:`envs.cartpole.experts` -- Boltzmann-rational lookahead-planner experts.
- :mod:`envs.cartpole.dataset` -- ``generate_demonstrations`` in the schema of ``docs/schema.md``.

This package never imports ``droid_rl``.
"""

from envs.cartpole.dataset import (
    SCHEMA_KEYS,
    coverage_dataset,
    generate_coverage,
    generate_demonstrations,
    initial_states,
)
from envs.cartpole.demonstrators import (
    DEFAULT_DEMONSTRATORS,
    OMEGA_SCALE,
    TERMINATION_REWARD,
    DemonstratorSpec,
    get_demonstrator,
    true_reward,
)
from envs.cartpole.dynamics import step as dynamics_step
from envs.cartpole.env import MAX_EPISODE_STEPS, HeteroCartPoleEnv
from envs.cartpole.experts import (
    DEFAULT_BETA,
    DEFAULT_GAMMA,
    DEFAULT_HORIZON,
    BoltzmannExpert,
    action_probabilities,
    planner_q,
)

__all__ = [
    "DEFAULT_BETA",
    "DEFAULT_DEMONSTRATORS",
    "DEFAULT_GAMMA",
    "DEFAULT_HORIZON",
    "MAX_EPISODE_STEPS",
    "OMEGA_SCALE",
    "SCHEMA_KEYS",
    "TERMINATION_REWARD",
    "BoltzmannExpert",
    "DemonstratorSpec",
    "HeteroCartPoleEnv",
    "action_probabilities",
    "coverage_dataset",
    "dynamics_step",
    "generate_coverage",
    "generate_demonstrations",
    "get_demonstrator",
    "initial_states",
    "planner_q",
    "true_reward",
]
