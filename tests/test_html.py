"""The planner's interactive page (docs/explain.md): its content, its bad input, and a real browser.

The browser test opens ``recommendation.html`` in headless Chromium (``tests/chromium.py``) and is
skipped where no Chromium is installed (``.ci/run`` installs one from the system packages).
"""

from __future__ import annotations

import base64
import importlib.util
import io
import json
import re
import sys

import numpy as np
import pytest
import torch
from chromium import Chromium, find_chromium  # tests/chromium.py

from droid_rl.cli import main
from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.explain import FEATURE_GROUPS, write_report
from droid_rl.explain.html import (
    html_page,
    planner_choices,
    recommend_planners,
    write_html,
)
from droid_rl.methods import build_loss, save_method
from envs.mars import (
    FEATURE_NAMES,
    TerrainParams,
    build_grid,
    generate_terrain,
    occlude,
)

# Everything but the missing-extra test needs the html extra (in [test]).
needs_plotly = pytest.mark.skipif(importlib.util.find_spec("plotly") is None,
                                  reason="the html extra (plotly) is not installed")

START, GOAL = (8.5, 8.5), (55.5, 50.5)
EXPERT = np.array([START, (30.0, 20.0), GOAL])
K = 4


@pytest.fixture(scope="module")
def recs():
    """An untrained 2-planner DROID model (its scores are arbitrary but fixed: enough to draw),
    an occluded 64x64-cell terrain, and its recommendations for planners 0, 1 and task."""
    torch.manual_seed(0)
    loss = build_loss("droid", n_demonstrators=2, obs_dim=9, n_actions=4096,
                      feature_dim=len(FEATURE_NAMES))
    terrain = occlude(generate_terrain(3, TerrainParams(shape=(64, 64), cell_size=1.0)), START)
    grid = build_grid(terrain)
    recs = recommend_planners(loss, terrain, START, GOAL, k=K, grid=grid, expert=lambda p: EXPERT)
    return {"loss": loss, "terrain": terrain, "grid": grid, "recs": recs}


@pytest.fixture(scope="module")
def setup(recs, tmp_path_factory):
    """:func:`recs` and the page written from them."""
    page = write_html(recs["recs"], recs["terrain"],
                      tmp_path_factory.mktemp("html") / "recommendation.html", grid=recs["grid"])
    return {**recs, "page": page}


def _payload(text: str) -> dict:
    m = re.search(r'<script type="application/json" id="droid-data">(.*?)</script>', text, re.DOTALL)
    assert m, "no data block"
    return json.loads(m.group(1))


def _array(spec, dtype=None) -> np.ndarray:
    """A plotly typed-array spec (``{"dtype", "bdata", "shape"}``) or a list, as numpy."""
    if isinstance(spec, dict):
        a = np.frombuffer(base64.b64decode(spec["bdata"]), dtype=np.dtype(spec["dtype"]))
        if "shape" in spec:
            a = a.reshape([int(s) for s in str(spec["shape"]).split(",")])
        return a
    return np.asarray(spec, dtype=dtype)


@needs_plotly
def test_page_is_self_contained_and_holds_every_planner(setup):
    text = setup["page"].read_text(encoding="utf-8")
    size = setup["page"].stat().st_size
    assert size < 10e6, size  # one file under ~10 MB for a 64x64 grid
    # No external script, style sheet or frame: plotly.js is inline.
    assert not re.search(r"<(script|link|iframe|img)[^>]+(src|href)=", text)
    assert "Plotly.react" in text and len(text) > 3e6  # the bundle itself is ~4.8 MB
    data = _payload(text)
    assert data["order"] == ["0", "1", "task"]
    assert planner_choices(setup["loss"]) == [0, 1, "task"]
    terrain = setup["terrain"]
    surface = data["scene"]["data"][0]
    z = _array(surface["z"])
    # Unknown cells are holes in the height surface and exactly the cells of the grey sheet.
    np.testing.assert_array_equal(np.isnan(z), ~terrain.known)
    sheet = data["scene"]["data"][1]
    assert "unknown" in sheet["name"]
    np.testing.assert_array_equal(np.isfinite(_array(sheet["z"])), ~terrain.known)
    for rec, key in zip(setup["recs"], data["order"]):
        p = data["planners"][key]
        names = [t["name"] for t in p["scene"]]
        assert names[:3] == ["reward uncertainty", "recommended path", "expert path"]
        unc = p["scene"][0]
        assert unc["meta"] == {"layer": "uncertainty"} and unc["visible"] is False
        np.testing.assert_allclose(_array(unc["surfacecolor"]), rec.uncertainty.log_std,
                                   rtol=1e-6)
        path = p["scene"][1]
        np.testing.assert_allclose(np.c_[_array(path["x"]), _array(path["y"])], rec.path)
        np.testing.assert_allclose(np.c_[_array(p["scene"][2]["x"]), _array(p["scene"][2]["y"])],
                                   EXPERT)
        for step in (0, 1):
            top = next(t for t in p["scene"] if f"decision {step + 1})" in t["name"])
            att = rec.top_k_attribution[step]
            assert len(top["hovertext"]) == K
            for r, hover in enumerate(top["hovertext"]):
                assert f"rank {r + 1}" in hover
                assert f"Q = {rec.top_k[step].scores[r]:.3f}" in hover
                assert all(n in hover for n in FEATURE_NAMES)
                for gi, g in enumerate(FEATURE_GROUPS):
                    assert f"<b>{g} {att.values[0, r, gi]:+.3f}</b>: " in hover, (g, hover)
        bars = p["bars"]
        assert len(bars) == 2
        for s, b in zip(rec.attribution.steps, bars):
            assert list(b["y"]) == list(FEATURE_GROUPS)
            np.testing.assert_allclose(_array(b["x"], float), [s["values"][g] for g in b["y"]])
    assert data["planners"]["task"]["bars_title"].count("task action value") == 1  # Q, by default


