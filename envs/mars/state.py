"""The 9-number state of the three-waypoint problem.

====  ====================  ======  =====================================================
 idx  name                  unit    meaning
====  ====================  ======  =====================================================
  0   x_m                   m       current position x (terrain frame, see terrain.py)
  1   y_m                   m       current position y
  2   height_m              m       current height: 4-nearest IDW of the known cells
  3   goal_x_m              m       goal x
  4   goal_y_m              m       goal y
  5   goal_height_m         m       goal height (IDW)
  6   step                  -       0 at the start, 1 at the midpoint, 2 at the end (terminal)
  7   goal_distance_m       m       straight distance current -> goal
  8   direct_unknown_frac   [0,1]   share of the straight line current -> goal over cells
                                    without data: how blind the direct route is (the summary
                                    the design adds; 0 when current == goal)
====  ====================  ======  =====================================================

Positions are metres, not grid units, so a state means the same on terrains of any size.
"""

from __future__ import annotations

import numpy as np

from envs.errors import EnvInputError
from envs.mars.features import N_SAMPLES, FeatureCache, direct_unknown_fraction
from envs.mars.grid import WaypointGrid
from envs.mars.terrain import Terrain, check_inside

STATE_NAMES: tuple[str, ...] = (
    "x_m", "y_m", "height_m", "goal_x_m", "goal_y_m", "goal_height_m", "step",
    "goal_distance_m", "direct_unknown_frac",
)
STATE_DIM = len(STATE_NAMES)
#: Index of the step counter in the state (0, 1; 2 = terminal).
STEP = STATE_NAMES.index("step")


def make_state(terrain: Terrain, grid: WaypointGrid, current: object, goal: object, step: int,
               n_samples: int = N_SAMPLES, cache: FeatureCache | None = None) -> np.ndarray:
    """The state vector ``[9]`` float32 (layout in the module docstring).

    Args:
        terrain: height map (NaN = unknown); ``grid`` its waypoint grid.
        current, goal: ``(x, y)`` metres inside the terrain.
        step: 0, 1 or 2.
    """
    c = np.array(check_inside(terrain, current, "current"))
    g = np.array(check_inside(terrain, goal, "goal"))
    if int(step) != step or not 0 <= int(step) <= 2:
        raise EnvInputError(f"step must be 0, 1 or 2, got {step!r}")
    hc, hg = grid.height_at(np.stack([c, g]))
    dist = float(np.hypot(*(g - c)))
    unk = direct_unknown_fraction(terrain, c, g, n_samples, cache) if dist > 0 else 0.0
    return np.array([c[0], c[1], hc, g[0], g[1], hg, int(step), dist, unk], dtype=np.float32)
