"""``droid/HeteroCartPole-v0``: CartPole-v1 that starts from a given state and scores demonstrators.

The dynamics, observation and action spaces and termination rule are Gymnasium's
:class:`~gymnasium.envs.classic_control.CartPoleEnv` (this class subclasses it, calls its ``step``).
On top of it:

- truncation after 500 steps, as CartPole-v1: the registration sets ``max_episode_steps=500``, so
  ``gym.make`` adds Gymnasium's ``TimeLimit`` (``gym.make(..., max_episode_steps=n)`` changes it)
  and ``env.spec.max_episode_steps`` is right. The env itself truncates only when constructed
  directly with ``max_episode_steps``, so the two limits never stack;
- ``reset(options={"initial_state": [x, x_dot, theta, theta_dot]})`` starts from that state;
- with ``demonstrator=i`` (constructor or reset option) ``step`` returns demonstrator ``i``'s
  ground-truth reward ``R_i(s, a)`` (:func:`envs.cartpole.demonstrators.true_reward`) instead of +1.
  This is for evaluation only: learning from demonstrations never sees a reward.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.classic_control import CartPoleEnv
from gymnasium.error import ResetNeeded

from envs.cartpole import dynamics
from envs.cartpole.demonstrators import get_demonstrator, transition_reward
from envs.errors import EnvInputError

MAX_EPISODE_STEPS: int = 500
_RESET_OPTIONS = ("initial_state", "demonstrator", "low", "high")


def check_initial_state(value: object) -> np.ndarray:
    """Validate an initial state: 4 finite numbers inside the observation space; float64 ``[4]``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise EnvInputError(
            f"initial_state must be 4 finite numbers [x, x_dot, theta, theta_dot], got {value!r}"
        ) from None
    if arr.shape != (dynamics.STATE_DIM,) or not np.all(np.isfinite(arr)):
        raise EnvInputError(
            "initial_state must be 4 finite numbers [x, x_dot, theta, theta_dot], "
            f"got {np.asarray(value).tolist()!r}"
        )
    if np.any(np.abs(arr) > dynamics.OBS_HIGH):
        raise EnvInputError(
            "initial_state must lie in the observation space (|x| <= 4.8 m, |theta| <= 0.419 rad), "
            f"got {arr.tolist()}"
        )
    return arr.copy()


def _check_optional_demonstrator(value: object) -> int | None:
    if value is None:
        return None
    get_demonstrator(value)  # raises EnvInputError with the expected form
    return int(value)  # type: ignore[arg-type]


class HeteroCartPoleEnv(CartPoleEnv):
    """CartPole-v1 with resettable initial state and optional demonstrator ground-truth rewards.

    Args:
        demonstrator: if given, ``step`` returns ``R_i(s, a)`` of this demonstrator; otherwise +1
            per step as in CartPole-v1.
        max_episode_steps: truncation length (steps of 0.02 s) when the class is constructed
            directly; ``None`` (default) leaves truncation to the ``TimeLimit`` that ``gym.make``
            adds from the registration (500 steps).
        initial_state: default initial state for every ``reset`` without an ``"initial_state"``
            option (``None``: CartPole's uniform(-0.05, 0.05) draw).
        render_mode: as :class:`CartPoleEnv`.

    Observations: float32 ``[4]`` = (x m, x_dot m/s, theta rad, theta_dot rad/s); actions
    ``Discrete(2)`` (0 push left, 1 push right).
    """

    def __init__(
        self,
        demonstrator: int | None = None,
        max_episode_steps: int | None = None,
        initial_state: np.ndarray | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(render_mode=render_mode)
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, (int, np.integer))
            or max_episode_steps < 1
        ):
            raise EnvInputError(
                f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}"
            )
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.demonstrator = _check_optional_demonstrator(demonstrator)
        self.default_initial_state = (
            None if initial_state is None else check_initial_state(initial_state)
        )
        self._elapsed_steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        """Reset; ``options`` may hold ``"initial_state"`` (4 finite numbers), ``"demonstrator"``
        (an id, or ``None`` for the +1 reward) and CartPole's ``"low"`` / ``"high"`` bounds."""
        options = dict(options or {})
        unknown = set(options) - set(_RESET_OPTIONS)
        if unknown:
            raise EnvInputError(
                f"reset options must be among {_RESET_OPTIONS}, got unknown {sorted(unknown)}"
            )
        initial = options.pop("initial_state", self.default_initial_state)
        if initial is not None:
            initial = check_initial_state(initial)
        if "demonstrator" in options:
            self.demonstrator = _check_optional_demonstrator(options.pop("demonstrator"))
        bounds = {k: options[k] for k in ("low", "high") if k in options}
        for key, value in bounds.items():
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                    or not np.isfinite(value):
                raise EnvInputError(f"{key} must be a finite number, got {value!r}")
        if float(bounds.get("low", -0.05)) >= float(bounds.get("high", 0.05)):
            raise EnvInputError(f"low must be below high, got low={bounds.get('low', -0.05)!r}, "
                                f"high={bounds.get('high', 0.05)!r}")
        # The parent seeds np_random and draws the usual state; an explicit state then replaces it
        # (the draw still happens, so seeding behaves the same with or without initial_state).
        obs, info = super().reset(seed=seed, options=options or None)
        if initial is not None:
            self.state = initial
            obs = np.array(self.state, dtype=np.float32)
        self._elapsed_steps = 0
        return obs, info

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One CartPole-v1 step; reward +1 or ``R_i(s, a)``; truncates after ``max_episode_steps``
        (when the env was constructed with one; through ``gym.make`` the ``TimeLimit`` does)."""
        if not self.action_space.contains(action):
            raise EnvInputError(f"action must be 0 or 1 (an integer), got {action!r}")
        if self.state is None:
            raise ResetNeeded("Call reset before step.")
        obs, reward, terminated, _, info = super().step(action)
        if self.demonstrator is not None:
            spec = get_demonstrator(self.demonstrator)
            reward = float(
                transition_reward(
                    self.state, terminated, spec.x_pref, spec.w_x, spec.w_omega
                )
            )
        self._elapsed_steps += 1
        truncated = self.max_episode_steps is not None and self._elapsed_steps >= self.max_episode_steps
        return obs, float(reward), bool(terminated), truncated, info
