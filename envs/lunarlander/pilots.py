"""The pilots of heterogeneous Lunar Lander: Boltzmann controllers with known ground-truth rewards.

Observations are Gymnasium's LunarLander ``[8]`` vector ``s = (x, y, vx, vy, theta, omega, l1, l2)``
in its own scaled units: ``x`` in half-widths of the viewport from the pad's centre (the pad spans
``|x| <= 0.2``, the episode ends at ``|x| >= 1``), ``y`` in half-heights above the pad's surface
(the lander starts at ``y ~ 1.4`` and stands on the pad at ``y ~ 0``), ``vx = 0.2 v_x`` and
``vy = 0.133 v_y`` with ``v`` in m/s (Gymnasium's scaling), ``theta`` in radians (counter-clockwise
positive), ``omega = 0.4 * angular velocity`` in rad/s, and ``l1``, ``l2`` the legs' ground contact
(0 or 1). Actions: 0 no-op, 1 left engine, 2 main engine, 3 right engine. One step is 0.02 s.

Rewards
-------
Every pilot ``i`` shares the **task** (land softly on the pad, do not crash) and has its own
**strategy**. Its ground-truth reward of a transition ``(s, a, s')`` that ends an episode or not
(``terminated``) is ``R_i(s, a, s') = R_task(s, a, s') + R_strat_i(s')``, in points per step,
the scale of Gymnasium's own reward::

    R_task(s, a, s') = phi(s') - phi(s)                                   (shaping)
                       - 0.3 [a = 2] - 0.03 [a in {1, 3}]                 (fuel)
                       + 100 [landed(s')] - 100 [crashed(s')]             (outcome)

    phi(s) = -100 sqrt(x^2 + y^2) - 100 sqrt(vx^2 + vy^2) - 100 |theta| + 10 l1 + 10 l2

``phi`` and the fuel costs are Gymnasium's. The outcome is read from ``s'`` and ``terminated``: a
lander that Box2D has put to sleep has exactly zero velocity, so ``at_rest(s') = terminated and
vx' = vy' = omega' = 0``; ``landed = at_rest and |x'| <= 0.2`` (on the flat pad) and ``crashed =
terminated and not at_rest`` (the body touched the ground, or the lander left the screen). Coming
to rest off the pad earns neither. (Gymnasium's own reward gives +100 for coming to rest anywhere,
and replaces the step's shaping by the +-100; its leg flags are no guide to the final state: a lander
asleep on the pad may report ``l1 = l2 = 0``.)

The strategy terms depend on ``(s', terminated)`` only; ``air(s') = [l1' = 0 and l2' = 0]`` (no
leg on the ground), ``end = [terminated]`` and ``c(d) = min(d, SIDE_CAP)``::

    left   (0)  R_strat = -W_SIDE c(max(0, x' + X_SIDE)) air(s') - W_SPOT c(|x' + X_SIDE|) end
                fly no further right than x = -0.1, and end the episode there
    right  (1)  R_strat = -W_SIDE c(max(0, X_SIDE - x')) air(s') - W_SPOT c(|x' - X_SIDE|) end
                the mirror image, about x = +0.1
    fast   (2)  R_strat = -W_FAST max(0, vy' + V_FAST) [y' > Y_HIGH]
                descend at least at V_FAST while high
    gentle (3)  R_strat = -W_GENTLE max(0, -vy' - V_GENTLE) air(s')
                never descend faster than V_GENTLE in flight

with ``X_SIDE = 0.1``, ``SIDE_CAP = 0.2``, ``W_SIDE = 5``, ``W_SPOT = 1000``, ``W_FAST = 5``,
``V_FAST = 0.5``, ``Y_HIGH = 0.4``, ``W_GENTLE = 12``, ``V_GENTLE = 0.3`` (the constants of this
module). The cap keeps an episode that leaves the screen, or hovers to the time limit, from
swamping a side pilot's return. ``R_task`` is a function of ``(s, a, s', terminated)``,
``R_strat_i`` of ``(s', terminated)`` (of ``s'`` alone for the fast and gentle pilots); every term
but the landing bonus is a penalty, so no pilot gains by prolonging an episode.

Pilots
------
Each pilot is Gymnasium's ``heuristic`` landing controller (``gymnasium/envs/box2d/lunar_lander.py``)
with its own set points, made stochastic. For pilot ``i`` at observation ``s``::

    ramp      = clip((y - 0.3) / 0.4, 0, 1)                       1 high up, 0 near the ground
    x_t       = x_land_i + x_path_i * ramp                          where it wants to be
    angle_t   = clip(0.5 (x - x_t) + 1.5 vx, -0.4, 0.4)
    hover_t   = -0.1 + 0.55 |x - x_t| + |vx| + hold_i * max(0, sign(x_path_i) (x_t - x))
    vy_t      = max(g_i (hover_t - y), -vmax_i)
    angle_do  = 0.5 (angle_t - theta) - omega
    hover_do  = 0.5 (vy_t - vy)
    (a leg on the ground: angle_do = 0, hover_do = -0.5 vy)
    score     = (0.05, angle_do, hover_do, -angle_do)               for actions 0, 1, 2, 3
    pi_i(a|s) = softmax(beta * score)_a,   beta = 100

The argmax of ``score`` is Gymnasium's heuristic's choice (its 0.05 dead band is the no-op's score);
``x_t`` and the ``hold`` term (stay high while on the pad's side of the approach path) make the side
pilots come in from their side, ``-0.1`` in ``hover_t`` makes every pilot touch down instead of
hovering just above its target, and ``g`` / ``vmax`` set how fast the pilot descends.

=== ======= ======== ======== ===== ==== ====== ===============================================
id  name    x_land   x_path   hold  g    vmax   behaviour
=== ======= ======== ======== ===== ==== ====== ===============================================
0   left    -0.05    -0.4     1.0   1.0  inf    keeps height while right of its path, comes in
                                                from the left, lands on the pad's left half
1   right   0        +0.4     1.0   1.0  inf    the mirror image, on the right half
2   fast    0        0        0     1.0  inf    Gymnasium's heuristic's descent, straight down
3   gentle  0        0        0     0.5  0.25   descends at most at 0.25
=== ======= ======== ======== ===== ==== ====== ===============================================

The side pilots' ``x_land`` differ (-0.05 and 0, not +-0.05) because Gymnasium's side engines push
with an orientation-dependent torque (its docstring's first "bug"): with ``x_land = +-0.05`` the
left pilot ended its episodes at ``x = -0.12`` on average and the right one at ``+0.23``, often
sliding off the pad; with these values they end at about -0.12 and +0.09.

Only ids 0-3 exist (an id beyond them is an :class:`envs.errors.EnvInputError`). The measured
rationality matrix, landing and crash rates and the PERMANOVA of the pilots' behaviours are in
``docs/lunarlander.md`` with the commands that measure them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.special

from envs.errors import EnvInputError

OBS_DIM: int = 8
N_ACTIONS: int = 4
NOOP, LEFT_ENGINE, MAIN_ENGINE, RIGHT_ENGINE = range(N_ACTIONS)

PAD_HALF_WIDTH: float = 0.2
"""Half-width of the flat landing pad in observation units of ``x`` (Gymnasium's helipad)."""
LANDING_BONUS: float = 100.0
"""Task reward of coming to rest on the pad."""
CRASH_PENALTY: float = -100.0
"""Task reward of a crash (body on the ground) or of leaving the screen."""
MAIN_ENGINE_COST: float = 0.3
"""Fuel cost of one step of the main engine (Gymnasium's)."""
SIDE_ENGINE_COST: float = 0.03
"""Fuel cost of one step of a side engine (Gymnasium's)."""

X_SIDE: float = 0.1
"""The side pilots' spots: ``x = -0.1`` (left) and ``+0.1`` (right), the middle of each half of the
pad."""
W_SIDE: float = 5.0
"""Side pilots, in flight: points per step per unit of ``x`` on the far side of the pilot's spot."""
W_SPOT: float = 1000.0
"""Side pilots, at the end of an episode: points per unit of ``x`` between the lander and the spot."""
SIDE_CAP: float = 0.2
"""Both side terms count at most this distance (units of ``x``), so that an episode that leaves
the screen or hovers to the time limit does not swamp the rest."""
W_FAST: float = 5.0
"""Strategy weight of the fast pilot, points per step per unit of ``vy`` slower than ``V_FAST``."""
V_FAST: float = 0.5
"""Descent rate (observation units of ``vy``) the fast pilot keeps at least while high."""
Y_HIGH: float = 0.4
"""Height (observation units of ``y``) above which the fast pilot's term applies."""
W_GENTLE: float = 12.0
"""Strategy weight of the gentle pilot, points per step per unit of ``vy`` faster than
``V_GENTLE``."""
V_GENTLE: float = 0.3
"""Descent rate the gentle pilot never exceeds in flight."""

DEFAULT_BETA: float = 100.0
"""Inverse temperature of the pilots' Boltzmann choice, per unit of controller score."""
VX_HOVER: float = 1.0
"""Hover-target height per unit of ``|vx|``: a lander still sliding sideways stays up (1.5 and 2
made the pilots climb and leave the screen in a third to two thirds of 30 episodes)."""
NOOP_SCORE: float = 0.05
"""Score of the no-op: Gymnasium's heuristic's dead band."""

RewardPart = Literal["total", "task", "strategy"]
_PARTS = ("total", "task", "strategy")


@dataclass(frozen=True)
class PilotSpec:
    """Set points of one pilot's controller (see the module doc for the formulas).

    Attributes:
        name: short human-readable name.
        x_land: where it lands, observation units of ``x`` (the pad spans +-0.2).
        x_path: offset of its approach path high up (``x_t = x_land + x_path * ramp(y)``).
        hold: gain of the altitude hold while on the pad's side of the approach path.
        g: gain from height above the hover target to the target descent rate, 1 / step-units.
        vmax: largest descent rate it targets (observation units of ``vy``; ``inf``: none).
    """

    name: str
    x_land: float
    x_path: float
    hold: float
    g: float
    vmax: float


DEFAULT_PILOTS: tuple[PilotSpec, ...] = (
    PilotSpec("left", x_land=-0.05, x_path=-0.4, hold=1.0, g=1.0, vmax=np.inf),
    PilotSpec("right", x_land=0.0, x_path=0.4, hold=1.0, g=1.0, vmax=np.inf),
    PilotSpec("fast", x_land=0.0, x_path=0.0, hold=0.0, g=1.0, vmax=np.inf),
    PilotSpec("gentle", x_land=0.0, x_path=0.0, hold=0.0, g=0.5, vmax=0.25),
)
N_PILOTS: int = len(DEFAULT_PILOTS)


def check_pilot(pilot: object) -> int:
    """Validate a pilot id (an integer in ``0..N_PILOTS-1``); returns it as ``int``."""
    if isinstance(pilot, (bool, np.bool_)) or not isinstance(pilot, (int, np.integer)) \
            or not 0 <= pilot < N_PILOTS:
        raise EnvInputError(f"pilot must be an integer id in 0..{N_PILOTS - 1}, got {pilot!r}")
    return int(pilot)


def get_pilot(pilot: int) -> PilotSpec:
    """The controller set points of pilot ``pilot`` (:data:`DEFAULT_PILOTS`)."""
    return DEFAULT_PILOTS[check_pilot(pilot)]


def check_observations(observations: object, name: str = "observation") -> np.ndarray:
    """Validate ``[n, 8]`` finite observations; returns them as float64."""
    try:
        arr = np.asarray(observations, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise EnvInputError(f"{name} must be a numeric array of shape [n, 8]: {err}") from None
    if arr.ndim != 2 or arr.shape[1] != OBS_DIM:
        raise EnvInputError(f"{name} must have shape [n, 8], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EnvInputError(f"{name} must be finite (no NaN or inf)")
    return arr


def _pilot_ids(pilot: object, n: int) -> np.ndarray:
    """``[n]`` int64 ids from one id or an array of ids, each validated."""
    ids = np.asarray(pilot)
    if ids.ndim == 0:
        return np.full(n, check_pilot(pilot), dtype=np.int64)
    if ids.shape != (n,):
        raise EnvInputError(f"pilot must be one id or an array of shape [{n}], got {ids.shape}")
    if ids.size and (not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0
                     or ids.max() >= N_PILOTS):
        raise EnvInputError(f"pilot ids must be integers in 0..{N_PILOTS - 1}")
    return ids.astype(np.int64)


def _spec_columns(ids: np.ndarray) -> dict[str, np.ndarray]:
    table = {f: np.array([getattr(p, f) for p in DEFAULT_PILOTS], dtype=np.float64)
             for f in ("x_land", "x_path", "hold", "g", "vmax")}
    return {f: col[ids] for f, col in table.items()}


# --- the pilots' policies ----------------------------------------------------------------------


def controller_scores(observation: np.ndarray, pilot: int | np.ndarray) -> np.ndarray:
    """The pilots' controller scores of the 4 actions (the module doc's ``score``).

    Args:
        observation: ``[n, 8]`` observations.
        pilot: one pilot id, or ``[n]`` ids (one per observation).

    Returns:
        ``[n, 4]`` float64 scores (dimensionless controller outputs); the policy is
        ``softmax(beta * score)``.
    """
    obs = check_observations(observation)
    ids = _pilot_ids(pilot, obs.shape[0])
    p = _spec_columns(ids)
    x, y, vx, vy, theta, omega, l1, l2 = obs.T
    ramp = np.clip((y - 0.3) / 0.4, 0.0, 1.0)
    x_t = p["x_land"] + p["x_path"] * ramp
    angle_t = np.clip(0.5 * (x - x_t) + 1.5 * vx, -0.4, 0.4)
    # Stay high while on the pad's side of the approach path, so a side pilot gets to its side
    # before it descends (Gymnasium's heuristic alone drifts sideways too slowly to leave the pad).
    hold = p["hold"] * np.maximum(0.0, np.sign(p["x_path"]) * (x_t - x))
    # |vx| keeps a lander that still slides sideways off the ground; -0.1 aims just below the
    # surface, so the descent does not stall just above it (the original target is >= 0).
    hover_t = -0.1 + 0.55 * np.abs(x - x_t) + VX_HOVER * np.abs(vx) + hold
    vy_t = np.maximum(p["g"] * (hover_t - y), -p["vmax"])
    angle_do = 0.5 * (angle_t - theta) - omega
    hover_do = 0.5 * (vy_t - vy)
    contact = (l1 > 0) | (l2 > 0)
    angle_do = np.where(contact, 0.0, angle_do)
    hover_do = np.where(contact, -0.5 * vy, hover_do)
    return np.stack([np.full_like(x, NOOP_SCORE), angle_do, hover_do, -angle_do], axis=-1)


def _check_beta(beta: float) -> float:
    if isinstance(beta, bool) or not isinstance(beta, (int, float, np.integer, np.floating)) \
            or not np.isfinite(beta) or beta < 0:
        raise EnvInputError(f"beta must be a finite number >= 0, got {beta!r}")
    return float(beta)


def action_probabilities(
    observation: np.ndarray, pilot: int | np.ndarray, beta: float = DEFAULT_BETA
) -> np.ndarray:
    """The pilots' Boltzmann policy ``pi_i(a | s) = softmax(beta * score_i(s))_a``.

    Args:
        observation: ``[n, 8]`` observations (the float32 ones of the data give the exact
            probabilities the pilots sampled from).
        pilot: one pilot id, or ``[n]`` ids.
        beta: inverse temperature (0: uniform).

    Returns:
        ``[n, 4]`` float64 probabilities, rows summing to 1.
    """
    beta = _check_beta(beta)
    return scipy.special.softmax(beta * controller_scores(observation, pilot), axis=-1)


def sample_actions(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw one action per row of ``probs [n, 4]`` by inverse CDF with one uniform per row.

    Returns ``[n]`` int64. One uniform per row keeps the draws of one episode independent of how
    many other episodes are live.
    """
    u = rng.random(probs.shape[0])
    cdf = np.cumsum(probs, axis=-1)
    # min() guards against u landing above a cdf that rounds to just under 1.
    return np.minimum((u[:, None] >= cdf).sum(axis=-1), N_ACTIONS - 1).astype(np.int64)


# --- outcome and rewards -----------------------------------------------------------------------


def at_rest(next_observation: np.ndarray, terminated: np.ndarray) -> np.ndarray:
    """``[n]`` bool: the episode ended with the lander asleep (velocities exactly 0)."""
    nxt = np.asarray(next_observation)
    still = (nxt[..., 2] == 0) & (nxt[..., 3] == 0) & (nxt[..., 5] == 0)
    return np.asarray(terminated, dtype=bool) & still


def landed(next_observation: np.ndarray, terminated: np.ndarray) -> np.ndarray:
    """``[n]`` bool: the episode ended at rest on the pad (``|x'| <= 0.2``)."""
    nxt = np.asarray(next_observation)
    return at_rest(nxt, terminated) & (np.abs(nxt[..., 0]) <= PAD_HALF_WIDTH)


def crashed(next_observation: np.ndarray, terminated: np.ndarray) -> np.ndarray:
    """``[n]`` bool: the episode ended and not at rest (the body hit the ground or left the
    screen)."""
    return np.asarray(terminated, dtype=bool) & ~at_rest(next_observation, terminated)


def potential(observation: np.ndarray) -> np.ndarray:
    """Gymnasium's shaping potential ``phi(s)`` (module doc) of ``[..., 8]`` observations."""
    o = np.asarray(observation, dtype=np.float64)
    return (-100.0 * np.hypot(o[..., 0], o[..., 1]) - 100.0 * np.hypot(o[..., 2], o[..., 3])
            - 100.0 * np.abs(o[..., 4]) + 10.0 * o[..., 6] + 10.0 * o[..., 7])


def task_reward(
    observation: np.ndarray, action: np.ndarray, next_observation: np.ndarray,
    terminated: np.ndarray,
) -> np.ndarray:
    """``R_task(s, a, s')`` (module doc) of ``[n]`` transitions: float64 ``[n]``, points."""
    a = np.asarray(action)
    fuel = np.where(a == MAIN_ENGINE, MAIN_ENGINE_COST, 0.0) + np.where(
        (a == LEFT_ENGINE) | (a == RIGHT_ENGINE), SIDE_ENGINE_COST, 0.0)
    outcome = np.where(landed(next_observation, terminated), LANDING_BONUS, 0.0) + np.where(
        crashed(next_observation, terminated), CRASH_PENALTY, 0.0)
    return potential(next_observation) - potential(observation) - fuel + outcome


def _side(beyond: np.ndarray, air: np.ndarray, end: np.ndarray) -> np.ndarray:
    """A side pilot's term; ``beyond`` = signed distance past its spot towards the other side."""
    flight = W_SIDE * np.minimum(np.maximum(0.0, beyond), SIDE_CAP) * air
    spot = W_SPOT * np.minimum(np.abs(beyond), SIDE_CAP) * end
    return -(flight + spot)


def strategy_reward(
    next_observation: np.ndarray, terminated: np.ndarray, pilot: int | np.ndarray
) -> np.ndarray:
    """``R_strat_i(s', terminated)`` (module doc) of ``[n, 8]`` next observations and ``[n]`` bool
    ``terminated``: float64 ``[n]``, points."""
    nxt = check_observations(next_observation, "next_observation")
    end = np.asarray(terminated, dtype=bool)
    ids = _pilot_ids(pilot, nxt.shape[0])
    x, y, vy = nxt[:, 0], nxt[:, 1], nxt[:, 3]
    air = (nxt[:, 6] == 0) & (nxt[:, 7] == 0)
    terms = np.stack([
        _side(x + X_SIDE, air, end),
        _side(X_SIDE - x, air, end),
        -W_FAST * np.maximum(0.0, vy + V_FAST) * (y > Y_HIGH),
        -W_GENTLE * np.maximum(0.0, -vy - V_GENTLE) * air,
    ], axis=-1)
    return np.take_along_axis(terms, ids[:, None], axis=-1)[:, 0]


def true_reward(
    observation: np.ndarray,
    action: np.ndarray,
    next_observation: np.ndarray,
    terminated: np.ndarray,
    pilot: int | np.ndarray,
    part: RewardPart = "total",
) -> np.ndarray:
    """Ground-truth reward ``R_i(s, a, s')`` of transitions, for one pilot or one per transition.

    Args:
        observation: ``[n, 8]`` observations ``s``.
        action: ``[n]`` int actions ``a`` in ``0..3``.
        next_observation: ``[n, 8]`` next observations ``s'``.
        terminated: ``[n]`` (or ``[n, 1]``) bool, whether the episode ended at ``s'`` by
            Gymnasium's rule (not by the time limit).
        pilot: a pilot id, or ``[n]`` ids.
        part: ``"total"`` (``R_i``), ``"task"`` (``R_task``, the same for every pilot) or
            ``"strategy"`` (``R_strat_i``); ``total == task + strategy``.

    Returns:
        ``[n]`` float64 rewards, points per 0.02 s step.
    """
    if part not in _PARTS:
        raise EnvInputError(f"part must be one of {_PARTS}, got {part!r}")
    obs = check_observations(observation)
    nxt = check_observations(next_observation, "next_observation")
    n = obs.shape[0]
    if nxt.shape[0] != n:
        raise EnvInputError(f"observation and next_observation differ in length: {n} vs {nxt.shape[0]}")
    act = np.asarray(action)
    if act.shape != (n,) or (act.size and (not np.issubdtype(act.dtype, np.integer)
                                           or act.min() < 0 or act.max() >= N_ACTIONS)):
        raise EnvInputError(f"action must be [{n}] integers in 0..3, got shape {act.shape}, "
                            f"dtype {act.dtype}")
    term = np.asarray(terminated)
    if term.shape == (n, 1):
        term = term[:, 0]
    if term.shape != (n,) or term.dtype != np.bool_:
        raise EnvInputError(f"terminated must be bool of shape [{n}] or [{n}, 1], got "
                            f"{term.dtype} {term.shape}")
    ids = _pilot_ids(pilot, n)
    if part == "strategy":
        return strategy_reward(nxt, term, ids)
    task = task_reward(obs, act, nxt, term)
    if part == "task":
        return task
    return task + strategy_reward(nxt, term, ids)
