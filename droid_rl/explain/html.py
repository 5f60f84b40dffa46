"""One self-contained interactive page per recommendation (docs/explain.md, "The planner's page").

``recommendation.html`` holds what the PNGs of :func:`~droid_rl.explain.report.write_report`
show, but can be turned around and hovered, and switches between planners:

- the 3D terrain (unknown cells as a grey sheet at the lowest height), the recommended path
  (``S``, ``W1``, ``E``), the expert's path of a generated sol (``S``, ``X1``, ``X2``), the goal;
- the top-k waypoints of both decisions, hover text giving rank, Q, the named features and the
  Shapley values of each;
- the reward-uncertainty map (``log sigma`` over the 64x64 waypoint grid) as a layer that replaces
  the height colouring of the terrain;
- the Shapley bars of the path, per decision;
- a selector between the planners given (by default every planner the model knows and ``task``),
  each precomputed, so the page needs no model and no server.

It is built with Plotly (the ``html`` extra: ``pip install 'droid-rl[html]'``); plotly.js is
inlined, so the page opens offline and makes no network request. With a terrain display of at
most 128 x 128 cells it stays around 5-6 MB (plotly.js is ~4.8 MB of it).
"""

from __future__ import annotations

import html as _html
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.explain._common import PlannerSpec, as_model, check_planner, explained
from droid_rl.explain.recommend import Recommendation, recommend_path
from droid_rl.explain.shapley import FEATURE_GROUPS
from envs.mars import FEATURE_NAMES, Terrain, WaypointGrid, build_grid

__all__ = ["check_planners", "html_page", "planner_choices", "recommend_planners", "require_plotly", "write_html"]

#: The file ``write_report(..., html=True)`` writes.
HTML_NAME = "recommendation.html"

# Colours: terrain from dark to light rust; paths and markers readable on it.
_TERRAIN_SCALE = [[0.0, "#3b1f12"], [0.5, "#a0552d"], [1.0, "#f3cf9c"]]
_UNKNOWN_SCALE = [[0.0, "#8c8c8c"], [1.0, "#8c8c8c"]]
_RECOMMENDED, _EXPERT, _TOP0, _TOP1, _GOAL = "#e3242b", "#1f5fd1", "#1a9e3a", "#00a4b4", "#ffd400"


def require_plotly():
    """Import and return :mod:`plotly`, or raise a one-line error naming the extra to install.

    Raises:
        ConfigError: plotly is not installed.
    """
    try:
        import plotly
        import plotly.graph_objects  # the submodule the page is built with
    except ImportError:
        raise ConfigError("html: the interactive page needs the html extra (plotly); install it "
                          "with pip install 'droid-rl[html]'") from None
    return plotly


def planner_choices(model) -> list[PlannerSpec]:
    """The planners a page can offer for ``model``: its ids ``0..N-1``, then ``"task"`` when the
    model has a shared task reward and task Q (distilling methods such as DROID)."""
    m = as_model(model)
    out: list[PlannerSpec] = list(range(m.n_members))
    if m.has_task_policy and m.has_task_reward:
        out.append("task")
    return out


def check_planners(model, planners: Sequence[PlannerSpec], name: str = "planners"
                   ) -> list[PlannerSpec]:
    """Validated, de-duplicated planners for a selector (order kept).

    Raises:
        DroidInputError: an empty list, or a planner not in :func:`planner_choices`, named as
            ``name[i]``.
    """
    m = as_model(model)
    known = planner_choices(m)
    if isinstance(planners, (str, int)) or len(planners) == 0:
        raise DroidInputError(f"{name}: expected a non-empty list of planners from {known}, "
                              f"got {planners!r}")
    out: list[PlannerSpec] = []
    for i, p in enumerate(planners):
        try:
            p = check_planner(m, p)
        except DroidInputError:
            p = None
        if p is None or p not in known:
            raise DroidInputError(f"{name}[{i}]: expected one of the planners this model knows "
                                  f"{known}, got {planners[i]!r}")
        if p not in out:
            out.append(p)
    return out


