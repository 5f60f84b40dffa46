"""The files of one recommendation: PNGs, ``recommendation.json`` and the optional HTML page.

What ``droid-rl recommend`` writes (docs/explain.md). It sits above both
:mod:`~droid_rl.explain.recommend` (the recommendation itself) and :mod:`~droid_rl.explain.html`
(the interactive page), so neither of those imports the other's caller.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from droid_rl.explain.html import HTML_NAME, require_plotly, write_html
from droid_rl.explain.recommend import Recommendation, attribution_figure
from droid_rl.explain.topk import render_top_k
from droid_rl.explain.uncertainty import render_uncertainty
from envs.mars import Terrain, WaypointGrid, build_grid

__all__ = ["write_report"]


def write_report(rec: Recommendation, terrain: Terrain, out: str | Path, *,
                 grid: WaypointGrid | None = None, html: bool = False,
                 alternatives: Sequence[Recommendation] = ()) -> dict[str, Path]:
    """Write the PNGs and ``recommendation.json`` into ``out``; returns ``{name: path}``.

    Files: ``topk_start.png`` and ``topk_midpoint.png`` (Figure-3 style, top-k of each decision),
    ``uncertainty.png`` (Figure-4 style), ``attribution.png`` (Shapley bars),
    ``recommendation.json`` (:meth:`Recommendation.to_dict` plus a ``files`` entry) and, with
    ``html=True``, ``recommendation.html`` (:mod:`droid_rl.explain.html`: one self-contained
    interactive page whose planner selector offers ``rec`` first, then ``alternatives``, e.g.
    :func:`~droid_rl.explain.html.recommend_planners` for the other planners).

    Raises:
        ConfigError: ``html=True`` without the html extra (plotly), before anything is written.
    """
    import matplotlib.pyplot as plt

    if html:
        require_plotly()
        others = [a for a in alternatives if a.planner != rec.planner]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    grid = build_grid(terrain) if grid is None else grid
    files = {
        "topk_start": render_top_k(terrain, grid, rec.top_k[0], out / "topk_start.png",
                                   chosen=rec.path, expert=rec.expert),
        "topk_midpoint": render_top_k(terrain, grid, rec.top_k[1], out / "topk_midpoint.png",
                                      chosen=rec.path, expert=rec.expert),
        "uncertainty": render_uncertainty(terrain, rec.uncertainty, out / "uncertainty.png"),
    }
    fig = attribution_figure(rec.attribution)
    try:
        fig.savefig(out / "attribution.png", dpi=90)
    finally:
        plt.close(fig)
    files["attribution"] = out / "attribution.png"
    if html:
        files["html"] = write_html([rec, *others], terrain, out / HTML_NAME, grid=grid)
    report = rec.to_dict()
    report["files"] = {k: v.name for k, v in files.items()}
    if html:
        report["html_planners"] = [rec.planner, *(a.planner for a in others)]
    (out / "recommendation.json").write_text(json.dumps(report, indent=1))
    files["json"] = out / "recommendation.json"
    return files
