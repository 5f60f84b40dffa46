"""recipes/benchmark.py on a tiny configuration: every field of results.json, the report's tables,
the figures, and bitwise reproducibility of results.json for a fixed seed."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from droid_rl.errors import ConfigError
from droid_rl.methods import ABLATIONS, PAPER_METHODS

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "benchmark.py"

# both domains, one seed, few episodes / sols, 2-3 iterations: seconds per run
TINY = ["--seeds", "0", "--no-progress",
        "--cartpole-train", "8", "--cartpole-heldout", "8", "--cartpole-max-steps", "30",
        "--cartpole-iterations", "3", "--cartpole-cql-iterations", "2",
        "--mars-sols", "10", "--mars-planners", "2", "--mars-iterations", "3", "--mars-batch-size", "4",
        "--mars-cql-iterations", "2", "--mars-cql-batch-size", "4", "--permutations", "149"]


def load_benchmark():
    spec = importlib.util.spec_from_file_location("recipe_benchmark", RECIPE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def benchmark():
    return load_benchmark()


@pytest.fixture(scope="module")
def tiny_run(benchmark, tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    benchmark.main(["--out", str(out), *TINY])
    return out


def test_results_have_every_field(benchmark, tiny_run):
    results = json.loads((tiny_run / "results.json").read_text())
    records = results["records"]
    keys = {"domain", "seed", "experiment", "method", "demonstration", "demonstrator", "metric", "value"}
    assert all(set(r) == keys for r in records)
    # the demonstrations of each domain: CartPole episodes 0..7 train, 8..15 held out; Mars sols from the split
    demos = {}
    for r in records:
        demos.setdefault((r["domain"], r["experiment"]), set()).add(r["demonstration"])
    assert demos[("cartpole", benchmark.EXP1)] == set(range(8))
    assert demos[("cartpole", benchmark.EXP2)] == demos[("cartpole", benchmark.EXP3)] == set(range(8, 16))
    assert demos[("mars", benchmark.EXP2)] == demos[("mars", benchmark.EXP3)]
    assert len(demos[("mars", benchmark.EXP1)]) + len(demos[("mars", benchmark.EXP2)]) == 10
    assert not demos[("mars", benchmark.EXP1)] & demos[("mars", benchmark.EXP2)]

    index = {(r["domain"], r["seed"], r["experiment"], r["method"], r["demonstration"], r["metric"]): r["value"]
             for r in records}
    assert len(index) == len(records)  # no duplicates
    for domain in ("cartpole", "mars"):
        metrics = (*benchmark.METRICS[domain], *benchmark.EXTRA[domain])
        imitation = [*PAPER_METHODS, *ABLATIONS] if domain == "mars" else list(PAPER_METHODS)
        for experiment, methods in ((benchmark.EXP1, imitation), (benchmark.EXP2, imitation),
                                    (benchmark.EXP3, [*PAPER_METHODS, benchmark.TRUE_REWARD])):
            for method in methods:
                for demo in demos[(domain, experiment)]:
                    for metric in metrics:
                        assert (domain, 0, experiment, method, demo, metric) in index, \
                            (domain, experiment, method, demo, metric)
            # nothing beyond the protocol: ablations only in experiments 1-2 of Mars
            assert {r["method"] for r in records if r["domain"] == domain and r["experiment"] == experiment} \
                == set(methods)
    # log-likelihoods are log-probabilities; distances are distances
    for (domain, _, _, _, _, metric), value in index.items():
        if metric == "log_likelihood":
            assert value <= 0
        if metric in ("frechet", "hausdorff", "midpoint_distance", "final_distance"):
            assert value >= 0

    recovery = results["reward_recovery"]
    for domain, n_demo in (("cartpole", 4), ("mars", 2)):
        for method in ([*PAPER_METHODS, *ABLATIONS] if domain == "mars" else PAPER_METHODS):
            mine = {r["demonstrator"] for r in recovery if r["domain"] == domain and r["method"] == method}
            assert set(range(n_demo)) <= mine
    assert {"task"} <= {r["demonstrator"] for r in recovery if r["method"] == "droid"}
    for domain, n_demo in (("cartpole", 4), ("mars", 2)):
        het = results["heterogeneity"][domain]
        assert len(het["labels"]) == n_demo and len(het["p_adjusted"]) == n_demo


def test_report_and_figures(tiny_run):
    report = (tiny_run / "report.md").read_text()
    for text in ("## Summary", "**CartPole: DROID vs baselines", "**Mars Path Planning: DROID vs baselines",
                 "DROID vs ablations", "Diverse Demonstration Modelling (n = 8)", "Policy Transferability (n = 8)",
                 "| DROID vs AVRIL Batch |", "| DROID vs Ablation 6 |", "| Friedman |",
                 "### Assumption checks (CartPole", "### Heterogeneity (Mars Path Planning)",
                 "### Reward recovery (CartPole)", "Ablation means", "DROID wins"):
        assert text in report, text
    assert "\\begin{tabular}" in (tiny_run / "tables.tex").read_text()
    for name in ("cartpole_methods", "cartpole_heterogeneity", "mars_methods", "mars_ablations",
                 "mars_heterogeneity", "mars_sol"):
        png = tiny_run / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5_000, name


def test_same_seed_gives_identical_results(benchmark, tiny_run, tmp_path):
    benchmark.main(["--out", str(tmp_path), *TINY])
    assert (tmp_path / "results.json").read_bytes() == (tiny_run / "results.json").read_bytes()


@pytest.mark.parametrize("argv", [["--mars-sols", "3"], ["--cartpole-iterations", "0"], ["--seeds", "1", "1"],
                                  ["--cartpole-train", "4"], ["--lr", "0"], ["--lr", "inf"], ["--cql-lr=-1e-4"]])
def test_flags_are_checked(benchmark, argv):
    with pytest.raises(ConfigError):
        benchmark.parse_args(argv)


def test_lr_reaches_every_method_and_cql(benchmark, monkeypatch):
    """--lr is the learning rate of every method alike, --cql-lr that of the downstream CQL."""
    seen = {"methods": set(), "cql": set()}
    real_offline, real_cql = benchmark.train_offline, benchmark.train_cql

    def spy_offline(*a, lr, **k):
        seen["methods"].add(lr)
        return real_offline(*a, lr=lr, **k)

    def spy_cql(*a, lr, **k):
        seen["cql"].add(lr)
        return real_cql(*a, lr=lr, **k)

    monkeypatch.setattr(benchmark, "train_offline", spy_offline)
    monkeypatch.setattr(benchmark, "train_cql", spy_cql)
    args = benchmark.parse_args([*TINY, "--lr", "3e-3", "--cql-lr", "2e-4"])
    benchmark.run_unit("cartpole", 0, args)
    assert seen == {"methods": {3e-3}, "cql": {2e-4}}


def test_cartpole_ablations_flag(benchmark, tmp_path):
    """--cartpole-ablations adds Ablations 1-6 to CartPole's experiments 1-2 and its ablation table."""
    results = benchmark.main(["--out", str(tmp_path), "--domains", "cartpole", "--cartpole-ablations", *TINY])
    methods = {(r["experiment"], r["method"]) for r in results["records"] if r["domain"] == "cartpole"}
    for a in ABLATIONS:
        assert ("diverse_demonstration_modelling", a) in methods and ("policy_transferability", a) in methods
        assert ("reward_generalisability", a) not in methods
    assert "CartPole: DROID vs ablations" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "figures" / "cartpole_ablations.png").exists()