def recommend_planners(model, terrain: Terrain, start: object, goal: object,
                       planners: Sequence[PlannerSpec] | None = None, *, k: int = 10,
                       part: str = "auto", grid: WaypointGrid | None = None,
                       expert: Callable[[PlannerSpec], np.ndarray | None] | None = None,
                       source: str = "policy") -> list[Recommendation]:
    """:func:`~droid_rl.explain.recommend.recommend_path` for each planner of a page's selector.

    Args:
        planners: ids and/or ``"task"`` (default :func:`planner_choices`); duplicates dropped.
        part: the part explained for planner ids; ``"task"`` always explains its task part.
        expert: optional ``planner -> [3, 2]`` expert path (metres) to show beside each.
        source: what the Shapley values explain (``"policy"`` or ``"reward"``, see
            :func:`~droid_rl.explain.recommend.recommend_path`).

    Raises:
        DroidInputError: a planner the model does not know (naming its index in ``planners``).
    """
    m = as_model(model)
    chosen = planner_choices(m) if planners is None else check_planners(m, planners)
    grid = build_grid(terrain) if grid is None else grid
    recs = []
    for p in chosen:
        recs.append(recommend_path(m, terrain, start, goal, p, k=k, grid=grid,
                                   part="auto" if p == "task" else part,
                                   expert=None if expert is None else expert(p), source=source))
    return recs


def _key(planner: PlannerSpec) -> str:
    return str(planner)


def _label(rec: Recommendation) -> str:
    if rec.planner == "task":
        return "task (shared part, any planner)"
    return f"planner {rec.planner}"


def _fmt(v: float) -> str:
    return f"{v:+.3f}"


def _waypoint_hover(rec: Recommendation, step: int, rank: int) -> str:
    """Hover text of one top-k waypoint: rank, Q, position, named features, Shapley values."""
    top = rec.top_k[step]
    f = dict(zip(FEATURE_NAMES, top.features[rank]))
    att = rec.top_k_attribution[step] if rec.top_k_attribution else None
    what = "midpoint, from the start" if step == 0 else "end, from the midpoint"
    chosen = " (recommended)" if rank == 0 else ""
    lines = [f"<b>decision {step + 1} ({what}): rank {rank + 1}{chosen}</b>",
             f"Q = {top.scores[rank]:.3f} nats",
             f"x {top.xy[rank, 0]:.1f} m, y {top.xy[rank, 1]:.1f} m, height {top.heights[rank]:.2f} m"]
    if att is not None:
        lines.append(f"{explained(rec.part, rec.source)} {att.score[0, rank]:.3f} vs average option "
                     f"{att.baseline_score[0, rank]:.3f} nats")
    lines.append("<i>feature group Shapley value (nats): its features</i>")
    for gi, (g, names) in enumerate(FEATURE_GROUPS.items()):
        phi = f" {_fmt(att.values[0, rank, gi])}" if att is not None else ""
        feats = [f"{n} {f[n]:.1f}" for n in names]
        # Two features a line keeps the label narrow enough to sit beside the point.
        rows = [", ".join(feats[i:i + 2]) for i in range(0, len(feats), 2)]
        lines.append(f"<b>{g}{phi}</b>: " + ",<br>&nbsp;&nbsp;&nbsp;&nbsp;".join(rows))
    return "<br>".join(lines)


def _path_hover(rec: Recommendation, labels: Sequence[str], pts: np.ndarray, z: np.ndarray,
                who: str) -> list[str]:
    out = []
    for i, (lab, p, h) in enumerate(zip(labels, pts, z)):
        extra = ""
        if who == "recommended" and i > 0:
            s = rec.attribution.steps[i - 1]
            extra = (f"<br>decision {i}: {explained(rec.part, rec.source)} {s['score']:.3f} vs "
                     "average option "
                     f"{s['baseline_score']:.3f} nats")
        out.append(f"<b>{who} {lab}</b><br>x {p[0]:.1f} m, y {p[1]:.1f} m, height {h:.2f} m{extra}")
    return out


def _terrain_traces(terrain: Terrain, max_side: int) -> tuple[list, dict]:
    """Shared 3D traces (terrain coloured by height, the unknown sheet) and display facts."""
    import plotly.graph_objects as go

    h = terrain.heights
    rows, cols = h.shape
    step = max(1, int(np.ceil(max(rows, cols) / max_side)))
    hs = h[::step, ::step]  # striding, not averaging: an unknown cell stays unknown
    xs = ((np.arange(cols)[::step] + 0.5) * terrain.cell_size).astype(np.float32)
    ys = ((np.arange(rows)[::step] + 0.5) * terrain.cell_size).astype(np.float32)
    known = np.isfinite(hs)
    floor = float(np.nanmin(h))
    traces = [go.Surface(
        x=xs, y=ys, z=np.where(known, hs, np.nan).astype(np.float32), colorscale=_TERRAIN_SCALE,
        name="terrain (height)", meta={"layer": "height"},
        colorbar={"title": {"text": "height (m)"}, "len": 0.6, "x": 1.0},
        hovertemplate="x %{x:.1f} m, y %{y:.1f} m<br>height %{z:.2f} m<extra>terrain</extra>")]
    if (~known).any():
        # Unknown cells as a flat grey sheet at the lowest height: visible from any angle.
        traces.append(go.Surface(
            x=xs, y=ys, z=np.where(known, np.nan, floor).astype(np.float32),
            colorscale=_UNKNOWN_SCALE, showscale=False, opacity=0.55, showlegend=True,
            name="unknown to the rover (grey)",
            hovertemplate="x %{x:.1f} m, y %{y:.1f} m<br>no data: unknown to the rover"
                          "<extra></extra>"))
    relief = float(np.nanmax(h) - floor)
    return traces, {"step": step, "display_shape": list(hs.shape), "relief_m": relief,
                    "lift_m": max(0.3, 0.03 * relief)}


