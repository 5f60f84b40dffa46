"""Matplotlib figures of a sol: terrain in 3D and from above, unknown cells shown, with paths."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display (safe in tests and on servers)
import matplotlib.pyplot as plt
import numpy as np

from envs.errors import EnvInputError
from envs.mars.grid import WaypointGrid
from envs.mars.terrain import Terrain

_COLOURS = ("tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:green", "black")


def _check_paths(paths: Mapping[str, Sequence]) -> dict[str, np.ndarray]:
    if not isinstance(paths, Mapping):
        raise EnvInputError("paths must be a dict {label: [(x, y), ...]} in metres")
    out = {}
    for label, pts in paths.items():
        arr = np.asarray(pts, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 1 or not np.isfinite(arr).all():
            raise EnvInputError(
                f"paths[{label!r}] must be a list of finite (x, y) points in metres")
        out[str(label)] = arr
    return out


def paths_figure(terrain: Terrain, grid: WaypointGrid, paths: Mapping[str, Sequence], *,
                 title: str | None = None, max_side: int = 128) -> plt.Figure:
    """Figure with a 3D view and a top view of ``terrain`` and the waypoint ``paths``.

    Args:
        terrain: the height map (NaN = unknown, drawn grey).
        grid: its waypoint grid (path heights are the IDW heights).
        paths: ``{label: [(x, y), ...]}`` waypoints in metres, e.g. the demonstrated and a
            candidate path.
        max_side: the 3D surface is subsampled to at most this many cells per side.
    """
    pts = _check_paths(paths)
    h = terrain.heights
    rows, cols = h.shape
    cell = terrain.cell_size
    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)

    step = max(1, int(np.ceil(max(rows, cols) / max_side)))
    hs = h[::step, ::step]
    ys = (np.arange(rows)[::step] + 0.5) * cell
    xs = (np.arange(cols)[::step] + 0.5) * cell
    gx, gy = np.meshgrid(xs, ys)
    known = np.isfinite(hs)
    floor = float(np.nanmin(h))
    # Known terrain coloured by height; unknown cells as a flat grey sheet at the lowest height,
    # so the holes in the rover's knowledge stay visible from any angle.
    ax3.plot_surface(gx, gy, np.where(known, hs, np.nan), cmap="copper", linewidth=0,
                     antialiased=False, alpha=0.9)
    if (~known).any():
        ax3.plot_surface(gx, gy, np.where(known, np.nan, floor), color="0.6", linewidth=0,
                         antialiased=False, alpha=0.5)
    cmap = plt.get_cmap("copper").with_extremes(bad="0.6")
    im = ax2.imshow(np.ma.masked_invalid(h), origin="lower", cmap=cmap,
                    extent=(0, terrain.width_m, 0, terrain.height_m))
    fig.colorbar(im, ax=ax2, label="height (m); grey = unknown", shrink=0.8)
    for i, (label, p) in enumerate(pts.items()):
        c = _COLOURS[i % len(_COLOURS)]
        z = grid.height_at(p) + 0.3  # lift the line a little above the surface
        ax3.plot(p[:, 0], p[:, 1], z, "-o", color=c, label=label, lw=2, zorder=10)
        ax2.plot(p[:, 0], p[:, 1], "-o", color=c, label=label, lw=2)
        ax2.plot(p[0, 0], p[0, 1], "s", color=c, ms=8)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("height (m)")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_title("top view (squares: starts)")
    if pts:
        ax2.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def render_paths(terrain: Terrain, grid: WaypointGrid, paths: Mapping[str, Sequence],
                 path_png: str | Path, *, title: str | None = None) -> Path:
    """Write :func:`paths_figure` to ``path_png`` (PNG) and return the path."""
    fig = paths_figure(terrain, grid, paths, title=title)
    path_png = Path(path_png)
    try:
        fig.savefig(path_png, dpi=100)
    finally:
        plt.close(fig)
    return path_png


def figure_to_rgb(fig: plt.Figure) -> np.ndarray:
    """``[H, W, 3]`` uint8 pixels of a figure (closes it)."""
    try:
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)
