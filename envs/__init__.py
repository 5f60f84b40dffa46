"""The domains of droid-rl as Gymnasium environments.

Importing ``envs`` registers:

- ``droid/HeteroCartPole-v0`` (:mod:`envs.cartpole`): CartPole-v1 dynamics, resettable to a given
  initial state, with demonstrators whose ground-truth rewards differ; ``max_episode_steps=500``.
- ``droid/MarsPathPlanning-v0`` (:mod:`envs.mars`): three-waypoint rover path planning over a 64x64
  waypoint grid, ``Discrete(4096)`` actions; ``max_episode_steps=2`` (it terminates there).
- ``droid/HeteroLunarLander-v0`` (:mod:`envs.lunarlander`): Gymnasium's discrete LunarLander with
  pilots whose ground-truth rewards differ; ``max_episode_steps=1000`` (LunarLander-v3's).

``max_episode_steps`` is registered, so ``gym.make`` adds Gymnasium's ``TimeLimit`` and
``env.spec.max_episode_steps`` is right; no env keeps a second limit of its own.

This package never imports ``droid_rl``: the library reaches the domains only through the Gymnasium
interface and the documented feature / ground-truth functions of each sub-package.
"""

from gymnasium.envs.registration import register, registry

# id -> (entry point, max_episode_steps)
_ENVS = {
    "droid/HeteroCartPole-v0": ("envs.cartpole.env:HeteroCartPoleEnv", 500),
    "droid/MarsPathPlanning-v0": ("envs.mars.env:MarsPathPlanningEnv", 2),
    "droid/HeteroLunarLander-v0": ("envs.lunarlander.env:HeteroLunarLanderEnv", 1000),
}

for _id, (_entry, _steps) in _ENVS.items():
    if _id not in registry:
        register(id=_id, entry_point=_entry, max_episode_steps=_steps)
