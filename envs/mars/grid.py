"""The 64x64 waypoint grid over a terrain and the action <-> waypoint mapping.

Action index ``a`` in ``0..4095`` is the grid cell ``row = a // 64``, ``col = a % 64`` (row-major);
the waypoint of grid cell ``(row, col)`` is the centre of the ``row, col`` tile when the terrain
extent is cut into 64 x 64 equal tiles:

    x = (col + 0.5) * width_m / 64,    y = (row + 0.5) * height_m / 64     (metres)

so grid rows run along y and columns along x, like the height map. The height of a waypoint is the
inverse-distance-weighted average of the 4 nearest height-map cell centres that have data
(supplement section 3.2.2)::

    H(x, y) = sum_i h_i / d_i  /  sum_i 1 / d_i,     i = 1..4

found with a KD-tree (``scipy.spatial.cKDTree``) over the known cell centres. A point that
coincides with a cell centre takes that cell's height (the formula's limit as d -> 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from envs.errors import EnvInputError
from envs.mars.terrain import Terrain

#: Waypoints per side: the action space is GRID_N ** 2 = 4096.
GRID_N = 64
N_ACTIONS = GRID_N * GRID_N
#: Neighbours in the inverse-distance weighting.
IDW_K = 4


def check_action(action: object, n: int = GRID_N) -> int:
    """Validate an action index; returns it as an int in ``0..n*n-1``."""
    if isinstance(action, (bool, np.bool_)):
        raise EnvInputError(f"action must be an integer in 0..{n * n - 1}, got {action!r}")
    arr = np.asarray(action)
    if arr.size != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise EnvInputError(f"action must be an integer in 0..{n * n - 1}, got {action!r}")
    a = int(arr.reshape(()))
    if not 0 <= a < n * n:
        raise EnvInputError(f"action must be an integer in 0..{n * n - 1}, got {a}")
    return a


def action_to_cell(action: object, n: int = GRID_N) -> tuple[int, int]:
    """``(row, col) = (a // n, a % n)``."""
    a = check_action(action, n)
    return a // n, a % n


def cell_to_action(row: int, col: int, n: int = GRID_N) -> int:
    """``a = row * n + col``; the inverse of :func:`action_to_cell`."""
    if not (0 <= int(row) < n and 0 <= int(col) < n):
        raise EnvInputError(f"(row, col) must lie in 0..{n - 1}, got ({row}, {col})")
    return int(row) * n + int(col)


class _IDW:
    """KD-tree over the known cell centres of a terrain, for the 4-nearest IDW of any points."""

    def __init__(self, terrain: Terrain, k: int = IDW_K):
        rows, cols = np.nonzero(terrain.known)
        cell = terrain.cell_size
        self.points = np.column_stack([(cols + 0.5) * cell, (rows + 0.5) * cell])
        self.values = terrain.heights[rows, cols]
        self.k = min(k, len(self.values))
        self.tree = cKDTree(self.points)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d, idx = self.tree.query(xy, k=self.k)
        d = d.reshape(len(xy), self.k)
        idx = idx.reshape(len(xy), self.k)
        h = self.values[idx]
        exact = d[:, 0] <= 1e-12 * max(1.0, float(np.abs(self.points).max()))
        w = 1.0 / np.where(d > 0, d, 1.0)  # rows with d == 0 are replaced below
        out = (w * h).sum(axis=1) / w.sum(axis=1)
        out[exact] = h[exact, 0]
        return out


@dataclass(frozen=True, eq=False)
class WaypointGrid:
    """The ``n x n`` waypoints of one terrain.

    Attributes:
        terrain: the height map it was built on.
        n: waypoints per side (64 for the environment).
        xy: ``[n*n, 2]`` float64 waypoint positions (metres), row-major in action order.
        heights: ``[n*n]`` float64 IDW heights (metres).
        spacing: ``(dx, dy)`` metres between neighbouring waypoints.
    """

    terrain: Terrain
    n: int
    xy: np.ndarray
    heights: np.ndarray
    spacing: tuple[float, float]
    _idw: _IDW

    @property
    def n_actions(self) -> int:
        return self.n * self.n

    def action_xy(self, action: object) -> np.ndarray:
        """``[2]`` waypoint position (metres) of an action."""
        return self.xy[check_action(action, self.n)].copy()

    def nearest_action(self, xy: object) -> int:
        """Action whose waypoint is nearest to ``(x, y)`` (metres)."""
        p = np.asarray(xy, dtype=np.float64).reshape(2)
        col = int(np.clip(np.floor(p[0] / self.spacing[0]), 0, self.n - 1))
        row = int(np.clip(np.floor(p[1] / self.spacing[1]), 0, self.n - 1))
        return row * self.n + col

    def height_at(self, xy: object) -> np.ndarray:
        """IDW height (metres) at points ``[..., 2]`` (metres); returns ``[...]``."""
        p = np.asarray(xy, dtype=np.float64)
        return self._idw(p.reshape(-1, 2)).reshape(p.shape[:-1])

    @cached_property
    def heights_2d(self) -> np.ndarray:
        """``[n, n]`` heights, ``[row, col]``."""
        return self.heights.reshape(self.n, self.n)


def grid_xy(terrain: Terrain, n: int = GRID_N) -> np.ndarray:
    """``[n*n, 2]`` waypoint positions (metres), row-major: index ``row * n + col``."""
    xs = (np.arange(n) + 0.5) * (terrain.width_m / n)
    ys = (np.arange(n) + 0.5) * (terrain.height_m / n)
    gx, gy = np.meshgrid(xs, ys)  # [n(rows), n(cols)]
    return np.column_stack([gx.ravel(), gy.ravel()])


_GRID_CACHE: dict[tuple[str, int], WaypointGrid] = {}
_GRID_CACHE_MAX = 32


def build_grid(terrain: Terrain, n: int = GRID_N) -> WaypointGrid:
    """The waypoint grid of a terrain (cached by terrain content).

    Args:
        terrain: height map with at least one known cell.
        n: waypoints per side (``>= 2``).

    Returns:
        :class:`WaypointGrid` with ``n*n`` waypoints and their IDW heights.
    """
    if not isinstance(terrain, Terrain):
        raise EnvInputError(f"terrain must be an envs.mars.Terrain, got {type(terrain).__name__}")
    if int(n) != n or n < 2:
        raise EnvInputError(f"n must be an integer >= 2 (waypoints per side), got {n!r}")
    n = int(n)
    key = (terrain.key, n)
    hit = _GRID_CACHE.get(key)
    if hit is not None:
        return hit
    idw = _IDW(terrain)
    xy = grid_xy(terrain, n)
    grid = WaypointGrid(terrain, n, xy, idw(xy), (terrain.width_m / n, terrain.height_m / n), idw)
    if len(_GRID_CACHE) >= _GRID_CACHE_MAX:
        _GRID_CACHE.pop(next(iter(_GRID_CACHE)))
    _GRID_CACHE[key] = grid
    return grid
