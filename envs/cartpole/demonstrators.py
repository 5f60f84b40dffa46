"""The demonstrators of heterogeneous CartPole and their ground-truth rewards.

Every demonstrator ``i`` shares the **task** (keep the pole up, stay on the track) and has its own
**strategy**; its ground-truth reward is ``R_i(s, a) = R_task(s, a) + R_strat_i(s, a)``. Both parts
are state-action rewards, defined through the next state ``s' = f(s, a)`` under the known
CartPole-v1 dynamics (:func:`envs.cartpole.dynamics.step`). Rewards are dimensionless, per
0.02 s step::

    R_task(s, a)    = 1 - (theta' / theta_max)^2          if s' is not terminal   (in [0, 1])
                    = TERMINATION_REWARD  (= -10)          if s' is terminal

    R_strat_i(s, a) = - w_x_i * ((x' - x_pref_i) / x_max)^2
                      - w_omega_i * (theta_dot' / OMEGA_SCALE)^2

with ``x'`` in metres, ``theta'`` in radians, ``theta_dot'`` in rad/s, ``theta_max`` = 12 degrees =
0.2094 rad and ``x_max`` = 2.4 m (CartPole-v1's termination thresholds) and ``OMEGA_SCALE`` =
1 rad/s.
The strategy part is the same formula whether or not ``s'`` is terminal.

The default four demonstrators (:data:`DEFAULT_DEMONSTRATORS`):

=== ========= ============ ======= =========== ===========================================
id  name      x_pref (m)   w_x     w_omega     behaviour
=== ========= ============ ======= =========== ===========================================
0   left      -1.0         1.0     0.5         balances with the cart parked left of centre
1   centre     0.0         1.0     0.5         balances at the centre, damps the pole's swing
2   right     +1.0         1.0     0.5         balances with the cart parked right of centre
3   relaxed    0.0         0.1     0.0         tolerates swinging and drifting; only a weak
                                               pull to the centre keeps it off the track's ends
=== ========= ============ ======= =========== ===========================================

Ids beyond 3 (for experiments with more demonstrators) are generated deterministically by
:func:`get_demonstrator`: ``x_pref`` spread over [-1.5, 1.5] m by a golden-ratio sequence,
``w_x = 1`` and ``w_omega`` alternating between 0.5 (even ids) and 0 (odd ids).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from envs.cartpole import dynamics
from envs.errors import EnvInputError

TERMINATION_REWARD: float = -10.0
"""Task reward of a transition into a terminal state (pole past 12 degrees or cart off track)."""
OMEGA_SCALE: float = 1.0
"""rad/s: the pole angular velocity at which the oscillation penalty equals ``w_omega``."""

RewardPart = Literal["total", "task", "strategy"]
_PARTS = ("total", "task", "strategy")


@dataclass(frozen=True)
class DemonstratorSpec:
    """Strategy parameters of one demonstrator.

    Attributes:
        name: short human-readable name.
        x_pref: preferred cart position, metres.
        w_x: weight of the squared position error ``((x' - x_pref) / 2.4 m)^2`` (reward per step).
        w_omega: weight of the squared pole angular velocity ``(theta_dot' / 1 rad/s)^2``.
    """

    name: str
    x_pref: float
    w_x: float
    w_omega: float


DEFAULT_DEMONSTRATORS: tuple[DemonstratorSpec, ...] = (
    DemonstratorSpec("left", x_pref=-1.0, w_x=1.0, w_omega=0.5),
    DemonstratorSpec("centre", x_pref=0.0, w_x=1.0, w_omega=0.5),
    DemonstratorSpec("right", x_pref=1.0, w_x=1.0, w_omega=0.5),
    DemonstratorSpec("relaxed", x_pref=0.0, w_x=0.1, w_omega=0.0),
)

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def _check_demonstrator(demonstrator: object) -> int:
    if isinstance(demonstrator, (bool, np.bool_)) or not isinstance(
        demonstrator, (int, np.integer)
    ):
        raise EnvInputError(
            f"demonstrator must be a non-negative integer id, got {demonstrator!r}"
        )
    if demonstrator < 0:
        raise EnvInputError(f"demonstrator must be a non-negative integer id, got {demonstrator}")
    return int(demonstrator)


def get_demonstrator(demonstrator: int) -> DemonstratorSpec:
    """The strategy of demonstrator ``demonstrator`` (ids 0-3 are :data:`DEFAULT_DEMONSTRATORS`).

    An id's spec never depends on how many demonstrators an experiment uses, so demonstrator ``i``
    means the same thing in a 2-demonstrator and in a 6-demonstrator data set.
    """
    i = _check_demonstrator(demonstrator)
    if i < len(DEFAULT_DEMONSTRATORS):
        return DEFAULT_DEMONSTRATORS[i]
    # Golden-ratio sequence: well spread preferred positions for any number of extra ids.
    frac = (i * _GOLDEN) % 1.0
    return DemonstratorSpec(
        f"generated-{i}", x_pref=round(-1.5 + 3.0 * frac, 6), w_x=1.0,
        w_omega=0.5 if i % 2 == 0 else 0.0,
    )


def strategy_params(demonstrators: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-row ``(x_pref, w_x, w_omega)`` float64 arrays for an int array of demonstrator ids."""
    ids = np.asarray(demonstrators)
    uniq, inverse = np.unique(ids, return_inverse=True)
    specs = [get_demonstrator(int(i)) for i in uniq]
    table = np.array([[s.x_pref, s.w_x, s.w_omega] for s in specs], dtype=np.float64)
    rows = table[inverse.reshape(ids.shape)]
    return rows[..., 0], rows[..., 1], rows[..., 2]


def transition_reward(
    next_states: np.ndarray,
    terminated: np.ndarray,
    x_pref: np.ndarray | float,
    w_x: np.ndarray | float,
    w_omega: np.ndarray | float,
    part: RewardPart = "total",
) -> np.ndarray:
    """Ground-truth reward of transitions given their next states (the formulas of the module doc).

    Args:
        next_states: ``[..., 4]`` next states ``s'``.
        terminated: ``[...]`` bool, whether ``s'`` is terminal.
        x_pref, w_x, w_omega: strategy parameters broadcastable to ``[...]``.
        part: ``"total"``, ``"task"`` or ``"strategy"``.

    Returns:
        ``[...]`` float64 rewards.
    """
    next_states = np.asarray(next_states, dtype=np.float64)
    task = np.where(
        terminated,
        TERMINATION_REWARD,
        1.0 - np.square(next_states[..., 2] / dynamics.THETA_THRESHOLD),
    )
    if part == "task":
        return task
    strat = -(
        w_x * np.square((next_states[..., 0] - x_pref) / dynamics.X_THRESHOLD)
        + w_omega * np.square(next_states[..., 3] / OMEGA_SCALE)
    )
    if part == "strategy":
        return strat
    return task + strat


def check_states(states: object, name: str = "states") -> np.ndarray:
    """Validate ``[n, 4]`` finite states; returns them as float64."""
    try:
        arr = np.asarray(states, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise EnvInputError(f"{name} must be a numeric array of shape [n, 4]: {err}") from None
    if arr.ndim != 2 or arr.shape[1] != dynamics.STATE_DIM:
        raise EnvInputError(f"{name} must have shape [n, 4], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EnvInputError(f"{name} must be finite (no NaN or inf)")
    return arr


def true_reward(
    states: np.ndarray, demonstrator: int, part: RewardPart = "total"
) -> np.ndarray:
    """Ground-truth reward of both actions at each state, for one demonstrator.

    Args:
        states: ``[n, 4]`` states ``s`` (x m, x_dot m/s, theta rad, theta_dot rad/s).
        demonstrator: demonstrator id (see :func:`get_demonstrator`).
        part: ``"total"`` (``R_i``), ``"task"`` (``R_task``, the same for every demonstrator) or
            ``"strategy"`` (``R_strat_i``); ``total == task + strategy``.

    Returns:
        ``[n, 2]`` float64: column ``a`` is the reward of taking action ``a`` at the state, computed
        from ``s' = f(s, a)`` under CartPole-v1's dynamics.
    """
    arr = check_states(states)
    if part not in _PARTS:
        raise EnvInputError(f"part must be one of {_PARTS}, got {part!r}")
    spec = get_demonstrator(demonstrator)
    actions = np.arange(dynamics.N_ACTIONS)
    next_states, terminated = dynamics.step(arr[:, None, :], actions[None, :])
    return transition_reward(
        next_states, terminated, spec.x_pref, spec.w_x, spec.w_omega, part=part
    )
