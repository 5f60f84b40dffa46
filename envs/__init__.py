"""The domains of droid-rl as Gymnasium environments.

Importing ``envs`` registers:

- ``droid/HeteroCartPole-v0`` (:mod:`envs.cartpole`): CartPole-v1 dynamics, resettable to a given
  initial state, with demonstrators whose ground-truth rewards differ.
- ``droid/MarsPathPlanning-v0`` (:mod:`envs.mars`): three-waypoint rover path planning over a 64x64
  waypoint grid, ``Discrete(4096)`` actions.

This package never imports ``droid_rl``: the library reaches the domains only through the Gymnasium
interface and the documented feature / ground-truth functions of each sub-package.
"""

from gymnasium.envs.registration import register, registry

_ENVS = {
    "droid/HeteroCartPole-v0": "envs.cartpole.env:HeteroCartPoleEnv",
    "droid/MarsPathPlanning-v0": "envs.mars.env:MarsPathPlanningEnv",
}

for _id, _entry in _ENVS.items():
    if _id not in registry:
        register(id=_id, entry_point=_entry)