def _planner_traces(rec: Recommendation, grid: WaypointGrid, lift: float) -> list:
    """Per-planner 3D traces: uncertainty layer, paths, top-k of both decisions, goal."""
    import plotly.graph_objects as go

    n = grid.n
    gxy = grid.xy.reshape(n, n, 2)
    unc = rec.uncertainty
    custom = np.stack([unc.log_std, unc.mean], -1).astype(np.float32)
    traces = [go.Surface(
        x=gxy[0, :, 0].astype(np.float32), y=gxy[:, 0, 1].astype(np.float32),
        z=(grid.heights_2d + 0.25 * lift).astype(np.float32),
        surfacecolor=unc.log_std.astype(np.float32), customdata=custom, colorscale="Magma",
        name="reward uncertainty", meta={"layer": "uncertainty"}, visible=False,
        colorbar={"title": {"text": f"log std,<br>{unc.part} reward"}, "len": 0.6, "x": 1.0},
        hovertemplate="x %{x:.1f} m, y %{y:.1f} m<br>log std %{customdata[0]:.3f}<br>"
                      "mean reward %{customdata[1]:.3f} nats<extra>moving here from the start"
                      "</extra>")]
    for who, pts, labels, colour in (("recommended", rec.path, ("S", "W1", "E"), _RECOMMENDED),
                                     ("expert", rec.expert, ("S", "X1", "X2"), _EXPERT)):
        if pts is None:
            continue
        pts = np.asarray(pts, dtype=np.float64)
        z = grid.height_at(pts)
        traces.append(go.Scatter3d(
            x=pts[:, 0], y=pts[:, 1], z=z + lift, mode="lines+markers+text", text=list(labels),
            textposition="top center", name=f"{who} path", line={"color": colour, "width": 6},
            marker={"size": 5, "color": colour}, textfont={"color": colour, "size": 13},
            hovertext=_path_hover(rec, labels, pts, z, who), hoverinfo="text"))
    for step, colour in ((0, _TOP0), (1, _TOP1)):
        top = rec.top_k[step]
        what = "midpoints (decision 1)" if step == 0 else "ends (decision 2)"
        traces.append(go.Scatter3d(
            x=top.xy[:, 0], y=top.xy[:, 1], z=top.heights + 1.6 * lift, mode="markers+text",
            text=[str(r + 1) for r in range(top.k)], textposition="top center",
            name=f"top {top.k} {what}",
            marker={"size": 4, "color": colour, "symbol": "diamond"},
            textfont={"color": colour, "size": 10},
            hovertext=[_waypoint_hover(rec, step, r) for r in range(top.k)], hoverinfo="text"))
    g = np.asarray(rec.goal, dtype=np.float64)
    traces.append(go.Scatter3d(
        x=[g[0]], y=[g[1]], z=grid.height_at(g[None]) + lift, mode="markers+text", text=["goal"],
        textposition="top center", name="goal",
        marker={"size": 7, "color": _GOAL, "symbol": "square", "line": {"color": "black"}},
        hovertext=[f"<b>goal</b><br>x {g[0]:.1f} m, y {g[1]:.1f} m"], hoverinfo="text"))
    return traces


def _bars(rec: Recommendation) -> list:
    import plotly.graph_objects as go

    groups = list(rec.attribution.groups)
    out = []
    for s in rec.attribution.steps:
        name = f"decision {s['step'] + 1} ({'midpoint' if s['step'] == 0 else 'end'})"
        out.append(go.Bar(y=groups, x=[s["values"][g] for g in groups], orientation="h", name=name,
                          hovertemplate="%{y}: %{x:+.3f} nats<extra>" + name + "</extra>"))
    return out


