"""Synthetic rover planners: ground-truth rewards and exactly soft-optimal (Boltzmann) choices.

Reward of planner ``i`` for choosing waypoint ``a`` in state ``s`` (features ``f = f(s, a)``,
:data:`envs.mars.features.FEATURE_NAMES`), in nats (the Boltzmann inverse temperature is 1)::

    R_i(s, a)    = R_task(s, a) + R_strat_i(s, a)
    R_task(s, a) = - W_LEN * added_distance_pct
                   - [step >= 1] * W_GOAL * goal_distance_pct   (last decision: end near goal)
    R_strat_i    = - sum_k w_ik * seg1_k  - LOOKAHEAD * sum_k w_ik * seg2_k  - w_i,turn * turn_deg

with ``k`` over (unknown_pct, roughness_max_deg, roughness_mean_deg, pitch_max_deg, roll_max_deg)
and non-negative planner weights ``w_i`` (per percent / per degree). Segment 2 (candidate -> goal)
is the route still to drive, weighted by ``LOOKAHEAD = 0.5`` because it is only prospective.

Decisions are soft-optimal (maximum-entropy RL, discount ``GAMMA = 0.99``). The episode has two
decisions, step 0 (midpoint ``m``) and step 1 (end ``e``), after which it terminates::

    Q_1(m, e) = R_i(s_1(m), e)                                  (terminal: no bootstrap)
    V_1(m)    = (1 / beta) logsumexp_e (beta Q_1(m, e))
    Q_0(m)    = R_i(s_0, m) + GAMMA * V_1(m)
    pi_t(a)   = softmax(beta Q_t(., a))

Tractability: ``Q_1`` for every midpoint needs 4096 x 4096 segments. ``V_1(m)`` is computed exactly
for the ``top_k`` midpoints (default 32) ranked by ``R_i(s_0, m) + GAMMA * Q_1(m, e_g)``, where
``e_g`` is the waypoint nearest to the goal; for every other midpoint ``V_1(m)`` is replaced by
``Q_1(m, e_g)``, a lower bound of the soft value (one term of the logsumexp). Those midpoints are
the unattractive ones, so the policy mass they carry is small either way. Step-1 choices are exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp, softmax

from envs.errors import EnvInputError
from envs.mars.features import (
    DEFAULT_CACHE,
    FEATURE_NAMES,
    IDX,
    N_SAMPLES,
    FeatureCache,
    action_features,
    pair_features,
)
from envs.mars.grid import WaypointGrid, build_grid
from envs.mars.state import STEP, make_state
from envs.mars.terrain import Terrain, check_inside

#: Task weight on added distance, per percent.
W_LEN = 0.2
#: Task weight on the end waypoint's distance to the goal (last decision), per percent.
W_GOAL = 2.0
#: Weight of the prospective segment 2 relative to segment 1.
LOOKAHEAD = 0.5
#: Discount between the two decisions.
GAMMA = 0.99
#: Midpoints whose step-1 soft value is computed exactly.
TOP_K = 32

_SEG = ("unknown_pct", "roughness_max_deg", "roughness_mean_deg", "pitch_max_deg", "roll_max_deg")


@dataclass(frozen=True)
class Planner:
    """A synthetic rover planner: non-negative strategy weights (per % or per degree).

    Attributes:
        name: label.
        unknown: weight on ``seg*_unknown_pct``.
        roughness_max, roughness_mean: on ``seg*_roughness_max_deg`` / ``seg*_roughness_mean_deg``.
        pitch, roll: on ``seg*_pitch_max_deg`` / ``seg*_roll_max_deg``.
        turn: on ``turn_deg``.
        beta: Boltzmann inverse temperature (rationality), 1 by default.
    """

    name: str
    unknown: float = 0.0
    roughness_max: float = 0.0
    roughness_mean: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    turn: float = 0.0
    beta: float = 1.0

    def __post_init__(self) -> None:
        for k in ("unknown", "roughness_max", "roughness_mean", "pitch", "roll", "turn"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise EnvInputError(f"Planner.{k} must be a finite weight >= 0, got {v!r}")
        if not (np.isfinite(self.beta) and self.beta > 0):
            raise EnvInputError(f"Planner.beta must be a positive finite number, got {self.beta!r}")

    def strategy_weights(self) -> np.ndarray:
        """``[F]`` float64 cost weights of the strategy part: ``R_strat = -features @ w``."""
        w = np.zeros(len(FEATURE_NAMES))
        per = (self.unknown, self.roughness_max, self.roughness_mean, self.pitch, self.roll)
        for name, v in zip(_SEG, per):
            w[IDX[f"seg1_{name}"]] = v
            w[IDX[f"seg2_{name}"]] = LOOKAHEAD * v
        w[IDX["turn_deg"]] = self.turn
        return w


#: The default planners: each emphasises a different safety concern (weights sized so the
#: emphasised feature spans 10-30 nats over the candidates of a typical sol, which makes the
#: planners deliberate: tens of plausible midpoints, not thousands).
PLANNERS: tuple[Planner, ...] = (
    Planner("data-cautious", unknown=0.25),
    Planner("smooth-ride", roughness_max=0.35, roughness_mean=1.5),
    Planner("pitch-averse", pitch=0.75),
    Planner("roll-averse", roll=0.75),
    Planner("gentle-turns", turn=0.15),
    Planner("direct"),
    Planner("all-round", unknown=0.075, roughness_max=0.12, roughness_mean=0.45, pitch=0.2,
            roll=0.2, turn=0.035),
    Planner("tip-over-averse", roughness_max=0.18, pitch=0.36, roll=0.36),
)


def default_planners(n: int = len(PLANNERS), seed: int = 0) -> tuple[Planner, ...]:
    """``n`` planners: the first ``min(n, 8)`` of :data:`PLANNERS`, then seeded random mixtures."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise EnvInputError(f"n_planners must be an integer >= 1, got {n!r}")
    out = list(PLANNERS[: int(n)])
    rng = np.random.default_rng(seed)
    scale = np.array([0.25, 0.35, 1.5, 0.75, 0.75, 0.15])
    while len(out) < n:
        w = rng.dirichlet(np.full(6, 0.5)) * scale * 1.5
        out.append(Planner(f"mixture-{len(out)}", *map(float, w)))
    return tuple(out)


