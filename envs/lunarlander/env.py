"""``droid/HeteroLunarLander-v0``: Gymnasium's discrete LunarLander that scores pilots.

The dynamics, observation and action spaces, reset distribution and termination rule are
Gymnasium's :class:`~gymnasium.envs.box2d.lunar_lander.LunarLander` with ``continuous=False`` and no
wind (this class subclasses it and calls its ``reset`` and ``step``): an ``[8]`` float32 observation
(:mod:`envs.lunarlander.pilots` gives its units) and ``Discrete(4)`` actions (no-op, left engine,
main engine, right engine). On top of it:

- truncation after 1000 steps, as LunarLander-v3: the registration sets ``max_episode_steps=1000``,
  so ``gym.make`` adds Gymnasium's ``TimeLimit``; the env itself never truncates;
- with ``reward_pilot=i`` (constructor or ``reset(options={"pilot": i})``) ``step`` returns pilot
  ``i``'s ground-truth reward ``R_i(s, a, s')`` (:func:`envs.lunarlander.pilots.true_reward`)
  instead of Gymnasium's; ``options={"pilot": None}`` goes back to Gymnasium's reward. This is
  for evaluation only: learning from demonstrations never sees a reward;
- ``info["outcome"]`` after every step: ``"flying"``, ``"landed"`` (at rest on the pad),
  ``"rest_off_pad"``, ``"crashed"`` (the body touched the ground) or ``"out_of_bounds"``
  (``|x| >= 1``), and ``info["task_reward"]`` / ``info["strategy_reward"]`` when a pilot is set.

The start of an episode is a function of the reset seed alone (the terrain and the initial push are
drawn from ``np_random``, and so is each step's engine dispersion), so ``reset(seed=k)`` followed
by the same actions repeats an episode bitwise.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.box2d.lunar_lander import LunarLander
from gymnasium.error import ResetNeeded

from envs.errors import EnvInputError
from envs.lunarlander import pilots

MAX_EPISODE_STEPS: int = 1000
_RESET_OPTIONS = ("pilot",)


def _check_optional_pilot(value: object) -> int | None:
    return None if value is None else pilots.check_pilot(value)


class HeteroLunarLanderEnv(LunarLander):
    """Discrete LunarLander with optional pilot ground-truth rewards and an outcome in ``info``.

    Args:
        reward_pilot: if given, ``step`` returns ``R_i(s, a, s')`` of this pilot; otherwise
            Gymnasium's LunarLander reward.
        render_mode: as :class:`LunarLander` (rendering needs pygame).
    """

    def __init__(self, reward_pilot: int | None = None, render_mode: str | None = None) -> None:
        super().__init__(render_mode=render_mode, continuous=False)
        self.reward_pilot = _check_optional_pilot(reward_pilot)
        self._last_obs: np.ndarray | None = None
        self._in_reset = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        """Reset; ``options`` may hold ``"pilot"`` (an id, or ``None`` for Gymnasium's reward)."""
        options = dict(options or {})
        unknown = set(options) - set(_RESET_OPTIONS)
        if unknown:
            raise EnvInputError(
                f"reset options must be among {_RESET_OPTIONS}, got unknown {sorted(unknown)}"
            )
        if "pilot" in options:
            self.reward_pilot = _check_optional_pilot(options["pilot"])
        # LunarLander.reset ends with one no-op step of its own, which goes through self.step.
        self._in_reset = True
        try:
            obs, info = super().reset(seed=seed)
        finally:
            self._in_reset = False
        self._last_obs = obs
        return obs, info

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One LunarLander step; reward Gymnasium's or ``R_i(s, a, s')``; ``info["outcome"]``."""
        if self._in_reset:
            return super().step(action)
        if not self.action_space.contains(action):
            raise EnvInputError(f"action must be an integer in 0..3, got {action!r}")
        if self._last_obs is None:
            raise ResetNeeded("Call reset before step.")
        obs, reward, terminated, truncated, info = super().step(action)
        info = dict(info)
        term = np.array([terminated])
        if not terminated:
            info["outcome"] = "flying"
        elif pilots.at_rest(obs[None], term)[0]:
            info["outcome"] = "landed" if pilots.landed(obs[None], term)[0] else "rest_off_pad"
        else:
            info["outcome"] = "crashed" if self.game_over else "out_of_bounds"
        if self.reward_pilot is not None:
            args = (self._last_obs[None], np.array([int(action)]), obs[None], term)
            task = float(pilots.true_reward(*args, self.reward_pilot, part="task")[0])
            strat = float(pilots.true_reward(*args, self.reward_pilot, part="strategy")[0])
            info["task_reward"], info["strategy_reward"] = task, strat
            reward = task + strat
        self._last_obs = obs
        return obs, float(reward), bool(terminated), bool(truncated), info