def _summary(rec: Recommendation) -> str:
    """A short HTML description of the recommendation (escaped)."""
    e = _html.escape
    p = rec.path
    end_gap = float(np.hypot(*(p[2] - rec.goal)))
    score = (f"{rec.attribution.score:.3f} nats vs {rec.attribution.baseline_score:.3f} for "
             "average options")
    rows = [("planner", _label(rec)), ("explained", explained(rec.part, rec.source)),
            ("path (m)", " → ".join(f"({x:.1f}, {y:.1f})" for x, y in p)),
            ("end to goal", f"{end_gap:.1f} m"),
            ("path score", score)]
    src = rec.meta.get("terrain", {}).get("source", {}) if isinstance(rec.meta, dict) else {}
    if rec.expert is not None:
        name = src.get("expert_planner_name")
        who = f"synthetic planner {src.get('expert_planner')} ({name})" if name else "given"
        rows.append(("expert path", " → ".join(f"({x:.1f}, {y:.1f})" for x, y in rec.expert)
                     + f", {who}"))
    return "".join(f"<tr><th>{e(k)}</th><td>{e(str(v))}</td></tr>" for k, v in rows)


def html_page(recs: Sequence[Recommendation], terrain: Terrain, *,
              grid: WaypointGrid | None = None, title: str | None = None,
              max_side: int = 128) -> str:
    """The page's HTML text (see the module docstring); ``recs[0]`` is shown first.

    Args:
        recs: one :class:`Recommendation` per planner of the selector (same terrain, start and
            goal), e.g. from :func:`recommend_planners`.
        max_side: the terrain surface is shown at most this many cells per side (strided).

    Raises:
        ConfigError: plotly is missing. DroidInputError: no recommendation, or two for one planner.
    """
    require_plotly()
    import plotly.graph_objects as go
    import plotly.io as pio
    from plotly.offline import get_plotlyjs

    recs = list(recs)
    if not recs or not all(isinstance(r, Recommendation) for r in recs):
        raise DroidInputError("recs: expected a non-empty list of Recommendation")
    keys = [_key(r.planner) for r in recs]
    if len(set(keys)) != len(keys):
        raise DroidInputError(f"recs: expected one recommendation per planner, got planners {keys}")
    if isinstance(max_side, bool) or not isinstance(max_side, (int, np.integer)) or max_side < 2:
        raise DroidInputError(f"max_side: expected an integer >= 2, got {max_side!r}")
    grid = build_grid(terrain) if grid is None else grid
    shared, info = _terrain_traces(terrain, int(max_side))
    aspect_y = terrain.height_m / terrain.width_m
    layout3d = go.Layout(
        margin={"l": 0, "r": 0, "t": 30, "b": 0}, height=700, uirevision="keep",
        legend={"x": 0.0, "y": 1.0, "bgcolor": "rgba(255,255,255,0.75)"},
        hoverlabel={"align": "left", "font": {"size": 11}},
        scene={"xaxis": {"title": {"text": "x (m)"}}, "yaxis": {"title": {"text": "y (m)"}},
               "zaxis": {"title": {"text": "height (m)"}}, "aspectmode": "manual",
               "aspectratio": {"x": 1.0, "y": aspect_y, "z": 0.35},
               "camera": {"eye": {"x": -1.1, "y": -1.5, "z": 0.9}}})
    scene = json.loads(pio.to_json(go.Figure(data=shared, layout=layout3d), validate=False))
    bars_layout = json.loads(pio.to_json(go.Figure(layout=go.Layout(
        barmode="group", height=360, margin={"l": 110, "r": 20, "t": 30, "b": 50},
        yaxis={"autorange": "reversed"}, legend={"orientation": "h", "y": -0.2},
        xaxis={"zeroline": True, "zerolinecolor": "black"})), validate=False))["layout"]
    planners = {}
    for r, key in zip(recs, keys):
        fig = go.Figure(data=_planner_traces(r, grid, info["lift_m"]) + _bars(r))
        data = json.loads(pio.to_json(fig, validate=False))["data"]
        n3 = len(data) - len(r.attribution.steps)
        planners[key] = {
            "label": _label(r), "scene": data[:n3], "bars": data[n3:], "summary": _summary(r),
            "bars_title": f"Why this path: Shapley values of its {explained(r.part, r.source)} per "
                          "feature group, per decision",
            # the bars' title names the quantity; the axis keeps to the unit, short enough to fit
            "xaxis_title": "Shapley value (nats vs the average candidate)"}
    payload = {"order": keys, "scene": scene, "bars_layout": bars_layout, "planners": planners,
               "display": info}
    # Inside <script> a literal "</" could close the element; JSON allows "<\/" for it.
    blob = json.dumps(payload, separators=(",", ":")).replace("</", "<\\/")
    t = title or (f"Recommended path on {terrain.name}" if terrain.name else "Recommended path")
    options = "".join(f'<option value="{_html.escape(k)}">{_html.escape(planners[k]["label"])}'
                      f"</option>" for k in keys)
    note = (f"terrain shown at {info['display_shape'][0]} x {info['display_shape'][1]} cells"
            + (f" (one cell in {info['step']} per side of {terrain.shape[0]} x {terrain.shape[1]})"
               if info["step"] > 1 else "") + "; grey sheet: cells unknown to the rover")
    return _TEMPLATE.format(title=_html.escape(t), plotly=get_plotlyjs(), data=blob,
                            options=options, note=_html.escape(note), script=_SCRIPT)


