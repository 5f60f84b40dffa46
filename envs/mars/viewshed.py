"""Line-of-sight viewshed from the rover's mast camera: which cells the rover can see.

Radial sweep, vectorised: rays leave the camera at ``n_rays`` azimuths, each sampled every half
cell out to the far corner; along a ray a sample is visible when its elevation angle (seen from the
camera) is at least the largest elevation angle of all samples before it (a running maximum,
``np.maximum.accumulate``). Each cell then takes the visibility of the ray sample nearest to its
centre. Cells without data never block the view (nothing is known about them) and stay unknown.
"""

from __future__ import annotations

import numpy as np

from envs.errors import EnvInputError
from envs.mars.terrain import Terrain, check_inside

#: Height of the mast camera above the ground (m): Curiosity's Navcams sit about 2 m up.
MAST_HEIGHT_M = 2.0


def viewshed(terrain: Terrain, observer_xy: object, mast_height: float = MAST_HEIGHT_M,
             max_range: float | None = None) -> np.ndarray:
    """Cells visible from a camera ``mast_height`` metres above the ground at ``observer_xy``.

    Args:
        terrain: the (fully or partly known) height map.
        observer_xy: camera position ``(x, y)`` in metres, inside the terrain, on a known cell.
        mast_height: camera height above the ground under it, metres (finite, >= 0).
        max_range: optional sight limit in metres (cells beyond are not visible).

    Returns:
        ``[rows, cols]`` bool, True where the cell centre is in line of sight (and has data).
    """
    x0, y0 = check_inside(terrain, observer_xy, "observer_xy")
    if not (np.isfinite(mast_height) and mast_height >= 0):
        raise EnvInputError(
            f"mast_height must be a finite number of metres >= 0, got {mast_height!r}")
    if max_range is not None and not (np.isfinite(max_range) and max_range > 0):
        raise EnvInputError(
            f"max_range must be None or a positive number of metres, got {max_range!r}")
    h = terrain.heights
    rows, cols = h.shape
    cell = terrain.cell_size
    r_obs, c_obs = terrain.cell_of((x0, y0))
    ground = h[r_obs, c_obs]
    if not np.isfinite(ground):
        raise EnvInputError(
            f"observer_xy ({x0:g}, {y0:g}) must stand on a cell with height data"
        )
    z_cam = ground + mast_height

    # Reach: the farthest cell centre; samples every cell along a ray; enough azimuths that
    # neighbouring rays are at most one cell apart at the far end.
    corners = np.array([[0, 0], [terrain.width_m, 0], [0, terrain.height_m],
                        [terrain.width_m, terrain.height_m]])
    reach = float(np.max(np.hypot(corners[:, 0] - x0, corners[:, 1] - y0)))
    step = cell
    n_steps = int(np.ceil(reach / step)) + 1
    n_rays = int(np.clip(np.ceil(2 * np.pi * reach / step), 64, 16384))
    az = np.arange(n_rays) * (2 * np.pi / n_rays)
    dist = (np.arange(n_steps) + 1) * step  # [L], first sample one step out
    px = x0 + np.cos(az)[:, None] * dist[None, :]  # [R, L]
    py = y0 + np.sin(az)[:, None] * dist[None, :]
    inside = (px >= 0) & (px < terrain.width_m) & (py >= 0) & (py < terrain.height_m)
    cc = np.clip((px / cell).astype(np.int64), 0, cols - 1)
    rr = np.clip((py / cell).astype(np.int64), 0, rows - 1)
    hz = h[rr, cc]
    # Elevation angle as a slope (tan of the angle): monotone, cheaper than arctan.
    slope = (hz - z_cam) / dist[None, :]
    slope = np.where(inside & np.isfinite(hz), slope, -np.inf)  # unknown / outside never blocks
    prev_max = np.maximum.accumulate(slope, axis=1)
    prev_max = np.concatenate([np.full((n_rays, 1), -np.inf), prev_max[:, :-1]], axis=1)
    vis_ray = slope >= prev_max  # [R, L]

    # Map every cell centre to its nearest ray sample.
    yc = (np.arange(rows) + 0.5) * cell
    xc = (np.arange(cols) + 0.5) * cell
    dx = xc[None, :] - x0
    dy = yc[:, None] - y0
    d = np.hypot(dx, dy)
    azimuth = np.mod(np.arctan2(dy, dx), 2 * np.pi)
    ray = np.rint(azimuth / (2 * np.pi / n_rays)).astype(np.int64) % n_rays
    k = np.clip(np.rint(d / step).astype(np.int64) - 1, 0, n_steps - 1)
    visible = vis_ray[ray, k]
    visible |= d <= cell  # the camera always sees the ground right next to it
    if max_range is not None:
        visible &= d <= max_range
    return visible & terrain.known


def occlude(terrain: Terrain, observer_xy: object, mast_height: float = MAST_HEIGHT_M,
            max_range: float | None = None) -> Terrain:
    """The terrain as the rover knows it: cells outside the viewshed set to NaN.

    Shapes and units as :func:`viewshed`; returns a new :class:`Terrain` named ``<name>+occluded``.
    """
    vis = viewshed(terrain, observer_xy, mast_height, max_range)
    heights = np.where(vis, terrain.heights, np.nan)
    return terrain.with_heights(heights, name=f"{terrain.name}+occluded")