def test_top_k_shapley_adds_up_and_first_is_the_path(recs):
    """The hovered Shapley values are efficient, and rank 1's equal the path's first decision."""
    for rec in recs["recs"]:
        for step, att in enumerate(rec.top_k_attribution):
            np.testing.assert_allclose(att.values.sum(-1), att.score - att.baseline_score,
                                       atol=1e-4)
            path_vals = [rec.attribution.steps[step]["values"][g] for g in FEATURE_GROUPS]
            np.testing.assert_allclose(att.values[0, 0], path_vals, atol=1e-4)
        rows = rec.to_dict()["top_k"][0]["waypoints"]
        assert set(rows[0]["shapley"]) == set(FEATURE_GROUPS)


@needs_plotly
def test_unknown_planner_in_selector(recs):
    s = recs
    with pytest.raises(DroidInputError, match=r"planners\[1\]: .*\[0, 1, 'task'\].*got 5"):
        recommend_planners(s["loss"], s["terrain"], START, GOAL, [0, 5], grid=s["grid"])
    with pytest.raises(DroidInputError, match=r"planners\[0\]"):
        recommend_planners(s["loss"], s["terrain"], START, GOAL, ["fast"], grid=s["grid"])
    with pytest.raises(DroidInputError, match="planners"):
        recommend_planners(s["loss"], s["terrain"], START, GOAL, [], grid=s["grid"])
    with pytest.raises(DroidInputError, match="one recommendation per planner"):
        html_page([s["recs"][0], s["recs"][0]], s["terrain"], grid=s["grid"])


