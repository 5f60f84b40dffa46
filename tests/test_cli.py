"""The ``droid-rl`` command-line tool: recommend end to end, recipe fronts, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from droid_rl.cli import build_parser, main
from droid_rl.explain import FEATURE_GROUPS
from envs.mars import FEATURE_NAMES

# A tiny generated dataset: 4 sols of 2 planners on 64x64-cell terrains at 1 m.
SOLS = ["--n-sols", "4", "--n-planners", "2", "--terrain-cells", "64", "--terrain-cell-size", "1"]
QUICK = ["--quick-sols", "4", "--quick-iterations", "3", "--quick-batch-size", "2"]
FILES = ("topk_start.png", "topk_midpoint.png", "uncertainty.png", "attribution.png",
         "recommendation.json")


def _check_report(out, k: int) -> dict:
    for name in FILES:
        assert (out / name).stat().st_size > 1000, name
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:4] == b"\x89PNG"
    rep = json.loads((out / "recommendation.json").read_text())
    assert [p["name"] for p in rep["path"]] == ["start", "midpoint", "end"]
    assert all(np.isfinite([p["x_m"], p["y_m"], p["height_m"]]).all() for p in rep["path"])
    assert [t["step"] for t in rep["top_k"]] == [0, 1]
    for t, wp in zip(rep["top_k"], rep["path"][1:]):
        assert len(t["waypoints"]) == k
        assert t["waypoints"][0]["action"] == wp["action"] == t["greedy_action"]
        qs = [w["q"] for w in t["waypoints"]]
        assert qs == sorted(qs, reverse=True)
        assert set(t["waypoints"][0]["features"]) == set(FEATURE_NAMES)
    att = rep["attribution"]
    assert set(att["total"]) == set(FEATURE_GROUPS) and len(att["steps"]) == 2
    assert abs(sum(att["total"].values()) - (att["score"] - att["baseline_score"])) < 1e-3
    assert {"log_std_min", "log_std_mean", "log_std_max"} <= set(rep["uncertainty"])
    assert set(rep["files"].values()) == set(FILES) - {"recommendation.json"}
    return rep


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """``recommend`` on a generated sol without a model: trains (3 steps) and saves a quick one."""
    out = tmp_path_factory.mktemp("sol")
    rc = main(["recommend", "--sol", "1", *SOLS, "--planner", "1", "--k", "5", "--out", str(out),
               "--quiet", *QUICK])
    assert rc == 0
    return out


def test_recommend_generated_sol(quick_run):
    rep = _check_report(quick_run, k=5)
    assert rep["planner"] == 1 and rep["part"] == "strategy"
    assert rep["terrain"]["source"]["kind"] == "generated sol"
    assert rep["terrain"]["source"]["sol"] == 1 and rep["terrain"]["shape"] == [64, 64]
    assert rep["model"]["quick_model"] is True and (quick_run / "quick_model.pt").is_file()
    assert np.asarray(rep["expert_path_m"]).shape == (3, 2)


def _real_terrain(path):
    """A 48x48 real-format height map (.npy, metres) with a hole of missing data."""
    y, x = np.mgrid[0:48, 0:48] * 0.5
    h = 0.8 * np.sin(x / 3.0) * np.cos(y / 4.0) + 0.05 * x
    h[30:38, 5:15] = np.nan
    np.save(path, h)
    return path


def test_recommend_real_terrain_file(quick_run, tmp_path):
    dem = _real_terrain(tmp_path / "dem.npy")
    out = tmp_path / "out"
    rc = main(["recommend", "--terrain", str(dem), "--cell-size", "0.5", "--start", "2", "2",
               "--goal", "21", "19", "--planner", "task", "--model",
               str(quick_run / "quick_model.pt"), "--out", str(out), "--quiet"])
    assert rc == 0
    rep = _check_report(out, k=10)
    assert rep["planner"] == "task" and rep["part"] == "task"
    assert rep["terrain"]["source"] == {"kind": "elevation file", "path": str(dem)}
    assert rep["terrain"]["shape"] == [48, 48] and rep["terrain"]["unknown_fraction"] > 0
    assert rep["goal_m"] == [21.0, 19.0] and "expert_path_m" not in rep
    assert rep["path"][0]["x_m"] == 2.0


@pytest.mark.parametrize("argv,needle", [
    (["recommend", "--k", "0"], "--k"),
    (["recommend", "--planner", "fast"], "planner"),
    (["recommend", "--start", "1", "x"], "--start"),
    (["recommend", "--sol", "1", "--terrain", "a.npy"], "exactly one"),
    (["recommend", "--terrain", "/no/such/dem.npy", "--cell-size", "1", "--start", "1", "1",
      "--goal", "5", "5"], "existing height-map file"),
    (["recommend", "--terrain", "DEM", "--start", "1", "1", "--goal", "5", "5"], "cell_size"),
    (["recommend", "--terrain", "DEM", "--cell-size", "0.5"], "--start"),
    (["recommend", "--terrain", "DEM", "--cell-size", "0.5", "--start", "1", "1", "--goal",
      "500", "5", "--model", "MODEL"], "goal"),
    (["recommend", "--terrain", "DEM", "--cell-size", "0.5", "--start", "1", "1", "--goal",
      "5", "5", "--model", "MODEL", "--planner", "7"], "planner"),
    (["recommend", "--terrain", "DEM", "--cell-size", "0.5", "--start", "1", "1", "--goal",
      "5", "5", "--model", "/no/such/model.pt"], "model"),
    (["recommend", "--sol", "99", *SOLS, "--model", "MODEL"], "sol 99"),
    (["frobnicate"], "invalid choice"),
    (["train", "no-such-domain"], "not found"),
    ([], "required"),
])
def test_bad_arguments_exit_2_with_one_line(argv, needle, quick_run, tmp_path, capsys):
    dem = str(_real_terrain(tmp_path / "dem.npy"))
    model = str(quick_run / "quick_model.pt")
    argv = [dem if a == "DEM" else model if a == "MODEL" else a for a in argv]
    assert main(argv + ["--out", str(tmp_path / "o")] if argv[:1] == ["recommend"] else argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    assert needle in err, err


def test_benchmark_runs_the_protocol(capsys):
    """``benchmark`` runs droid_rl.protocol, and a bad flag value is one line and status 2."""
    assert main(["benchmark", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: droid-rl benchmark") and "--mars-cql-iterations" in out
    assert main(["benchmark", "--quick", "--mars-sols", "3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --mars-planners >= 2 and --mars-sols") and err.count("\n") == 1


def test_train_fronts_the_recipe(tmp_path, monkeypatch, capsys):
    """``train NAME ARGS`` imports the module droid_rl.recipes.RECIPES[NAME] names and calls its
    main(ARGS, prog=...)."""
    import droid_rl.recipes

    (tmp_path / "toy_recipe.py").write_text(
        "import json, sys\n"
        "def main(argv=None, prog=None):\n"
        "    print('toy recipe got', json.dumps(argv), prog)\n"
        "    if '--bad' in argv:\n"
        "        from droid_rl.errors import ConfigError\n"
        "        raise ConfigError('--bad: not a toy option')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(droid_rl.recipes.RECIPES, "toy", "toy_recipe")
    assert main(["train", "toy", "--quick", "--out", "x"]) == 0
    assert 'toy recipe got ["--quick", "--out", "x"] droid-rl train toy' in capsys.readouterr().out
    assert main(["train", "toy", "--bad"]) == 2
    assert capsys.readouterr().err.strip() == "error: --bad: not a toy option"


def test_train_cartpole_help_reaches_the_real_recipe(capsys):
    assert main(["train", "cartpole", "--help"]) == 0
    assert "--quick" in capsys.readouterr().out


def test_help_explains_every_option(capsys):
    parser = build_parser()
    sub = parser._subparsers._group_actions[0].choices  # the subcommand parsers
    assert {"recommend", "check-attributions", "train", "benchmark"} <= set(sub)
    for name, p in sub.items():
        for action in p._actions:
            assert action.help, f"{name} {action.option_strings or action.dest} has no help"
    assert main(["recommend", "--help"]) == 0
    text = capsys.readouterr().out
    for opt in ("--sol", "--terrain", "--cell-size", "--start", "--goal", "--planner", "--model",
                "--k", "--out"):
        assert opt in text


def test_console_entry_point_subprocess():
    """The real entry point: a usage error is one line on stderr and status 2, no traceback."""
    r = subprocess.run([sys.executable, "-m", "droid_rl.cli", "recommend", "--k", "-3"],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2
    assert r.stderr.startswith("error: argument --k") and r.stderr.count("\n") == 1
    r = subprocess.run([sys.executable, "-m", "droid_rl.cli", "--help"], capture_output=True,
                       text=True, timeout=60, check=False)
    assert r.returncode == 0 and "recommend" in r.stdout
