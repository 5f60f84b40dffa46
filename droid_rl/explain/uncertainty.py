"""Heat map of the learned reward's uncertainty over the terrain (supplement Figure 4).

For one decision (rover at ``current``, heading for ``goal``), each of the 64x64 grid waypoints is a
candidate next waypoint; the map shows the posterior log standard deviation ``log sigma(s, a)`` of
the planner's learned reward for moving there. By default the *strategy* part of a distilled model
(``log sigma_strat_i``, the planner's own style, as in Figure 4); ``part="total"`` shows
``log sigma_i = 0.5 log(sigma_task^2 + sigma_strat^2)``.

Why it is higher where demonstrations are sparse (AVRIL / DROID with Enhancement 1): at every
demonstrated state the KL term pulls *every* action's posterior to the ``N(0, 1)`` prior
(``log sigma -> 0``), while the Bellman likelihood ``N(td; mu, sigma)`` of the *demonstrated* action
sharpens its posterior (``sigma^4 -> (td - mu)^2`` at the optimum, and the Q level is free, so the
residual can shrink). Waypoints that demonstrations chose (and waypoints with similar features)
therefore get a smaller ``log sigma`` than waypoints nobody drove to. The networks see features, not
positions: "sparse" means sparse in the ``[state, features]`` input space, which on one sol's map
means far from where demonstrators went. States no demonstration visited are plain extrapolation
of the network and carry no such guarantee.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from droid_rl.explain._common import (
    PlannerSpec,
    Query,
    as_model,
    check_planner,
    make_query,
    resolve_part,
    reward_part,
    save_figure,
    tensor,
)
from envs.mars import Terrain, WaypointGrid

__all__ = [
    "UncertaintyMap",
    "render_uncertainty",
    "uncertainty_figure",
    "uncertainty_from_query",
    "uncertainty_map",
]


@dataclass
class UncertaintyMap:
    """Reward posterior of every candidate waypoint of one decision, on the grid.

    Attributes:
        planner, part, step: what it shows.
        current, goal: ``[2]`` metres.
        log_std: ``[64, 64]`` ``log sigma`` (nats, log of a standard deviation in nats), indexed
            ``[row, col]`` like the grid (row = y, col = x).
        mean: ``[64, 64]`` posterior mean (nats).
        extent: ``(0, width_m, 0, height_m)`` of the terrain.
    """

    planner: PlannerSpec
    part: str
    step: int
    current: np.ndarray
    goal: np.ndarray
    log_std: np.ndarray
    mean: np.ndarray
    extent: tuple[float, float, float, float]

    def summary(self) -> dict:
        """min / mean / max of ``log_std`` and the planner, part and step (JSON-friendly)."""
        return {"planner": self.planner, "part": self.part, "step": self.step,
                "log_std_min": float(self.log_std.min()), "log_std_mean": float(self.log_std.mean()),
                "log_std_max": float(self.log_std.max())}


def uncertainty_from_query(model, query: Query, planner: PlannerSpec,
                           part: str = "auto") -> UncertaintyMap:
    """:func:`uncertainty_map` for a prepared :class:`~droid_rl.explain._common.Query`."""
    m = as_model(model)
    planner = check_planner(m, planner)
    part = resolve_part(m, planner, part)
    mean, log_std = reward_part(m, planner, part, tensor(query.state[None]),
                                tensor(query.features[None]))
    n = query.grid.n
    t = query.terrain
    return UncertaintyMap(planner, part, query.step, query.current.copy(), query.goal.copy(),
                          log_std[0].numpy().reshape(n, n), mean[0].numpy().reshape(n, n),
                          (0.0, t.width_m, 0.0, t.height_m))


def uncertainty_map(model, terrain: Terrain, current: object, goal: object, planner: PlannerSpec,
                    *, step: int = 0, start: object | None = None, part: str = "auto",
                    grid: WaypointGrid | None = None) -> UncertaintyMap:
    """Log-std of ``planner``'s learned reward for moving to each grid waypoint.

    Args:
        model: a trained Mars method; terrain: the terrain (metres, NaN = unknown).
        current, goal, step, start: the decision (see :func:`droid_rl.explain.top_k_waypoints`).
        planner: demonstrator id or ``"task"``.
        part: ``"auto"`` (strategy part when the model distils rewards, else total), ``"strategy"``,
            ``"total"`` or ``"task"``.

    Returns:
        :class:`UncertaintyMap` with ``[64, 64]`` arrays.
    """
    return uncertainty_from_query(model, make_query(terrain, current, goal, step=step, start=start,
                                                    grid=grid), planner, part)


def uncertainty_figure(terrain: Terrain, umap: UncertaintyMap, *,
                       demonstrated: Sequence | None = None, title: str | None = None):
    """Heat map of ``umap.log_std`` over the terrain, with height contours, the current point and the
    goal (and optionally demonstrated waypoints, ``[n, 2]`` metres)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    im = ax.imshow(umap.log_std, origin="lower", extent=umap.extent, cmap="magma",
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label=f"log std of the {umap.part} reward (higher = less certain)",
                 shrink=0.85)
    h = terrain.heights
    ys = (np.arange(h.shape[0]) + 0.5) * terrain.cell_size
    xs = (np.arange(h.shape[1]) + 0.5) * terrain.cell_size
    if np.isfinite(h).sum() > 3 and np.nanmax(h) > np.nanmin(h):
        ax.contour(xs, ys, np.ma.masked_invalid(h), levels=8, colors="white", linewidths=0.4,
                   alpha=0.6)
    ax.plot(*umap.current, "s", color="cyan", ms=8, label="current")
    ax.plot(*umap.goal, "*", color="lime", ms=12, label="goal")
    if demonstrated is not None and len(demonstrated):
        d = np.asarray(demonstrated, dtype=np.float64).reshape(-1, 2)
        ax.plot(d[:, 0], d[:, 1], "o", mfc="none", mec="white", ms=7, label="demonstrated")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or f"Reward uncertainty, planner {umap.planner} (step {umap.step})")
    fig.tight_layout()
    return fig


def render_uncertainty(terrain: Terrain, umap: UncertaintyMap, path_png: str | Path,
                       **kwargs) -> Path:
    """Write :func:`uncertainty_figure` to a PNG and return its path."""
    return save_figure(uncertainty_figure(terrain, umap, **kwargs), path_png)

