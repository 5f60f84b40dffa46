"""Top-k next waypoints under a planner's learned Q, and a 3D terrain figure like supplement Fig. 3.

For one decision (:func:`~droid_rl.explain._common.make_query`), every grid waypoint ``a`` is scored
with the planner's learned ``Q_i(s, a)`` (the task part ``Q_task`` for ``planner="task"``); the
``k`` best are the options a rover planner can pick from when they disagree with the top one. The
first is always the policy's greedy action ``argmax_a Q_i(s, a)`` (ties broken towards the lower
action index, as ``argmax`` does).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from droid_rl.errors import DroidInputError
from droid_rl.explain._common import (
    PlannerSpec,
    Query,
    as_model,
    check_planner,
    make_query,
    q_part,
    save_figure,
    tensor,
)
from envs.mars import FEATURE_NAMES, Terrain, WaypointGrid, paths_figure

__all__ = ["TopK", "render_top_k", "top_k_figure", "top_k_from_query", "top_k_waypoints"]


@dataclass
class TopK:
    """The ``k`` highest-rated next waypoints of one decision.

    Attributes:
        planner: planner id or ``"task"``; step: 0 or 1.
        current, goal: ``[2]`` metres.
        actions: ``[k]`` int64 action indices (``row = a // 64, col = a % 64``), best first.
        xy: ``[k, 2]`` waypoint positions, metres; heights: ``[k]`` IDW heights, metres.
        scores: ``[k]`` learned Q values (nats), descending.
        features: ``[k, 13]`` their action features (:data:`envs.mars.FEATURE_NAMES`).
        q: ``[4096]`` Q of every candidate; greedy_action: ``argmax q``.
        state: ``[9]`` the decision's state.
    """

    planner: PlannerSpec
    step: int
    current: np.ndarray
    goal: np.ndarray
    actions: np.ndarray
    xy: np.ndarray
    heights: np.ndarray
    scores: np.ndarray
    features: np.ndarray
    q: np.ndarray
    greedy_action: int
    state: np.ndarray

    @property
    def k(self) -> int:
        return len(self.actions)

    def to_dict(self) -> dict:
        """JSON-friendly form: one entry per waypoint with rank, action, cell, position, Q and
        named features."""
        rows = []
        for r, (a, p, h, s, f) in enumerate(zip(self.actions, self.xy, self.heights, self.scores,
                                                self.features)):
            rows.append({
                "rank": r + 1, "action": int(a), "row": int(a) // 64, "col": int(a) % 64,
                "x_m": float(p[0]), "y_m": float(p[1]), "height_m": float(h), "q": float(s),
                "features": {n: float(v) for n, v in zip(FEATURE_NAMES, f)},
            })
        return {"planner": self.planner, "step": self.step,
                "from_m": [float(v) for v in self.current], "goal_m": [float(v) for v in self.goal],
                "greedy_action": int(self.greedy_action), "waypoints": rows}


def top_k_from_query(model, query: Query, planner: PlannerSpec, k: int = 10) -> TopK:
    """:func:`top_k_waypoints` for a prepared :class:`~droid_rl.explain._common.Query`."""
    m = as_model(model)
    planner = check_planner(m, planner)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= len(query.features):
        raise DroidInputError(f"k: expected an integer in 1..{len(query.features)}, got {k!r}")
    q = q_part(m, planner, tensor(query.state[None]), tensor(query.features[None]))[0].numpy()
    # A stable sort on -q keeps the lowest index first among ties, so rank 1 == argmax(q).
    order = np.argsort(-q, kind="stable")[: int(k)]
    xy = query.grid.xy[order]
    return TopK(planner, query.step, query.current.copy(), query.goal.copy(), order.astype(np.int64),
                xy, query.grid.heights[order], q[order], query.features[order], q,
                int(np.argmax(q)), query.state.copy())


def top_k_waypoints(model, terrain: Terrain, current: object, goal: object, planner: PlannerSpec,
                    *, k: int = 10, step: int = 0, start: object | None = None,
                    grid: WaypointGrid | None = None) -> TopK:
    """The ``k`` highest-rated next waypoints under ``planner``'s learned Q.

    Args:
        model: a trained Mars method (``LearnedModel`` or the loss from ``build_loss`` /
            ``load_method``).
        terrain: the terrain as the rover knows it (NaN = unknown); positions in metres.
        current: where the rover is (the start at step 0, the midpoint at step 1).
        goal: the episode's goal.
        planner: demonstrator id of the model, or ``"task"`` for the shared task Q alone.
        k: how many (default 10, as in the supplement's Figure 3).
        step: 0 (choose the midpoint) or 1 (choose the end).
        start: the episode's start at step 1 (sets the features' reference distance).

    Returns:
        :class:`TopK`, best first.
    """
    return top_k_from_query(model, make_query(terrain, current, goal, step=step, start=start,
                                              grid=grid), planner, k)


def top_k_figure(terrain: Terrain, grid: WaypointGrid, top: TopK, *,
                 chosen: Sequence | None = None, expert: Sequence | None = None,
                 title: str | None = None):
    """3D terrain with the top-k waypoints highlighted (supplement Figure 3).

    Built on :func:`envs.mars.paths_figure` (3D view + top view): the chosen (model) path and the
    expert path are drawn and their waypoints labelled ``S``, ``W1``, ``E`` (model) and ``S``,
    ``X1``, ``X2`` (expert); the top-k candidates are green markers raised above the surface with
    their rank.

    Args:
        chosen, expert: ``[n, 2]`` waypoint lists (metres), optional.
    """
    paths: dict[str, np.ndarray] = {}
    if expert is not None:
        paths["expert"] = np.asarray(expert, dtype=np.float64)
    if chosen is not None:
        paths["model"] = np.asarray(chosen, dtype=np.float64)
    if not paths:  # paths_figure needs something to draw: the current point and the goal
        paths["current -> goal"] = np.stack([top.current, top.goal])
    step_name = "start" if top.step == 0 else "waypoint 1"
    fig = paths_figure(terrain, grid, paths, title=title or
                       f"Top {top.k} waypoints from the {step_name} (planner {top.planner})")
    ax3, ax2 = fig.axes[0], fig.axes[1]
    relief = float(np.nanmax(terrain.heights) - np.nanmin(terrain.heights))
    lift = 0.15 * max(relief, 1.0)  # float the candidates above the surface so they stay visible
    ax3.scatter(top.xy[:, 0], top.xy[:, 1], top.heights + lift, c="limegreen", s=30,
                edgecolors="darkgreen", depthshade=False, label=f"top {top.k}", zorder=20)
    ax2.scatter(top.xy[:, 0], top.xy[:, 1], c="limegreen", s=36, edgecolors="darkgreen",
                label=f"top {top.k}", zorder=5)
    for r, p in enumerate(top.xy[: min(top.k, 10)]):
        ax2.annotate(str(r + 1), p, fontsize=7, color="darkgreen", xytext=(3, 3),
                     textcoords="offset points")
    labels: Mapping[str, tuple[tuple[str, ...], str]] = {
        "model": (("S", "W1", "E"), "tab:orange"), "expert": (("S", "X1", "X2"), "tab:red")}
    for name, pts in paths.items():
        if name not in labels:
            continue
        names, colour = labels[name]
        z = grid.height_at(pts) + lift
        for text, p, zz in zip(names, pts, z):
            ax3.text(p[0], p[1], zz, text, color=colour, fontsize=9, fontweight="bold")
            ax2.annotate(text, p, color=colour, fontsize=9, fontweight="bold", xytext=(-10, 5),
                         textcoords="offset points")
    ax2.legend(loc="upper right", fontsize=8)
    return fig


def render_top_k(terrain: Terrain, grid: WaypointGrid, top: TopK, path_png: str | Path,
                 **kwargs) -> Path:
    """Write :func:`top_k_figure` to a PNG and return its path."""
    return save_figure(top_k_figure(terrain, grid, top, **kwargs), path_png)