def resolve_planner(planner: int | Planner, planners: tuple[Planner, ...] = PLANNERS) -> Planner:
    """A :class:`Planner` from an index into ``planners`` (or the planner itself)."""
    if isinstance(planner, Planner):
        return planner
    if isinstance(planner, (bool, np.bool_)) or not isinstance(planner, (int, np.integer)):
        raise EnvInputError(f"planner must be an index in 0..{len(planners) - 1} or a Planner, "
                            f"got {planner!r}")
    if not 0 <= int(planner) < len(planners):
        raise EnvInputError(f"planner must be an index in 0..{len(planners) - 1}, got {planner}")
    return planners[int(planner)]


def _xp_weights(like, w: np.ndarray):
    # Accept torch tensors as well as numpy arrays without importing torch for numpy callers.
    if type(like).__module__.split(".")[0] == "torch":
        import torch

        return torch.as_tensor(w, dtype=like.dtype, device=like.device)
    return w.astype(np.result_type(like.dtype, np.float32), copy=False)


def true_reward(features, state, planner: int | Planner, part: str = "total",
                planners: tuple[Planner, ...] = PLANNERS):
    """Ground-truth reward of every action.

    Args:
        features: ``[..., A, F]`` action features (numpy or torch).
        state: ``[..., 9]`` states (layout :mod:`envs.mars.state`); only ``step`` is used.
        planner: index into ``planners`` or a :class:`Planner`.
        part: ``"total"`` (task + strategy), ``"task"`` or ``"strategy"``.

    Returns:
        ``[..., A]`` rewards in nats, same array type as ``features``.
    """
    if part not in ("total", "task", "strategy"):
        raise EnvInputError(f"part must be 'total', 'task' or 'strategy', got {part!r}")
    if features.shape[-1] != len(FEATURE_NAMES):
        raise EnvInputError(f"features must have shape [..., A, {len(FEATURE_NAMES)}], "
                            f"got {tuple(features.shape)}")
    if state.shape[-1] != 9 or tuple(state.shape[:-1]) != tuple(features.shape[:-2]):
        raise EnvInputError(f"state must have shape {tuple(features.shape[:-2]) + (9,)}, "
                            f"got {tuple(state.shape)}")
    p = resolve_planner(planner, planners)
    out = 0.0
    if part in ("total", "task"):
        last = (state[..., STEP] >= 1)[..., None]
        out = -W_LEN * features[..., IDX["added_distance_pct"]] - W_GOAL * (
            features[..., IDX["goal_distance_pct"]] * last
        )
    if part in ("total", "strategy"):
        w = _xp_weights(features, p.strategy_weights())
        out = out - features @ w
    return out


@dataclass
class SoftQ:
    """Soft-optimal values of one planner at the start of an episode.

    Attributes:
        r0: ``[A]`` reward of each midpoint at step 0.
        v1: ``[A]`` step-1 soft value of each midpoint (exact where ``exact``, else a lower bound).
        q0: ``[A]`` ``r0 + GAMMA * v1``.
        exact: ``[A]`` bool, where ``v1`` is exact.
        features0: ``[A, F]`` step-0 action features; ``state0``: ``[9]``.
    """

    r0: np.ndarray
    v1: np.ndarray
    q0: np.ndarray
    exact: np.ndarray
    features0: np.ndarray
    state0: np.ndarray


