"""A recommended three-waypoint path with its alternatives and its explanation, as one report.

The path is the planner's greedy policy (supplement Eq. 2): from the start the midpoint
``argmax_a Q_i(s_0, a)``, then from the midpoint the end ``argmax_a Q_i(s_1, a)``. At both decisions
the top-k alternatives are kept; the path's learned score is explained with Shapley values
(:func:`~droid_rl.explain.shapley.attribute_path`) and the reward uncertainty of the first decision
is mapped (:mod:`~droid_rl.explain.uncertainty`). :func:`~droid_rl.explain.report.write_report`
writes the report's files.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from droid_rl.explain._common import (
    PlannerSpec,
    as_model,
    check_planner,
    check_source,
    explained,
    make_query,
    resolve_part,
)
from droid_rl.explain.shapley import (
    Attribution,
    PathAttribution,
    attribute_actions,
    attribute_path,
)
from droid_rl.explain.topk import TopK, top_k_from_query
from droid_rl.explain.uncertainty import UncertaintyMap, uncertainty_from_query
from envs.mars import Terrain, WaypointGrid, build_grid

__all__ = ["Recommendation", "attribution_figure", "recommend_path"]


@dataclass
class Recommendation:
    """Everything ``droid-rl recommend`` reports.

    Attributes:
        planner: id or ``"task"``; part: the part explained; source: what is explained,
            ``"policy"`` (the planner's action values) or ``"reward"``.
        path: ``[3, 2]`` start, midpoint, end (metres); heights: ``[3]`` IDW heights.
        actions: ``[2]`` midpoint and end action indices.
        top_k: the two decisions' :class:`~droid_rl.explain.topk.TopK`.
        attribution: :class:`~droid_rl.explain.shapley.PathAttribution` of the path.
        uncertainty: :class:`~droid_rl.explain.uncertainty.UncertaintyMap` of the first decision.
        expert: optional ``[3, 2]`` expert path for comparison.
        top_k_attribution: per decision, the :class:`~droid_rl.explain.shapley.Attribution` of its
            top-k waypoints (``values [1, k, 6]``, same part and baseline as ``attribution``).
    """

    planner: PlannerSpec
    part: str
    goal: np.ndarray
    path: np.ndarray
    heights: np.ndarray
    actions: np.ndarray
    top_k: list[TopK]
    attribution: PathAttribution
    uncertainty: UncertaintyMap
    expert: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    top_k_attribution: list[Attribution] | None = None
    source: str = "policy"

    def to_dict(self) -> dict:
        out = {
            "planner": self.planner,
            "part": self.part,
            "source": self.source,
            "goal_m": self.goal.tolist(),
            "path": [{"name": n, "x_m": float(p[0]), "y_m": float(p[1]), "height_m": float(h),
                      **({"action": int(a)} if a is not None else {})}
                     for n, p, h, a in zip(("start", "midpoint", "end"), self.path, self.heights,
                                           (None, *self.actions))],
            "end_to_goal_m": float(np.hypot(*(self.path[2] - self.goal))),
            "top_k": self._top_k_dicts(),
            "attribution": self.attribution.to_dict(),
            "uncertainty": self.uncertainty.summary(),
            **self.meta,
        }
        if self.expert is not None:
            out["expert_path_m"] = self.expert.tolist()
        return out

    def _top_k_dicts(self) -> list[dict]:
        """:meth:`TopK.to_dict` of both decisions, each waypoint with its ``shapley`` values."""
        out = [t.to_dict() for t in self.top_k]
        for t, att in zip(out, self.top_k_attribution or ()):
            for w, vals in zip(t["waypoints"], att.as_dicts()[0]):
                w["shapley"] = vals
        return out


def recommend_path(model, terrain: Terrain, start: object, goal: object, planner: PlannerSpec, *,
                   k: int = 10, part: str = "auto", grid: WaypointGrid | None = None,
                   expert: np.ndarray | None = None, source: str = "policy") -> Recommendation:
    """Greedy midpoint then end under ``planner``'s learned Q, with top-k, Shapley and uncertainty.

    Args:
        model: a trained Mars method; terrain: as the rover knows it (metres, NaN = unknown).
        start, goal: ``(x, y)`` metres. planner: demonstrator id or ``"task"``.
        k: alternatives per decision. part: the part to explain (see
            :func:`~droid_rl.explain._common.resolve_part`).
        source: what the Shapley values explain: ``"policy"`` (the planner's learned action
            values, default) or ``"reward"`` (the posterior-mean reward); the uncertainty map is
            always the reward's.
        expert: an optional ``[3, 2]`` expert path, kept for the figures and the report.
    """
    m = as_model(model)
    planner = check_planner(m, planner)
    requested = part
    part = resolve_part(m, planner, part, check_source(source))
    grid = build_grid(terrain) if grid is None else grid
    q0 = make_query(terrain, start, goal, step=0, grid=grid)
    t0 = top_k_from_query(m, q0, planner, k)
    mid = grid.xy[t0.greedy_action]
    q1 = make_query(terrain, mid, goal, step=1, start=q0.start, grid=grid)
    t1 = top_k_from_query(m, q1, planner, k)
    end = grid.xy[t1.greedy_action]
    path = np.stack([q0.start, mid, end])
    att = attribute_path(m, terrain, path, planner, goal=q0.goal, part=part, source=source)
    unc = uncertainty_from_query(m, q0, planner, resolve_part(m, planner, requested))
    # The alternatives explained like the path (candidate-mean baseline of their state), so a
    # planner can see why rank 2 lost to rank 1.
    top_att = [attribute_actions(m, q, t.actions, planner, part, source=source)
               for q, t in ((q0, t0), (q1, t1))]
    return Recommendation(planner, part, q0.goal, path, grid.height_at(path),
                          np.array([t0.greedy_action, t1.greedy_action], dtype=np.int64),
                          [t0, t1], att, unc, None if expert is None else np.asarray(expert),
                          top_k_attribution=top_att, source=source)


def attribution_figure(att: PathAttribution, title: str | None = None):
    """Bar chart of the path's Shapley values per feature group, one bar set per decision."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(att.groups)
    y = np.arange(len(groups))
    fig, ax = plt.subplots(figsize=(7, 4))
    h = 0.38
    for j, s in enumerate(att.steps):
        ax.barh(y + (j - 0.5) * h, [s["values"][g] for g in groups], height=h,
                label=f"step {s['step']} ({'midpoint' if s['step'] == 0 else 'end'})")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(y, groups)
    ax.invert_yaxis()
    ax.set_xlabel(f"Shapley value of the {explained(att.part, att.source)} (nats vs the average "
                  "candidate)")
    ax.legend(fontsize=8)
    ax.set_title(title or f"Why this path: score {att.score:.2f} vs baseline {att.baseline_score:.2f}")
    fig.tight_layout()
    return fig
