"""``droid/MarsPathPlanning-v0``: the three-waypoint rover path-planning environment.

An episode is ``start -> midpoint -> end``: ``reset`` places the rover at the start (step 0); the
first action picks the midpoint (step 1), the second the end waypoint (step 2), after which the
episode terminates. Actions are ``Discrete(4096)`` waypoints of the 64x64 grid
(:mod:`envs.mars.grid`: ``row = a // 64``, ``col = a % 64``).

Observation (``gymnasium.spaces.Dict``):

- ``"observation"``: ``Box((9,), float32)``, the state, layout :data:`envs.mars.state.STATE_NAMES`
  (the key of the demonstration schema, docs/schema.md; TorchRL's ``GymEnv`` keeps both keys);
- ``"action_features"``: ``Box((4096, F), float32)``, the features of every next waypoint,
  :data:`envs.mars.features.FEATURE_NAMES` (``d_ref`` = the episode's start-goal distance).

Reward: 0 by default (the environment serves offline learning); with ``reward_planner`` (or
``options["planner"]``) the chosen planner's ground-truth reward of the action, for evaluation only.

``reset(seed, options)`` options (all optional):

- ``"sol"``: a sol id of the ``dataset`` given to the constructor (terrain, start, goal; a
  ``"start"`` / ``"goal"`` given as well overrides the sol's, on the sol's terrain as occluded from
  the sol's own start);
- ``"terrain"``: a :class:`envs.mars.Terrain`, used as given (occlude it yourself, or pass
  ``"occlude": True`` to apply the viewshed from the start);
- ``"start"``, ``"goal"``: ``(x, y)`` metres inside the terrain, ``start != goal``;
- ``"planner"``: planner index for the reward of this episode (None: 0 reward).

Without a sol or terrain, a terrain is generated from the reset seed (``terrain_params``, default
128x128 cells of 1 m) and occluded from a random start; the goal is a random waypoint.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.errors import EnvInputError
from envs.mars.dataset import SolDataset
from envs.mars.features import (
    DEFAULT_CACHE,
    FEATURE_NAMES,
    N_SAMPLES,
    F,
    FeatureCache,
    _check_n_samples,
    action_features,
)
from envs.mars.grid import N_ACTIONS, build_grid, check_action
from envs.mars.planners import PLANNERS, Planner, resolve_planner, true_reward
from envs.mars.state import STATE_DIM, make_state
from envs.mars.terrain import Terrain, TerrainParams, check_inside, generate_terrain
from envs.mars.viewshed import MAST_HEIGHT_M, occlude

#: Terrain of reset() without a sol / terrain: small, so environment checkers run fast.
ENV_TERRAIN = TerrainParams(shape=(128, 128), cell_size=1.0)

_FEATURE_HIGH = {"turn_deg": 180.0, "unknown_pct": 100.0, "roughness_max_deg": 180.0,
                 "roughness_mean_deg": 180.0, "pitch_max_deg": 90.0, "roll_max_deg": 90.0}
_OPTIONS = {"sol", "terrain", "start", "goal", "planner", "occlude"}


#: Finite stand-ins for "unbounded" (checkers warn on infinite Box bounds): metres and percent.
_BIG_M = 1e7
_BIG_PCT = 1e9


def _number(value: object, name: str, low: float, high: float) -> float:
    """A finite number in ``[low, high]``, else EnvInputError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not np.isfinite(value) or not low <= float(value) <= high:
        raise EnvInputError(f"{name} must be a number in [{low}, {high}], got {value!r}")
    return float(value)


def _feature_high() -> np.ndarray:
    high = np.full(F, _BIG_PCT, dtype=np.float32)
    for i, name in enumerate(FEATURE_NAMES):
        for suffix, v in _FEATURE_HIGH.items():
            if name.endswith(suffix):
                high[i] = v
    return high