def test_missing_extra_is_one_line_naming_it(recs, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "plotly", None)  # import plotly now raises ImportError
    out = tmp_path / "report"
    with pytest.raises(ConfigError, match=r"droid-rl\[html\]"):
        write_report(recs["recs"][0], recs["terrain"], out, html=True)
    assert not out.exists()  # refused before anything was written
    rc = main(["recommend", "--terrain", "no-such.npy", "--cell-size", "1", "--start", "1", "1",
               "--goal", "5", "5", "--html", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "pip install 'droid-rl[html]'" in err


@needs_plotly
def test_cli_html(setup, tmp_path, capsys):
    """``recommend --html`` on an elevation file with a saved model: the page and the JSON."""
    s = setup
    dem = tmp_path / "dem.npy"
    np.save(dem, s["terrain"].heights)
    model = save_method(tmp_path / "m.pt", s["loss"], domain="mars")
    out = tmp_path / "out"
    base = ["recommend", "--terrain", str(dem), "--cell-size", "1", "--start", *map(str, START),
            "--goal", *map(str, GOAL), "--model", str(model), "--k", "3", "--out", str(out),
            "--quiet"]
    assert main([*base, "--planner", "1", "--html", "--html-planners", "task", "1"]) == 0
    rep = json.loads((out / "recommendation.json").read_text())
    assert rep["files"]["html"] == "recommendation.html" and rep["html_planners"] == [1, "task"]
    data = _payload((out / "recommendation.html").read_text(encoding="utf-8"))
    assert data["order"] == ["1", "task"]
    capsys.readouterr()
    assert main([*base, "--html", "--html-planners", "0", "7"]) == 2
    assert "--html-planners[1]: " in capsys.readouterr().err  # the unknown one, by its place
    assert main([*base, "--html-planners", "0"]) == 2  # without --html
    assert "only with --html" in capsys.readouterr().err


@needs_plotly
def test_cli_html_generated_sol_has_each_planners_expert(setup, tmp_path):
    """On a generated sol each planner of the selector is shown beside its own synthetic expert."""
    model = save_method(tmp_path / "m.pt", setup["loss"], domain="mars")
    out = tmp_path / "out"
    sols = ["--n-sols", "4", "--n-planners", "2", "--terrain-cells", "64",
            "--terrain-cell-size", "1"]
    assert main(["recommend", "--sol", "1", *sols, "--model", str(model), "--k", "3", "--html",
                 "--out", str(out), "--quiet"]) == 0
    data = _payload((out / "recommendation.html").read_text(encoding="utf-8"))
    assert data["order"] == ["task", "0", "1"]  # --planner (default task) first
    experts = {}
    for key in data["order"]:
        p = data["planners"][key]
        trace = next(t for t in p["scene"] if t["name"] == "expert path")
        experts[key] = np.c_[_array(trace["x"]), _array(trace["y"])]
        assert "synthetic planner" in p["summary"]
    assert "synthetic planner 0 " in data["planners"]["0"]["summary"]
    assert "synthetic planner 1 " in data["planners"]["1"]["summary"]
    # Same start and goal, each planner's own sampled midpoint (they differ for these two).
    np.testing.assert_allclose(experts["0"][[0, 2]], experts["1"][[0, 2]])
    assert not np.allclose(experts["0"][1], experts["1"][1])


@needs_plotly
def test_write_report_html_alone(setup, tmp_path):
    """``write_report(..., html=True)`` without alternatives: a selector of one planner."""
    rec = setup["recs"][1]
    files = write_report(rec, setup["terrain"], tmp_path, grid=setup["grid"], html=True)
    assert files["html"].name == "recommendation.html"
    assert _payload(files["html"].read_text(encoding="utf-8"))["order"] == ["1"]
    assert json.loads(files["json"].read_text())["html_planners"] == [1]


# ---- in a real browser ------------------------------------------------------------------------

def _image(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def _drawn(img: np.ndarray) -> dict[str, float]:
    """What fraction of an RGB screenshot is drawn, and how much of it is terrain or magma.

    ``drawn``: pixels far from white and from plotly's light-blue axis planes; ``terrain``: the
    page's rust colours (red > green > blue, red - blue > 60); ``magma``: the uncertainty
    colourmap's purples and pinks (blue > green + 30, red > green + 30).
    """
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    light = (img.min(-1) > 200)
    colours = len(np.unique(img.reshape(-1, 3) // 8, axis=0))
    return {"drawn": float((~light).mean()), "colours": colours,
            "terrain": float(((r > g) & (g > b) & (r - b > 60)).mean()),
            "magma": float(((b > g + 30) & (r > g + 30)).mean())}


@pytest.mark.slow
@needs_plotly
@pytest.mark.skipif(find_chromium() is None,
                    reason="no Chromium (apt-get install chromium); .ci/run installs it")
def test_page_in_headless_chromium(setup):
    url = setup["page"].resolve().as_uri()
    frame = "new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r(1))))"
    with Chromium(1400, 900) as b:
        blank = _drawn(_image(b.screenshot()))  # about:blank: what the check must tell apart
        b.open(url)
        assert b.wait_for("document.body.dataset.ready", timeout=60) == "0|height"
        b.evaluate(frame)  # the WebGL scene draws on the next animation frame
        height = _drawn(_image(b.screenshot("#scene")))
        b.evaluate("document.querySelector('input[value=uncertainty]').click()")
        assert b.wait_for("document.body.dataset.ready") == "0|uncertainty"
        b.evaluate(frame)
        unc = _drawn(_image(b.screenshot("#scene")))
        b.evaluate("const s = document.getElementById('planner'); s.value = 'task';"
                   "s.dispatchEvent(new Event('change'))")
        assert b.wait_for("document.body.dataset.ready") == "task|uncertainty"
        visible = b.evaluate("document.getElementById('scene').data.map(t => [t.name, t.visible])")
        summary = b.evaluate("document.getElementById('summary').textContent")
        error = b.evaluate("document.body.dataset.error || ''")
        page_requests = list(b.requests)
        # The request log can fail: a request the page does make is recorded.
        b.evaluate("fetch('http://127.0.0.1:9/probe').then(() => 1, () => 0)")
        probe = list(b.requests)
    assert blank["drawn"] < 0.01 and blank["colours"] < 5
    # A rendered scene: a good part of the area drawn, many colours, the terrain's rust among them
    # (measured on this page: 13% drawn, ~880 colours, 6.6% rust; the occluded terrain is partial).
    assert height["drawn"] > 0.08 and height["colours"] > 300 and height["terrain"] > 0.03
    # The uncertainty layer replaces the height colours with the magma map.
    assert unc["magma"] > 0.05 and unc["magma"] > 5 * height["magma"]
    assert dict(visible)["terrain (height)"] is False and dict(visible)["reward uncertainty"]
    assert "task (shared part" in summary
    assert error == "" and b.console_errors == []
    assert [u for u in page_requests if u != url] == []  # no network request, not even a file
    assert any(u.startswith("http://127.0.0.1:9/") for u in probe)