def write_html(recs: Sequence[Recommendation], terrain: Terrain, path: str | Path, **kwargs) -> Path:
    """Write :func:`html_page` to ``path`` (UTF-8) and return it."""
    text = html_page(recs, terrain, **kwargs)
    path = Path(path)
    path.write_text(text, encoding="utf-8")
    return path


_TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ font-family: sans-serif; margin: 12px 18px; color: #222; }}
h1 {{ font-size: 20px; margin: 4px 0 8px; }}
h2 {{ font-size: 14px; margin: 10px 0 0; font-weight: 600; }}
#controls {{ display: flex; gap: 28px; align-items: center; flex-wrap: wrap; margin-bottom: 6px; }}
#controls label {{ margin-right: 6px; }}
#main {{ display: grid; grid-template-columns: minmax(600px, 3fr) minmax(380px, 2fr); gap: 12px; }}
#summary th {{ text-align: left; padding-right: 10px; vertical-align: top; font-weight: 600; }}
#summary {{ font-size: 13px; border-collapse: collapse; margin-bottom: 8px; }}
.note {{ font-size: 12px; color: #666; }}
#error {{ display: none; background: #fdd; padding: 8px; }}
</style>
<script>{plotly}</script>
</head>
<body>
<h1>{title}</h1>
<div id="error"></div>
<div id="controls">
 <span><label for="planner">planner</label><select id="planner">{options}</select></span>
 <span>terrain colour:
  <label><input type="radio" name="layer" value="height" checked> height</label>
  <label><input type="radio" name="layer" value="uncertainty"> reward uncertainty (log std)</label>
 </span>
</div>
<div class="note">{note}. Drag to turn the terrain, scroll to zoom, hover a waypoint for its rank,
Q, features and Shapley values; legend entries toggle layers.</div>
<div id="main">
 <div id="scene"></div>
 <div><table id="summary"></table><h2 id="bars-title"></h2><div id="bars"></div></div>
</div>
<script type="application/json" id="droid-data">{data}</script>
<script>{script}</script>
</body>
</html>
"""

_SCRIPT = r"""
(function () {
  const err = document.getElementById('error');
  window.addEventListener('error', function (e) {
    err.style.display = 'block';
    err.textContent = 'error: ' + e.message;
    document.body.dataset.error = e.message;
  });
  const D = JSON.parse(document.getElementById('droid-data').textContent);
  const sel = document.getElementById('planner');
  const config = {displaylogo: false, responsive: true};
  function layer() { return document.querySelector('input[name=layer]:checked').value; }
  function sceneTraces(p) {
    const want = layer();
    return D.scene.data.concat(p.scene).map(function (t) {
      const c = Object.assign({}, t);
      if (t.meta && t.meta.layer) { c.visible = t.meta.layer === want; }
      return c;
    });
  }
  function show() {
    const key = sel.value;
    const p = D.planners[key];
    document.body.dataset.ready = '';
    document.getElementById('summary').innerHTML = p.summary;
    document.getElementById('bars-title').textContent = p.bars_title;
    const bl = Object.assign({}, D.bars_layout);
    bl.xaxis = Object.assign({}, bl.xaxis, {title: {text: p.xaxis_title}});
    Promise.all([
      Plotly.react('scene', sceneTraces(p), D.scene.layout, config),
      Plotly.react('bars', p.bars.map(function (t) { return Object.assign({}, t); }), bl, config)
    ]).then(function () { document.body.dataset.ready = key + '|' + layer(); });
  }
  sel.addEventListener('change', show);
  document.querySelectorAll('input[name=layer]').forEach(function (r) {
    r.addEventListener('change', show);
  });
  sel.value = D.order[0];
  show();
})();
"""