class MarsPathPlanningEnv(gym.Env):
    """Three-waypoint Mars rover path planning over a 64x64 waypoint grid.

    Args:
        dataset: optional :class:`SolDataset` for ``options={"sol": id}``.
        terrain_params: generator parameters of seed-generated terrains (default 128x128 at 1 m).
        reward_planner: planner index (or :class:`Planner`) whose ground truth is the reward;
            None gives reward 0.
        planners: the planner set indices refer to.
        min_start_goal_frac: random start / goal at least this fraction of the shorter side apart.
        n_samples: samples per segment of the features.
        mast_height: camera height (m) of the occlusion.
        render_mode: None or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(self, dataset: SolDataset | None = None,
                 terrain_params: TerrainParams | None = None,
                 reward_planner: int | Planner | None = None,
                 planners: tuple[Planner, ...] = PLANNERS, min_start_goal_frac: float = 0.3,
                 n_samples: int = N_SAMPLES, mast_height: float = MAST_HEIGHT_M,
                 render_mode: str | None = None, cache: FeatureCache | None = None):
        if dataset is not None and not isinstance(dataset, SolDataset):
            raise EnvInputError(f"dataset must be a SolDataset, got {type(dataset).__name__}")
        if render_mode not in (None, "rgb_array"):
            raise EnvInputError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.dataset = dataset
        self.terrain_params = terrain_params or ENV_TERRAIN
        self.planners = tuple(planners)
        self.reward_planner = (None if reward_planner is None
                               else resolve_planner(reward_planner, self.planners))
        self.min_start_goal_frac = _number(min_start_goal_frac, "min_start_goal_frac", 0.0, 1.0)
        self.n_samples = _check_n_samples(n_samples)
        self.mast_height = _number(mast_height, "mast_height", 0.0, np.inf)
        self.render_mode = render_mode
        self.cache = DEFAULT_CACHE if cache is None else cache
        self.action_space = spaces.Discrete(N_ACTIONS)
        state_low = np.full(STATE_DIM, -_BIG_M, np.float32)
        state_high = np.full(STATE_DIM, _BIG_M, np.float32)
        state_low[[0, 1, 3, 4, 6, 7, 8]] = 0.0
        state_high[6], state_high[8] = 2.0, 1.0
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(state_low, state_high, (STATE_DIM,), np.float32),
            "action_features": spaces.Box(
                np.zeros((N_ACTIONS, F), np.float32),
                np.broadcast_to(_feature_high(), (N_ACTIONS, F)).copy(), (N_ACTIONS, F),
                np.float32),
        })
        self.terrain: Terrain | None = None
        self.sol_id: int = -1
        self._step = 0

    # ------------------------------------------------------------------------------------------
    def _random_waypoints(self, terrain: Terrain, grid, need_known_start: bool):
        rng = self.np_random
        xy = grid.xy
        ok = np.ones(len(xy), bool)
        if need_known_start:
            rows = np.minimum((xy[:, 1] / terrain.cell_size).astype(int), terrain.shape[0] - 1)
            cols = np.minimum((xy[:, 0] / terrain.cell_size).astype(int), terrain.shape[1] - 1)
            ok = terrain.known[rows, cols]
        a = int(rng.choice(np.flatnonzero(ok)))
        d = np.hypot(*(xy - xy[a]).T)
        far = np.flatnonzero(d >= self.min_start_goal_frac * min(terrain.width_m, terrain.height_m))
        b = int(rng.choice(far)) if len(far) else int(np.argmax(d))
        return xy[a].copy(), xy[b].copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - _OPTIONS
        if unknown:
            raise EnvInputError(
                f"options must use keys from {sorted(_OPTIONS)}, got {sorted(unknown)}")
        start, goal = options.get("start"), options.get("goal")
        self.sol_id = -1
        planner = options.get("planner", None)
        if "sol" in options:
            if self.dataset is None:
                raise EnvInputError("options['sol'] needs the env built with dataset=SolDataset")
            sol = self.dataset.sol(options["sol"])
            self.sol_id = sol.sol
            terrain = self.dataset.terrain(sol.sol)
            start = sol.start if start is None else start
            goal = sol.goal if goal is None else goal
        elif "terrain" in options:
            terrain = options["terrain"]
            if not isinstance(terrain, Terrain):
                raise EnvInputError(
                    "options['terrain'] must be an envs.mars.Terrain, "
                    f"got {type(terrain).__name__}")
        else:
            tseed = int(self.np_random.integers(2**31 - 1))
            terrain = generate_terrain(tseed, self.terrain_params, name=f"env-{tseed}")
        grid = build_grid(terrain)
        if start is None or goal is None:
            rs, rg = self._random_waypoints(terrain, grid, need_known_start=True)
            start = rs if start is None else start
            goal = rg if goal is None else goal
        s = np.array(check_inside(terrain, start, "start"))
        g = np.array(check_inside(terrain, goal, "goal"))
        if np.hypot(*(g - s)) < 1e-9:
            raise EnvInputError(f"start and goal must differ, both are ({s[0]:g}, {s[1]:g})")
        if "sol" not in options and "terrain" not in options or options.get("occlude", False):
            terrain = occlude(terrain, s, self.mast_height)
            grid = build_grid(terrain)
        self.terrain, self.grid = terrain, grid
        self.start, self.goal, self.current = s, g, s.copy()
        self.ref_distance = float(np.hypot(*(g - s)))
        self.path = [s.copy()]
        self.episode_planner = (self.reward_planner if planner is None
                                else resolve_planner(planner, self.planners))
        self._step = 0
        self._obs = self._observe()
        return self._obs, self._info()

    def _observe(self) -> dict[str, np.ndarray]:
        state = make_state(self.terrain, self.grid, self.current, self.goal, self._step,
                           self.n_samples, self.cache)
        feats = action_features(self.terrain, self.current, self.goal, grid=self.grid,
                                ref_distance=self.ref_distance, n_samples=self.n_samples,
                                cache=self.cache)
        return {"observation": state, "action_features": feats}

    def _info(self) -> dict[str, Any]:
        return {"sol": self.sol_id, "step": self._step, "waypoint": self.current.copy(),
                "goal": self.goal.copy()}

    def step(self, action):
        if self.terrain is None or self._step >= 2:
            raise RuntimeError("call reset() before step(): the episode is over or not started")
        a = check_action(action)
        reward = 0.0
        if self.episode_planner is not None:
            reward = float(true_reward(self._obs["action_features"][a][None], self._obs["observation"],
                                       self.episode_planner)[0])
        self.current = self.grid.xy[a].copy()
        self.path.append(self.current.copy())
        self._step += 1
        terminated = self._step >= 2
        self._obs = self._observe()
        return self._obs, reward, terminated, False, self._info()

    def render(self):
        if self.render_mode != "rgb_array" or self.terrain is None:
            return None
        from envs.mars.render import figure_to_rgb, paths_figure

        fig = paths_figure(self.terrain, self.grid, {"episode": self.path,
                                                     "goal": [self.goal]})
        return figure_to_rgb(fig)
