"""Boltzmann-rational CartPole experts built on a short-horizon planner over the known dynamics.

For demonstrator ``i`` and state ``s`` the planner computes

    Q_i(s, a_0) = max over a_1..a_{H-1} of
                  sum_{k=0}^{H-1} gamma^k R_i(s_k, a_k) + gamma^H * h_i(s_H)  [if s_H not terminal]

by exhaustive lookahead over all ``2^H`` action sequences, expanded as a tree so that the cost is
``2^(H+1)`` dynamics steps per state, vectorised in numpy over the states and the tree. A transition
into a terminal state ends the branch: it earns its (termination) reward and nothing afterwards.

The leaf value ``h_i`` is an LQR approximation of the value of ``R_i``: the CartPole dynamics are
linearised about the upright equilibrium, the quadratic costs of ``R_i`` (pole angle, distance to
``x_pref_i``, angular velocity) become the state cost, a small control cost stands in for the
bang-bang actuator, and the discounted Riccati equation gives ``P_i``. Then
``h_i(s) = 1 / (1 - gamma) - (s - s*_i)^T P~_i (s - s*_i)``, where ``s*_i = (x_pref_i, 0, 0, 0)``
and the ``1 / (1 - gamma)`` is the discounted "alive" part of the task reward. The lookahead handles
what the linearisation misses (the saturating force, termination); the leaf value lets a 0.16 s
horizon see the slower cart-position dynamics.

The expert acts with ``a ~ softmax(beta * Q_i(s, .))`` using a seeded numpy ``Generator``.

Measured with the defaults (``H = 8``, ``gamma = 0.99``, ``beta = 20``) on the default data set (60
episodes of 500 steps): every episode of every demonstrator lasts the full 500 steps; the mean
probability of the chosen-most action is about 0.84, so the experts are rational but not
deterministic. After the first 2 s the mean cart position per episode is -1.00 +- 0.03 m (left),
0.01 +- 0.04 (centre), 0.99 +- 0.04 (right), 0.06 +- 0.13 (relaxed), and the RMS pole angular
velocity is about 0.20 rad/s for the first three against 0.34 +- 0.01 rad/s for the relaxed one.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.linalg
import scipy.special

from envs.cartpole import dynamics
from envs.cartpole.demonstrators import (
    OMEGA_SCALE,
    DemonstratorSpec,
    check_states,
    get_demonstrator,
    strategy_params,
    transition_reward,
)
from envs.errors import EnvInputError

DEFAULT_HORIZON: int = 8
"""Lookahead depth in steps (0.16 s)."""
DEFAULT_GAMMA: float = 0.99
"""Discount of the planner (the spec's gamma)."""
DEFAULT_BETA: float = 20.0
"""Rationality (inverse temperature) of the Boltzmann experts, per unit of reward."""
CONTROL_COST: float = 1e-3
"""LQR control cost per N^2 used only to shape the leaf value (the true rewards have none)."""


@cache
def _linearisation() -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``(A [4,4], B [4,1])`` of one Euler step at the upright equilibrium, force in N."""
    eps = 1e-6
    zero = np.zeros(dynamics.STATE_DIM)
    a = np.empty((dynamics.STATE_DIM, dynamics.STATE_DIM))
    for j in range(dynamics.STATE_DIM):
        d = np.zeros(dynamics.STATE_DIM)
        d[j] = eps
        a[:, j] = (dynamics.step_force(zero + d, 0.0) - dynamics.step_force(zero - d, 0.0)) / (
            2 * eps
        )
    b = (dynamics.step_force(zero, eps) - dynamics.step_force(zero, -eps)) / (2 * eps)
    return a, b[:, None]


@cache
def leaf_value_matrix(spec: DemonstratorSpec, gamma: float = DEFAULT_GAMMA) -> np.ndarray:
    """``P~_i`` ``[4, 4]``: the quadratic cost-to-go of ``R_i`` after a leaf state (see module doc).

    Rewards are earned on next states, so the cost-to-go from ``s_H`` is
    ``sum_{t>=1} gamma^(t-1) c(s_{H+t}) = (V(s_H) - c(s_H)) / gamma`` with ``V = s^T P s`` the
    discounted LQR value (``P`` from the Riccati equation of ``sqrt(gamma) A, sqrt(gamma) B``).
    """
    a, b = _linearisation()
    q = np.diag(
        [
            spec.w_x / dynamics.X_THRESHOLD**2,
            0.0,
            1.0 / dynamics.THETA_THRESHOLD**2,
            spec.w_omega / OMEGA_SCALE**2,
        ]
    )
    sg = np.sqrt(gamma)
    p = scipy.linalg.solve_discrete_are(sg * a, sg * b, q, np.array([[CONTROL_COST]]))
    return (p - q) / gamma


def _check_horizon_gamma(horizon: int, gamma: float) -> None:
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not (
        1 <= horizon <= 14
    ):
        raise EnvInputError(f"horizon must be an integer in 1..14, got {horizon!r}")
    if not (0.0 < float(gamma) < 1.0):
        raise EnvInputError(f"gamma must be a number in (0, 1), got {gamma!r}")


def planner_q(
    states: np.ndarray,
    demonstrators: np.ndarray | int,
    horizon: int = DEFAULT_HORIZON,
    gamma: float = DEFAULT_GAMMA,
) -> np.ndarray:
    """Lookahead Q values ``Q_i(s, a)`` of both actions, one demonstrator per state.

    Args:
        states: ``[n, 4]`` states (float64 for exact dynamics).
        demonstrators: ``[n]`` int demonstrator ids, or one id for all states.
        horizon: lookahead depth ``H`` in steps (tree of ``2^H`` leaves per state).
        gamma: discount.

    Returns:
        ``[n, 2]`` float64, in units of (discounted) reward.
    """
    s0 = check_states(states)
    _check_horizon_gamma(horizon, gamma)
    n = s0.shape[0]
    ids = np.broadcast_to(np.asarray(demonstrators), (n,))
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise EnvInputError(f"demonstrators must be integer ids, got dtype {ids.dtype}")
    if n == 0:
        return np.zeros((0, dynamics.N_ACTIONS))
    x_pref, w_x, w_omega = (p[:, None] for p in strategy_params(ids))

    cur = s0[:, None, :]  # [n, m, 4], m = 2^depth nodes per state
    cum = np.zeros((n, 1))
    alive = np.ones((n, 1), dtype=bool)
    disc = 1.0
    actions = np.arange(dynamics.N_ACTIONS)
    for _ in range(horizon):
        # Children of every node: index = parent * 2 + action, so the first action is the top bit.
        nxt, term = dynamics.step(cur[:, :, None, :], actions[None, None, :])
        r = transition_reward(nxt, term, x_pref[..., None], w_x[..., None], w_omega[..., None])
        m = cur.shape[1] * 2
        cum = (cum[:, :, None] + disc * np.where(alive[:, :, None], r, 0.0)).reshape(n, m)
        alive = (alive[:, :, None] & ~term).reshape(n, m)
        cur = nxt.reshape(n, m, dynamics.STATE_DIM)
        disc *= gamma

    # Leaf value: LQR cost-to-go around each demonstrator's own set point.
    dev = cur.copy()
    dev[..., 0] -= x_pref
    p_tilde = np.stack([leaf_value_matrix(get_demonstrator(int(i)), gamma) for i in ids])
    quad = np.einsum("nmi,nij,nmj->nm", dev, p_tilde, dev)
    leaf = cum + disc * np.where(alive, 1.0 / (1.0 - gamma) - quad, 0.0)
    return leaf.reshape(n, dynamics.N_ACTIONS, -1).max(axis=-1)


def action_probabilities(
    states: np.ndarray,
    demonstrators: np.ndarray | int,
    beta: float = DEFAULT_BETA,
    horizon: int = DEFAULT_HORIZON,
    gamma: float = DEFAULT_GAMMA,
) -> np.ndarray:
    """Boltzmann policy ``softmax(beta * Q_i(s, .))`` of the experts: ``[n, 2]`` probabilities."""
    if not (np.isfinite(beta) and beta >= 0):
        raise EnvInputError(f"beta must be a finite number >= 0, got {beta!r}")
    q = planner_q(states, demonstrators, horizon=horizon, gamma=gamma)
    return scipy.special.softmax(beta * q, axis=-1)


def sample_actions(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw one action per row of ``probs [n, 2]`` with one uniform per row: ``[n]`` int64."""
    u = rng.random(probs.shape[0])
    # Inverse-CDF on two actions: action 1 iff u >= P(action 0).
    return (u >= probs[:, 0]).astype(np.int64)


class BoltzmannExpert:
    """A single Boltzmann-rational expert for one demonstrator (for rollouts in a Gymnasium env).

    Args:
        demonstrator: demonstrator id.
        beta, horizon, gamma: see :func:`action_probabilities`.
        seed: seed of the expert's own ``numpy.random.Generator`` (or pass ``rng``).
    """

    def __init__(
        self,
        demonstrator: int,
        beta: float = DEFAULT_BETA,
        horizon: int = DEFAULT_HORIZON,
        gamma: float = DEFAULT_GAMMA,
        seed: int | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        get_demonstrator(demonstrator)  # validates the id
        self.demonstrator = int(demonstrator)
        self.beta, self.horizon, self.gamma = float(beta), int(horizon), float(gamma)
        _check_horizon_gamma(self.horizon, self.gamma)
        self.rng = rng if rng is not None else np.random.default_rng(seed)

    def q_values(self, states: np.ndarray) -> np.ndarray:
        """``[n, 2]`` planner Q values at ``[n, 4]`` states."""
        return planner_q(states, self.demonstrator, self.horizon, self.gamma)

    def probs(self, states: np.ndarray) -> np.ndarray:
        """``[n, 2]`` action probabilities at ``[n, 4]`` states."""
        return action_probabilities(states, self.demonstrator, self.beta, self.horizon, self.gamma)

    def act(self, state: np.ndarray) -> int:
        """Sample an action at one ``[4]`` state."""
        p = self.probs(np.asarray(state, dtype=np.float64).reshape(1, -1))
        return int(sample_actions(p, self.rng)[0])
