"""Mars rover path planning (MPP): generated Mars terrain with occlusion, the 64x64 waypoint grid,
the ``Discrete(4096)`` environment, synthetic rover planners and the sol dataset.

Modules, one concept each:

- :mod:`~envs.mars.terrain`: :class:`Terrain` (height map, NaN = unknown, metric cell size), the
  Mars-like generator :func:`generate_terrain`, DEM loaders :func:`load_terrain` /
  :func:`save_terrain`;
- :mod:`~envs.mars.viewshed`: mast-camera line of sight, :func:`viewshed` / :func:`occlude`;
- :mod:`~envs.mars.grid`: :class:`WaypointGrid` (IDW heights), action <-> waypoint mapping;
- :mod:`~envs.mars.features`: :data:`FEATURE_NAMES` and :func:`action_features` (all 4096 at once);
- :mod:`~envs.mars.state`: the 9-number state, :data:`STATE_NAMES`, :func:`make_state`;
- :mod:`~envs.mars.planners`: :data:`PLANNERS`, :func:`true_reward`, soft-optimal
  :func:`demonstrate`;
- :mod:`~envs.mars.dataset`: :func:`generate_sols`, :func:`generate_demonstrations`;
- :mod:`~envs.mars.env`: :class:`MarsPathPlanningEnv` (``droid/MarsPathPlanning-v0``);
- :mod:`~envs.mars.render`: :func:`render_paths`.

This package does not import ``droid_rl``.
"""

from envs.mars.dataset import (
    Sol,
    SolDataset,
    generate_demonstrations,
    generate_sols,
    load_arrays,
    save_arrays,
)
from envs.mars.env import ENV_TERRAIN, MarsPathPlanningEnv
from envs.mars.features import (
    DEFAULT_CACHE,
    FEATURE_NAMES,
    N_SAMPLES,
    F,
    FeatureCache,
    action_features,
    pair_features,
)
from envs.mars.grid import (
    GRID_N,
    N_ACTIONS,
    WaypointGrid,
    action_to_cell,
    build_grid,
    cell_to_action,
    check_action,
)
from envs.mars.planners import (
    GAMMA,
    LOOKAHEAD,
    PLANNERS,
    TOP_K,
    Demonstration,
    Planner,
    default_planners,
    demonstrate,
    soft_q0,
    true_reward,
)
from envs.mars.render import paths_figure, render_paths
from envs.mars.state import STATE_DIM, STATE_NAMES, make_state
from envs.mars.terrain import (
    Terrain,
    TerrainParams,
    generate_terrain,
    load_terrain,
    save_terrain,
)
from envs.mars.viewshed import MAST_HEIGHT_M, occlude, viewshed

__all__ = [
    "DEFAULT_CACHE",
    "ENV_TERRAIN",
    "FEATURE_NAMES",
    "GAMMA",
    "GRID_N",
    "LOOKAHEAD",
    "MAST_HEIGHT_M",
    "N_ACTIONS",
    "N_SAMPLES",
    "PLANNERS",
    "STATE_DIM",
    "STATE_NAMES",
    "TOP_K",
    "Demonstration",
    "F",
    "FeatureCache",
    "MarsPathPlanningEnv",
    "Planner",
    "Sol",
    "SolDataset",
    "Terrain",
    "TerrainParams",
    "WaypointGrid",
    "action_features",
    "action_to_cell",
    "build_grid",
    "cell_to_action",
    "check_action",
    "default_planners",
    "demonstrate",
    "generate_demonstrations",
    "generate_sols",
    "generate_terrain",
    "load_arrays",
    "load_terrain",
    "make_state",
    "occlude",
    "pair_features",
    "paths_figure",
    "render_paths",
    "save_arrays",
    "save_terrain",
    "soft_q0",
    "true_reward",
    "viewshed",
]
