"""Vectorised CartPole-v1 dynamics, identical to Gymnasium's ``CartPoleEnv.step``.

The physical constants are read from a :class:`gymnasium.envs.classic_control.CartPoleEnv` instance
rather than copied, so the planner and the ground-truth rewards use the very model the environment
steps with. State layout (float64, SI units), one row per state::

    [x (m), x_dot (m/s), theta (rad, 0 = upright, positive = leaning right), theta_dot (rad/s)]

Actions: ``0`` pushes the cart left with ``-force_mag`` newtons, ``1`` pushes right with
``+force_mag`` (10 N). One step lasts ``TAU`` = 0.02 s (explicit Euler).
"""

from __future__ import annotations

import numpy as np
from gymnasium.envs.classic_control import CartPoleEnv

_REF = CartPoleEnv()
# The formulas below are the "euler" branch of CartPoleEnv.step; fail loudly if that changes.
assert _REF.kinematics_integrator == "euler"

GRAVITY: float = _REF.gravity  # m/s^2
MASSCART: float = _REF.masscart  # kg
MASSPOLE: float = _REF.masspole  # kg
TOTAL_MASS: float = _REF.total_mass  # kg
LENGTH: float = _REF.length  # m, half the pole's length
POLEMASS_LENGTH: float = _REF.polemass_length  # kg m
FORCE_MAG: float = _REF.force_mag  # N
TAU: float = _REF.tau  # s per step
THETA_THRESHOLD: float = _REF.theta_threshold_radians  # rad (12 degrees)
X_THRESHOLD: float = _REF.x_threshold  # m
OBS_HIGH: np.ndarray = np.asarray(_REF.observation_space.high, dtype=np.float64)  # [4]
N_ACTIONS: int = int(_REF.action_space.n)
STATE_DIM: int = 4
del _REF


def step_force(states: np.ndarray, force: np.ndarray | float) -> np.ndarray:
    """One Euler step of the CartPole ODE under an arbitrary horizontal force.

    Args:
        states: ``[..., 4]`` float64 states.
        force: force in newtons, broadcastable to ``states.shape[:-1]``.

    Returns:
        ``[..., 4]`` float64 next states. The operations are those of ``CartPoleEnv.step`` in the
        same order, so with ``force = +-FORCE_MAG`` the result matches Gymnasium bit for bit.
    """
    x, x_dot, theta, theta_dot = np.moveaxis(np.asarray(states, dtype=np.float64), -1, 0)
    costheta = np.cos(theta)
    sintheta = np.sin(theta)
    temp = (force + POLEMASS_LENGTH * np.square(theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        LENGTH * (4.0 / 3.0 - MASSPOLE * np.square(costheta) / TOTAL_MASS)
    )
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    x = x + TAU * x_dot
    x_dot = x_dot + TAU * xacc
    theta = theta + TAU * theta_dot
    theta_dot = theta_dot + TAU * thetaacc
    return np.stack(np.broadcast_arrays(x, x_dot, theta, theta_dot), axis=-1)


def is_terminal(states: np.ndarray) -> np.ndarray:
    """CartPole-v1 termination test: ``|x| > 2.4 m`` or ``|theta| > 12 deg``.

    Args:
        states: ``[..., 4]`` states. Returns: ``[...]`` bool.
    """
    states = np.asarray(states)
    x, theta = states[..., 0], states[..., 2]
    return (x < -X_THRESHOLD) | (x > X_THRESHOLD) | (theta < -THETA_THRESHOLD) | (
        theta > THETA_THRESHOLD
    )


def step(states: np.ndarray, actions: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised ``CartPoleEnv.step`` for discrete actions.

    Args:
        states: ``[..., 4]`` float64 states.
        actions: ``{0, 1}`` integers broadcastable to ``states.shape[:-1]``.

    Returns:
        ``(next_states [..., 4] float64, terminated [...] bool)``.
    """
    force = np.where(np.asarray(actions) == 1, FORCE_MAG, -FORCE_MAG)
    next_states = step_force(states, force)
    return next_states, is_terminal(next_states)