def soft_q0(terrain: Terrain, start: object, goal: object, planner: int | Planner, *,
            grid: WaypointGrid | None = None, top_k: int = TOP_K, gamma: float = GAMMA,
            n_samples: int = N_SAMPLES, cache: FeatureCache | None = None,
            planners: tuple[Planner, ...] = PLANNERS) -> SoftQ:
    """Soft-optimal step-0 Q of ``planner`` for the episode ``start -> ? -> ? (goal)``.

    See the module docstring for the equations and the top-K approximation. Positions in metres.
    """
    cache = DEFAULT_CACHE if cache is None else cache
    grid = build_grid(terrain) if grid is None else grid
    p = resolve_planner(planner, planners)
    s = np.array(check_inside(terrain, start, "start"))
    g = np.array(check_inside(terrain, goal, "goal"))
    if isinstance(top_k, bool) or int(top_k) != top_k or top_k < 0:
        raise EnvInputError(f"top_k must be an integer >= 0, got {top_k!r}")
    ref = float(np.hypot(*(g - s)))
    f0 = action_features(terrain, s, g, grid=grid, ref_distance=ref, n_samples=n_samples,
                         cache=cache)
    s0 = make_state(terrain, grid, s, g, 0, n_samples, cache)
    r0 = true_reward(f0, s0, p).astype(np.float64)
    # Lower bound for every midpoint: the step-1 Q of going straight to the goal's waypoint.
    e_g = grid.xy[grid.nearest_action(g)]
    f_lb = pair_features(terrain, grid.xy, np.broadcast_to(e_g, grid.xy.shape), g,
                         ref_distance=ref, n_samples=n_samples, cache=cache)
    s1_step = np.zeros((grid.n_actions, 9), dtype=np.float32)
    s1_step[:, STEP] = 1
    v1 = true_reward(f_lb[:, None, :], s1_step, p)[:, 0].astype(np.float64)
    exact = np.zeros(grid.n_actions, dtype=bool)
    order = np.argsort(-(r0 + gamma * v1), kind="stable")[: int(top_k)]
    s1 = s0.copy()
    s1[STEP] = 1
    for m in order:
        f1 = action_features(terrain, grid.xy[m], g, grid=grid, ref_distance=ref,
                             n_samples=n_samples, cache=cache)
        q1 = true_reward(f1, s1, p).astype(np.float64)
        v1[m] = logsumexp(p.beta * q1) / p.beta
        exact[m] = True
    return SoftQ(r0, v1, r0 + gamma * v1, exact, f0, s0)


@dataclass
class Demonstration:
    """One planner's three-waypoint path and everything the dataset stores about it.

    Attributes:
        actions: ``[2]`` int64 (midpoint, end) action indices.
        waypoints: ``[3, 2]`` metres: start, midpoint, end.
        states: ``[3, 9]`` float32: s_0, s_1, s_2 (terminal).
        features: ``[3, A, F]`` float32 action features at s_0, s_1, s_2.
        q: ``[2, A]`` soft-optimal Q at s_0 and s_1.
    """

    actions: np.ndarray
    waypoints: np.ndarray
    states: np.ndarray
    features: np.ndarray
    q: np.ndarray


def demonstrate(terrain: Terrain, start: object, goal: object, planner: int | Planner,
                rng: np.random.Generator | int | None = None, *, grid: WaypointGrid | None = None,
                top_k: int = TOP_K, gamma: float = GAMMA, n_samples: int = N_SAMPLES,
                cache: FeatureCache | None = None,
                planners: tuple[Planner, ...] = PLANNERS) -> Demonstration:
    """Sample a Boltzmann-rational path ``start -> midpoint -> end`` of ``planner``.

    Args:
        terrain: the terrain as the rover knows it (occluded); positions in metres.
        rng: seed or Generator for the two Boltzmann draws.
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    cache = DEFAULT_CACHE if cache is None else cache
    grid = build_grid(terrain) if grid is None else grid
    p = resolve_planner(planner, planners)
    sq = soft_q0(terrain, start, goal, p, grid=grid, top_k=top_k, gamma=gamma,
                 n_samples=n_samples, cache=cache)
    s = np.array(check_inside(terrain, start, "start"))
    g = np.array(check_inside(terrain, goal, "goal"))
    ref = float(np.hypot(*(g - s)))
    a0 = int(rng.choice(grid.n_actions, p=softmax(p.beta * sq.q0)))
    m = grid.xy[a0]
    s1 = make_state(terrain, grid, m, g, 1, n_samples, cache)
    f1 = action_features(terrain, m, g, grid=grid, ref_distance=ref, n_samples=n_samples,
                         cache=cache)
    q1 = true_reward(f1, s1, p).astype(np.float64)
    a1 = int(rng.choice(grid.n_actions, p=softmax(p.beta * q1)))
    e = grid.xy[a1]
    s2 = make_state(terrain, grid, e, g, 2, n_samples, cache)
    f2 = action_features(terrain, e, g, grid=grid, ref_distance=ref, n_samples=n_samples,
                         cache=cache)
    return Demonstration(
        actions=np.array([a0, a1], dtype=np.int64),
        waypoints=np.stack([s, m, e]),
        states=np.stack([sq.state0, s1, s2]),
        features=np.stack([sq.features0, f1, f2]),
        q=np.stack([sq.q0, q1]),
    )
