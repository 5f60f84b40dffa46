"""The recipes and the studies end to end on tiny configurations, and every method preset on
Mars-shaped input."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from droid_rl.errors import ConfigError
from droid_rl.methods import METHODS, build_loss
from droid_rl.training import total_loss

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ("enhancement1", "enhancement2", "cql_reward_scale", "reward_shaping")


def load_recipe(name: str):
    """recipes/NAME.py, or studies/NAME.py for an investigation, loaded by path (neither folder is
    a package)."""
    folder = ROOT / ("studies" if name in STUDIES else "recipes")
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_cartpole_recipe_end_to_end(tmp_path):
    recipe = load_recipe("cartpole")
    results = recipe.main(["--out", str(tmp_path), "--max-steps", "20", "--iterations", "5",
                           "--cql-iterations", "2", "--methods", "avril_batch", "droid",
                           "--logger", "none", "--no-progress"])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert set(saved["methods"]) == {"avril_batch", "droid"} == set(results["methods"])
    for res in saved["methods"].values():
        for split, n_episodes in (("train", 40), ("heldout", 20)):
            assert len(res[split]["episodes"]) == n_episodes
            assert -1e9 < res[split]["summary"]["log_likelihood"] < 0
        assert set(res["downstream"]) == {"0", "1", "2", "3"}
    assert set(saved["downstream_true_reward"]) == {"0", "1", "2", "3"}
    report = (tmp_path / "report.md").read_text()
    assert "| droid |" in report and "Downstream CQL" in report
    assert (tmp_path / "droid.pt").is_file()


@pytest.mark.slow
def test_mars_recipe_end_to_end(tmp_path):
    recipe = load_recipe("mars")
    recipe.main(["--out", str(tmp_path), "--sols", "16", "--iterations", "2", "--batch-size", "2",
                 "--methods", "avril_single", "droid", "--logger", "none", "--no-progress"])
    saved = json.loads((tmp_path / "results.json").read_text())
    n_held = len(saved["methods"]["droid"]["heldout"]["sols"])
    assert n_held >= 8  # at least one held-out sol per planner
    for res in saved["methods"].values():
        for row in res["heldout"]["sols"]:
            assert len(row["path"]) == 3 and row["midpoint_distance"] >= 0 and row["final_distance"] >= 0
    assert (tmp_path / "heldout_sol.png").stat().st_size > 10_000
    assert (tmp_path / "data" / "train" / "droid_rl.json").is_file()


@pytest.mark.parametrize("argv", [["--methods", "dorid"], ["--sols", "3"], ["--iterations", "0"]])
def test_mars_recipe_flags_are_checked(argv):
    with pytest.raises(ConfigError):
        load_recipe("mars").parse_args(argv)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_runs_on_mars_shaped_input(name):
    torch.manual_seed(0)
    b, a, f = 3, 4096, 13
    loss = build_loss(name, n_demonstrators=8, obs_dim=9, n_actions=a, feature_dim=f)

    def state():
        return {"observation": torch.randn(b, 9), "action_features": torch.randn(b, a, f),
                "action": torch.randint(0, a, (b,))}

    td = TensorDict({**state(), "demonstrator": torch.tensor([0, 3, 7]),
                     "next": {**state(), "terminated": torch.tensor([[False], [True], [True]])}}, [b])
    out = loss(td)
    total = total_loss(out)
    total.backward()
    assert torch.isfinite(total)
    grads = [p.grad for p in loss.parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_enhancement2_recipe_sets_each_part_as_labelled(tmp_path):
    recipe = load_recipe("enhancement2")
    rows = recipe.main(["--seeds", "0", "--iterations", "3", "--train", "8", "--heldout", "8",
                        "--max-steps", "20", "--out", str(tmp_path)])
    assert [r["variant"] for r in rows] == list(recipe.VARIANTS)
    settings = {r["variant"]: (r["gamma"], r["next_action"]) for r in rows}
    assert settings["AVRIL Single"] == (1.0, "demonstrated")
    assert settings["DROID (gamma 0.99, expected next value)"] == (0.99, "expected")
    assert settings["DROID, gamma 0.99, demonstrated next action"] == (0.99, "demonstrated")
    assert settings["DROID, gamma 1, expected next value"] == (1.0, "expected")
    assert settings["DROID, gamma 1, demonstrated next action"] == (1.0, "demonstrated")
    for r in rows:
        assert -10 < r["train_log_likelihood"] < 0 and 0 < r["heldout_true_return"] <= 20
    saved = json.loads((tmp_path / "enhancement2.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(rows))


@pytest.mark.slow
def test_enhancement1_recipe_compares_sum_and_mean(tmp_path):
    recipe = load_recipe("enhancement1")
    rows = recipe.main(["--sols", "8", "--planners", "2", "--iterations", "2", "--batch-size", "4",
                        "--out", str(tmp_path)])
    assert [r["kl_action_reduction"] for r in rows] == ["sum", "mean"]
    for r in rows:
        assert -1 <= r["reward_r_mean"] <= 1 and r["log_likelihood"] < 0 and r["final_distance"] >= 0
    assert rows[0] != rows[1]  # the two differ only in the KL's reduction, which changes training
    assert json.loads((tmp_path / "enhancement1.json").read_text())["rows"] == rows


@pytest.mark.slow
def test_reward_shaping_recipe_end_to_end(tmp_path):
    recipe = load_recipe("reward_shaping")
    rows = recipe.main(["--sols", "10", "--planners", "2", "--iterations", "2", "--midpoints", "3",
                        "--methods", "avril_single", "droid", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "reward_shaping.json").read_text())
    assert [r["method"] for r in rows] == [r["method"] for r in saved["rows"]] == ["avril_single", "droid"]
    for row in saved["rows"]:
        assert set(row["per_planner"]) == {"0", "1"}
        for v in row["per_planner"].values():
            assert -1.0 <= v["step_r"] <= 1.0 and -1.0 <= v["return_r"] <= 1.0
            assert 0.0 <= v["demo_rank"] <= 1.0 and 0.0 <= v["q_demo_rank"] <= 1.0 and v["true_demo_rank"] > 0.5
            assert -1.0 <= v["q_return_r"] <= 1.0


def test_cql_reward_scale_recipe_on_cartpole(tmp_path):
    recipe = load_recipe("cql_reward_scale")
    rows = recipe.main(["--domain", "cartpole", "--episodes", "8", "8", "--max-steps", "20", "--iterations", "2",
                        "--cql-weights", "1", "0", "--no-raw", "--out", str(tmp_path)])
    assert [(r["cql_weight"], r["variant"]) for r in rows] == [
        (w, v) for w in (1.0, 0.0) for v in ("true / max", "true x 0.01 / max", "-true / max")]
    for r in rows:
        assert 1 <= r["length"] <= 20 and r["reward_range"][1] <= 1.0 + 1e-6 and r["reward_range"][0] >= -1.0 - 1e-6
    picked = recipe.main(["--domain", "cartpole", "--episodes", "8", "8", "--max-steps", "20", "--iterations", "2",
                          "--variants", "negated", "true", "--out", str(tmp_path / "picked")])
    assert [r["variant"] for r in picked] == ["true", "-true", "true / max", "-true / max"]  # VARIANTS' order


def test_cql_reward_scale_lr_reaches_the_cql(tmp_path, monkeypatch):
    recipe = load_recipe("cql_reward_scale")
    seen, real = [], recipe.train_cql
    monkeypatch.setattr(recipe, "train_cql", lambda *a, **kw: seen.append(kw["lr"]) or real(*a, **kw))
    small = ["--domain", "cartpole", "--episodes", "8", "8", "--max-steps", "20", "--iterations", "2",
             "--variants", "true", "--no-raw"]
    recipe.main([*small, "--lr", "1e-3", "--out", str(tmp_path)])
    recipe.main([*small, "--out", str(tmp_path / "default")])
    assert seen == [1e-3, 1e-4]
    assert json.loads((tmp_path / "cql_reward_scale.json").read_text())["config"]["lr"] == 1e-3
    for bad in ("0", "-1e-3", "nan"):
        with pytest.raises(SystemExit):
            recipe.main([*small, "--lr", bad, "--out", str(tmp_path / "bad")])


@pytest.mark.slow
def test_cql_reward_scale_recipe(tmp_path):
    """studies/cql_reward_scale.py: every variant scored, and dividing by the largest magnitude removes a
    positive scale exactly where it should (the relabelled rewards of true and true x 0.01 then agree)."""
    from droid_rl.data import make_demonstrations, relabel_rewards, scale_rewards
    from envs.mars import generate_demonstrations, generate_sols
    from envs.mars.grid import N_ACTIONS
    from envs.mars.planners import true_reward

    recipe = load_recipe("cql_reward_scale")
    rows = recipe.main(["--sols", "10", "--planners", "2", "--iterations", "2", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "cql_reward_scale.json").read_text())
    expected = ["true", "true x 0.01", "-true", "zero", "true / max", "true x 0.01 / max", "-true / max"]
    assert all(r["cql_weight"] == 1.0 for r in rows)
    assert [r["variant"] for r in rows] == [r["variant"] for r in saved["rows"]] == expected
    for r in saved["rows"]:
        assert r["final_distance"] >= 0 and r["midpoint_distance"] >= 0 and -9.0 < r["log_likelihood"] <= 0
    by = {r["variant"]: r for r in saved["rows"]}
    assert by["zero"]["reward_range"] == [0.0, 0.0] and by["-true"]["reward_range"][0] >= 0.0

    train = make_demonstrations(generate_demonstrations(generate_sols(10, 2, 0))["train"], n_actions=N_ACTIONS,
                                n_demonstrators=2)
    def scaled(k):
        return scale_rewards(relabel_rewards(train, lambda o, w, f: k * true_reward(f, o, 0)))["next", "reward"]
    one, small = scaled(1.0), scaled(0.01)
    assert torch.allclose(one, small, rtol=1e-5, atol=1e-6) and float(one.abs().max()) == pytest.approx(1.0)
    assert not torch.allclose(relabel_rewards(train, lambda o, w, f: 0.01 * true_reward(f, o, 0))["next", "reward"], one)


@pytest.mark.slow
def test_cql_reward_scale_scores_mars_paths_of_the_planner_whose_reward_it_learnt(tmp_path, monkeypatch):
    """The final distance is averaged over every held-out sol (the goal is no planner's); the midpoint
    distance and the log-likelihood only over planner --planner's sols, whose paths that reward made."""
    recipe = load_recipe("cql_reward_scale")
    fake = [{"sol": i, "planner": i % 2, "final_distance": float(i), "midpoint_distance": 10.0 * (i % 2 + 1),
             "log_likelihood": -1.0 - (i % 2)} for i in range(6)]
    monkeypatch.setattr(recipe.mars_eval, "sol_metrics", lambda *a, **kw: fake)
    for planner in (0, 1):
        rows = recipe.main(["--sols", "10", "--planners", "2", "--planner", str(planner), "--iterations", "1",
                            "--variants", "true", "--no-raw", "--out", str(tmp_path / str(planner))])
        assert rows[0]["final_distance"] == pytest.approx(2.5)  # mean of 0..5
        assert rows[0]["midpoint_distance"] == 10.0 * (planner + 1)
        assert rows[0]["log_likelihood"] == -1.0 - planner
