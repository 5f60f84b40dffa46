"""The benchmark (droid_rl.protocol, run by recipes/benchmark.py and ``droid-rl benchmark``) on a
tiny configuration: every field of results.json, the report's tables, the figures, bitwise
reproducibility of results.json for a fixed seed, and the job cache."""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest

from droid_rl import protocol
from droid_rl.errors import ConfigError
from droid_rl.methods import ABLATIONS, PAPER_METHODS
from droid_rl.protocol import backends, experiments, jobs
from droid_rl.protocol.cache import JobSpec, library_versions
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain

ROOT = Path(__file__).resolve().parents[1]

# every domain, one seed, few episodes / sols, 2-3 iterations: seconds per run; the paper's
# protocol without the anchors (tests/test_anchors.py and the anchors tests below add them), with
# the Q-implied reward row, without the shaping-invariant recovery (its EPIC distances cost about a
# minute a CartPole unit; tests/test_reward_recovery.py runs it) and Experiment 4
# (tests/test_experiment4.py)
TINY = ["--seeds", "0", "--no-progress",
        "--cartpole-train", "8", "--cartpole-heldout", "8", "--cartpole-max-steps", "30",
        "--cartpole-iterations", "3", "--cartpole-cql-iterations", "2",
        "--mars-sols", "10", "--mars-planners", "2", "--mars-iterations", "3", "--mars-batch-size", "4",
        "--mars-cql-iterations", "2", "--mars-cql-batch-size", "4",
        "--lunarlander-train", "8", "--lunarlander-heldout", "8", "--lunarlander-max-steps", "60",
        "--lunarlander-iterations", "3", "--lunarlander-cql-iterations", "2",
        "--lunarlander-cql-coverage-episodes", "4", "--permutations", "149",
        "--no-anchors", "--no-shaping-recovery", "--no-exp4"]


#: the domains of a sweep without --domains (TINY's)
DOMAINS = ("cartpole", "mars", "lunarlander")


def load_benchmark() -> types.SimpleNamespace:
    """The package's pieces the tests use, under one name."""
    return types.SimpleNamespace(
        main=protocol.main, parse_args=protocol.parse_args, CacheWarning=protocol.cache.CacheWarning,
        load_unit=protocol.cache.load_unit, **{k: getattr(experiments, k) for k in experiments.__all__})


@pytest.fixture(scope="module")
def benchmark():
    return load_benchmark()


def unit_of(config, domain: str, seed: int) -> jobs.Unit:
    """The unit ``(domain, seed)`` of a sweep with ``config``'s settings."""
    (unit,) = jobs.build_graph(config.replace(domains=(domain,), seeds=(seed,)))
    return unit


def unit_path(domain: str, seed: int, config):
    return unit_of(config, domain, seed).path(config)


@pytest.fixture(scope="module")
def tiny_run(benchmark, tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    benchmark.main(["--out", str(out), *TINY])
    return out


@pytest.mark.slow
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
    for domain in DOMAINS:
        metrics = (*get_domain(domain).metrics, *get_domain(domain).extra_metrics)
        imitation = [*PAPER_METHODS, *ABLATIONS] if domain == "mars" else list(PAPER_METHODS)
        imitation += benchmark.REFERENCE_ROWS
        downstream = [*PAPER_METHODS, benchmark.TRUE_REWARD, benchmark.NEGATED_REWARD, *benchmark.REFERENCE_ROWS]
        for experiment, methods in ((benchmark.EXP1, imitation), (benchmark.EXP2, imitation),
                                    (benchmark.EXP3, downstream)):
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


@pytest.mark.slow
def test_every_method_reports_its_reward_posterior(tiny_run):
    """The posterior diagnostic of every (domain, seed, method): the final training step's mean
    log-std at the demonstrated pairs (inside the head's bounds) and the share of them at the
    bound, in results.json and in one table per domain of the report."""
    results = json.loads((tiny_run / "results.json").read_text())
    rows = results["posterior_diagnostic"]
    want = ({(d, m) for d in DOMAINS for m in PAPER_METHODS}
            | {("mars", m) for m in ABLATIONS})
    assert {(r["domain"], r["method"]) for r in rows} == want and len(rows) == len(want)
    for r in rows:
        assert -5 <= r["reward_log_std"] <= 5 and 0 <= r["reward_log_std_at_bound"] <= 1, r
        assert r["step"] == 2 and r["seed"] == 0  # the last of the tiny run's 3 iterations
    report = (tiny_run / "report.md").read_text()
    for label in (get_domain(d).label for d in DOMAINS):
        head = f"### Reward posterior at the demonstrated pairs ({label})"
        assert head in report
        table = report[report.index(head):].split("\n\n")[2].splitlines()
        assert table[0] == "| Method | mean log-std | share at the bound |"
        domain = next(d for d in DOMAINS if get_domain(d).label == label)
        droid = next(r for r in rows if r["method"] == "droid" and r["domain"] == domain)
        cells = f"{droid['reward_log_std']:.2f} | {droid['reward_log_std_at_bound']:.2f}"
        assert f"| DROID | {cells} |" in table


@pytest.mark.slow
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


@pytest.mark.slow
def test_results_at_a_glance_add_up_to_the_summary(tiny_run):
    """The report's glance table (the README's results table) counts every comparison of the
    summary, per domain and experiment, and states the ceiling / floor separation."""
    import re

    report = (tiny_run / "report.md").read_text()
    results = json.loads((tiny_run / "results.json").read_text())
    assert report.index("## Experiment 3's validity check") < report.index("## Results at a glance")
    glance = report[report.index("## Results at a glance"):report.index("## Summary")]
    rows = [r.split("|")[1:-1] for r in glance.splitlines() if r.startswith("| ") and "Domain" not in r]
    assert len(rows) == 3 * len(DOMAINS)  # a row per domain and experiment
    for label, domain in ((get_domain(d).label, d) for d in DOMAINS):
        mine = [r for r in rows if r[0].strip() == label]
        valid = all(c["valid"] for c in results["experiment3_validity"][domain].values())
        counted = [r for r in mine if r[2].strip() != "invalid"]
        assert len(counted) == (3 if valid else 2)
        totals = [sum(int(r[k]) for r in counted) for k in (2, 3, 4)]
        summary = re.search(rf"\*\*{label}\.\*\*.*?DROID wins (\d+), ties (\d+) and loses (\d+)",
                            report, re.DOTALL)
        assert totals == [int(g) for g in summary.groups()]
        for r, experiment in zip(mine, results["experiments"], strict=True):
            room = results["headroom"][domain][experiment]
            n_sep = sum(h["separates"] for h in room.values())
            assert r[5].strip() == f"{n_sep} of {len(room)} metrics"


@pytest.mark.slow
def test_same_seed_gives_identical_results(benchmark, tiny_run, tmp_path):
    benchmark.main(["--out", str(tmp_path), *TINY])
    assert (tmp_path / "results.json").read_bytes() == (tiny_run / "results.json").read_bytes()


@pytest.mark.parametrize("argv", [["--mars-sols", "3"], ["--cartpole-iterations", "0"], ["--seeds", "1", "1"],
                                  ["--cartpole-train", "4"], ["--lr", "0"], ["--lr", "inf"], ["--cql-lr=-1e-4"]])
def test_flags_are_checked(benchmark, argv):
    with pytest.raises(ConfigError):
        benchmark.parse_args(argv)


def spy_cql_runs(monkeypatch, record) -> None:
    """Call ``record(relabelled data, settings)`` for every downstream CQL run, whether it trains
    alone (``train_cql``) or stacked with others of its unit (``train_cql_stacked``)."""
    real_cql, real_stacked = jobs.train_cql, jobs.train_cql_stacked

    def alone(data, *a, **k):
        record(data, k)
        return real_cql(data, *a, **k)

    def stacked(runs, *a, **k):
        for data in runs:
            record(data, k)
        return real_stacked(runs, *a, **k)

    monkeypatch.setattr(jobs, "train_cql", alone)
    monkeypatch.setattr(jobs, "train_cql_stacked", stacked)


def test_lr_reaches_every_method_and_cql(benchmark, monkeypatch):
    """--lr is the learning rate of every method alike, --cql-lr that of the downstream CQL."""
    seen = {"methods": set(), "cql": set()}
    real_offline = jobs.train_offline

    def spy_offline(*a, training, **k):
        seen["methods"].add(training.lr)
        return real_offline(*a, training=training, **k)

    monkeypatch.setattr(jobs, "train_offline", spy_offline)
    spy_cql_runs(monkeypatch, lambda data, k: seen["cql"].add(k["lr"]))
    args = benchmark.parse_args([*TINY, "--lr", "3e-3", "--cql-lr", "2e-4"])
    backends.run_unit(unit_of(args, "cartpole", 0), args)
    assert seen == {"methods": {3e-3}, "cql": {2e-4}}


@pytest.mark.parametrize("extra, weight, scaled", [([], ProtocolConfig.paper().settings("cartpole").cql_weight, False),
                                                   (["--cql-weight", "0.3", "--cql-reward-scale", "max"], 0.3, True)])
@pytest.mark.slow
def test_cql_weight_and_reward_scale_reach_every_cql_run(benchmark, monkeypatch, extra, weight, scaled):
    """--cql-weight and --cql-reward-scale apply to every downstream CQL run alike (learned rewards
    and the true-reward row); with 'max' every relabelled reward lies in [-1, 1] and reaches 1."""
    seen = []
    spy_cql_runs(monkeypatch, lambda data, k: seen.append((k["cql_weight"], float(data["next", "reward"].abs().max()))))
    args = benchmark.parse_args([*TINY, *extra])
    backends.run_unit(unit_of(args, "cartpole", 0), args)
    assert len(seen) == 28 and {w for w, _ in seen} == {weight}  # 24, and the Q-implied row's 4
    peaks = [p for _, p in seen]
    if scaled:
        assert all(p == pytest.approx(1.0) for p in peaks)
    else:
        assert any(abs(p - 1.0) > 1e-3 for p in peaks)


@pytest.mark.slow
def test_per_domain_cql_flags_override_the_shared_ones(benchmark, monkeypatch):
    """--<domain>-cql-* set one domain's downstream CQL and win over the shared --cql-* flags;
    each domain's CQL runs get their own settings (their calibrations differ)."""
    args = benchmark.parse_args([*TINY, "--cql-weight", "0.3", "--mars-cql-weight", "0.7",
                                 "--cartpole-cql-lr", "5e-4", "--mars-cql-reward-scale", "max"])
    assert args.cql_settings("cartpole") == (5e-4, 0.3, "none")
    assert args.cql_settings("mars") == (1e-3, 0.7, "max")  # Mars's calibrated lr
    seen = set()
    spy_cql_runs(monkeypatch, lambda data, k: seen.add((k["lr"], k["cql_weight"])))
    backends.run_unit(unit_of(args, "cartpole", 0), args)
    assert seen == {(5e-4, 0.3)}
    with pytest.raises(ConfigError, match="--mars-cql-weight"):
        benchmark.parse_args([*TINY, "--mars-cql-weight=-1"])
    with pytest.raises(ConfigError, match="--cql-lr"):
        benchmark.parse_args([*TINY, "--cql-lr", "0"])


@pytest.mark.slow
def test_cartpole_ablations_flag(benchmark, tmp_path):
    """--cartpole-ablations adds Ablations 1-6 to CartPole's experiments 1-2 and its ablation table."""
    results = benchmark.main(["--out", str(tmp_path), "--domains", "cartpole", "--cartpole-ablations", *TINY])
    methods = {(r["experiment"], r["method"]) for r in results["records"] if r["domain"] == "cartpole"}
    for a in ABLATIONS:
        assert ("diverse_demonstration_modelling", a) in methods and ("policy_transferability", a) in methods
        assert ("reward_generalisability", a) not in methods
    assert "CartPole: DROID vs ablations" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "figures" / "cartpole_ablations.png").exists()


# ------------------------------------------------------------------------------------------ --cache


def count_training(benchmark, monkeypatch) -> dict:
    """Spy on the training functions: how many methods and CQL runs actually train."""
    calls = {"methods": 0, "cql": 0}
    real_offline = jobs.train_offline

    def spy_offline(*a, **k):
        calls["methods"] += 1
        return real_offline(*a, **k)

    def count_cql(data, k):
        calls["cql"] += 1

    monkeypatch.setattr(jobs, "train_offline", spy_offline)
    spy_cql_runs(monkeypatch, count_cql)
    return calls


@pytest.mark.slow
def test_cache_resumes_with_identical_results(benchmark, tiny_run, tmp_path, monkeypatch):
    """A sweep with --cache writes the same results.json as one without; a rerun reads every job
    back without training, and one stopped part-way (entries missing) redoes only the missing jobs."""
    cache = tmp_path / "cache"
    calls = count_training(benchmark, monkeypatch)
    benchmark.main(["--out", str(tmp_path / "a"), "--cache", str(cache), *TINY])
    expected = (tiny_run / "results.json").read_bytes()
    assert (tmp_path / "a" / "results.json").read_bytes() == expected
    # CartPole and Lunar Lander, each: 4 methods + 7 x 4 CQL (4 methods, the true reward, its
    # negation and DROID's Q-implied reward) + 2 reference rows; Mars (2 planners): 10 methods +
    # 7 x 2 CQL + 2 reference rows
    assert calls == {"methods": 18, "cql": 70}
    entries = sorted(cache.rglob("*.pt"))
    assert len(entries) == 94
    assert len([p for p in entries if p.name.startswith("reference-")]) == 6

    calls.update(methods=0, cql=0)
    benchmark.main(["--out", str(tmp_path / "b"), "--cache", str(cache), *TINY])
    assert calls == {"methods": 0, "cql": 0}
    assert (tmp_path / "b" / "results.json").read_bytes() == expected
    timings = json.loads((tmp_path / "b" / "timings.json").read_text())
    assert timings["jobs from the cache"] == 94
    report = (tmp_path / "b" / "report.md").read_text()
    assert "94 jobs were read from the cache" in report
    # the jobs' stored times (from the first run) are stated apart from this run's wall time
    wall = f"This run: {timings['total']:.0f} s wall time (sweep (local) {timings['sweep (local)']:.0f} s, "
    jobs = ("Job time: " + ", ".join(f"{d} {timings[d]:.0f} s" for d in DOMAINS) + ".")
    assert wall in report and jobs in report

    # as if stopped part-way: DROID's Mars model and two of the CQL runs never finished, so no unit
    # finished either (a unit's file is written once its every job is done)
    gone = [p for p in entries if p.parent.parent.name == "mars" and p.name.startswith("method-droid-")]
    gone += [p for p in entries if p.name.startswith("cql-msrd-")][:2]
    assert len(gone) == 3 and len(list(cache.rglob("unit-*.json.gz"))) == len(DOMAINS)
    for p in [*gone, *cache.rglob("unit-*.json.gz")]:
        p.unlink()
    calls.update(methods=0, cql=0)
    benchmark.main(["--out", str(tmp_path / "c"), "--cache", str(cache), *TINY])
    assert calls == {"methods": 1, "cql": 2}
    assert (tmp_path / "c" / "results.json").read_bytes() == expected


@pytest.mark.slow
def test_no_cql_skips_experiment3_and_reuses_the_cached_methods(benchmark, tmp_path, monkeypatch):
    """--no-cql runs experiments 1-2 only; its method jobs have the keys of a full sweep's, so a
    full sweep's cached methods are read back, and its records are that sweep's minus experiment 3."""
    cache = tmp_path / "cache"
    base = ["--domains", "mars", "--cache", str(cache), *TINY]
    full = benchmark.main(["--out", str(tmp_path / "full"), *base])
    calls = count_training(benchmark, monkeypatch)
    skipped = benchmark.main(["--out", str(tmp_path / "skip"), "--no-cql", *base])
    assert calls == {"methods": 0, "cql": 0}
    assert {r["experiment"] for r in full["records"]} == set(benchmark.EXPERIMENTS)
    assert skipped["records"] == [r for r in full["records"] if r["experiment"] != benchmark.EXP3]
    assert skipped["reward_recovery"] == full["reward_recovery"]
    assert list(skipped["experiments"]) == [benchmark.EXP1, benchmark.EXP2]
    assert skipped["config"]["no_cql"] is True and "no_cql" not in full["config"]
    report = (tmp_path / "skip" / "report.md").read_text()
    mode = next(line for line in report.splitlines() if line.startswith("Mode:"))
    assert "Experiment 3 was not run (--no-cql)" in report and "no_cql" in mode.split(";")[0]
    full_report = (tmp_path / "full" / "report.md").read_text()
    assert "Experiment 3 scores" not in report and "Experiment 3 scores" in full_report
    assert "Reward Generalisability" not in report and "Reward Generalisability" in full_report
    assert "Ablation means" in report  # the ablation tables (experiments 1-2) are still there


@pytest.mark.slow
def test_cache_damaged_entry_runs_again(benchmark, tiny_run, tmp_path, monkeypatch):
    """A flipped byte in a cache entry is noticed (checksum), warned about, and the job reruns and
    replaces the entry: never a result read from a damaged file."""
    cache = tmp_path / "cache"
    argv = ["--domains", "cartpole", "--cache", str(cache), *TINY]
    benchmark.main(["--out", str(tmp_path / "a"), *argv])
    victim = next(cache.rglob("method-droid-*.pt"))
    raw = bytearray(victim.read_bytes())
    raw[-100] ^= 0xFF
    victim.write_bytes(bytes(raw))
    next(cache.rglob("unit-*.json.gz")).unlink()  # else the finished unit stands in for its jobs
    calls = count_training(benchmark, monkeypatch)
    with pytest.warns(benchmark.CacheWarning, match="damaged"):
        benchmark.main(["--out", str(tmp_path / "b"), *argv])
    assert calls == {"methods": 1, "cql": 0}
    assert (tmp_path / "b" / "results.json").read_bytes() == (tmp_path / "a" / "results.json").read_bytes()
    assert protocol.cache.load_job(victim) is not None  # rewritten whole


@pytest.mark.slow
def test_units_run_apart_pool_into_the_report_of_one_run(benchmark, tmp_path, monkeypatch):
    """Seeds run in separate sweeps, their unit files alone (no job files) copied into one folder,
    give a two-seed sweep that trains nothing and writes exactly the results of one run of both."""
    base = ["--domains", "mars", *TINY]
    benchmark.main(["--out", str(tmp_path / "ref"), *base, "--seeds", "0", "1"])
    pooled = tmp_path / "pooled"
    for seed in ("0", "1"):
        cache = tmp_path / f"cache{seed}"
        benchmark.main(["--out", str(tmp_path / f"seed{seed}"), "--cache", str(cache), *base, "--seeds", seed])
        (unit,) = cache.rglob("unit-*.json.gz")
        target = pooled / unit.relative_to(cache)
        target.parent.mkdir(parents=True)
        target.write_bytes(unit.read_bytes())
    calls = count_training(benchmark, monkeypatch)
    benchmark.main(["--out", str(tmp_path / "both"), "--cache", str(pooled), *base, "--seeds", "0", "1"])
    assert calls == {"methods": 0, "cql": 0} and not list(pooled.rglob("*.pt"))
    assert (tmp_path / "both" / "results.json").read_bytes() == (tmp_path / "ref" / "results.json").read_bytes()
    def tables(run):  # the report from its summary on (the lines above give run times)
        text = (tmp_path / run / "report.md").read_text()
        return text[text.index("## Summary"):]
    assert tables("both") == tables("ref")
    assert (tmp_path / "both" / "figures" / "mars_sol.png").stat().st_size > 5_000
    assert "jobs were read from the cache" in (tmp_path / "both" / "report.md").read_text()


@pytest.mark.slow
def test_cache_damaged_unit_file_runs_the_unit_again(benchmark, tmp_path, monkeypatch):
    """A truncated unit file is warned about and its unit is rebuilt from the job files (no
    training), with identical results, and the file is written whole again."""
    cache = tmp_path / "cache"
    argv = ["--domains", "cartpole", "--cache", str(cache), *TINY]
    benchmark.main(["--out", str(tmp_path / "a"), *argv])
    (unit,) = cache.rglob("unit-*.json.gz")
    whole = unit.read_bytes()
    unit.write_bytes(whole[: len(whole) // 2])  # a copy cut short
    calls = count_training(benchmark, monkeypatch)
    with pytest.warns(benchmark.CacheWarning, match="damaged unit"):
        benchmark.main(["--out", str(tmp_path / "b"), *argv])
    assert calls == {"methods": 0, "cql": 0}
    assert (tmp_path / "b" / "results.json").read_bytes() == (tmp_path / "a" / "results.json").read_bytes()
    def timeless(raw):  # the data stage is not cached, so its time is measured again
        doc = json.loads(gzip.decompress(raw))
        return {k: v for k, v in doc["unit"].items() if k not in ("seconds", "stage_seconds")}
    assert timeless(unit.read_bytes()) == timeless(whole)
    unit.write_bytes(gzip.compress(json.dumps({"format": "something else", "unit": {}}).encode()))
    with pytest.warns(benchmark.CacheWarning, match="format"):
        assert benchmark.load_unit(unit) is None


def test_kept_unit_files_are_whole(benchmark):
    """The protocol pieces kept in docs/runs/protocol (revision 2) and docs/runs/revision1/protocol
    (revision 1) load cleanly and hold their own domain and seed."""
    files = sorted(f for folder in ("protocol", "revision1/protocol")
                   for f in (ROOT / "docs" / "runs" / folder).rglob("unit-*.json.gz"))
    assert files
    for f in files:
        with warnings.catch_warnings():
            warnings.simplefilter("error", benchmark.CacheWarning)
            out = benchmark.load_unit(f)
        domain, seed = f.parts[-3], int(f.parts[-2].removeprefix("seed"))
        assert out.jobs == out.cached_jobs > 0 and out.seconds > 0
        assert {(r["domain"], r["seed"]) for r in out.records} == {(domain, seed)}
        assert {r["experiment"] for r in out.records} == set(benchmark.EXPERIMENTS)


#: The library versions docs/runs/protocol's units were made with (docs/runs/README.md).
KEPT_UNITS_LIBRARIES = {"torch": "2.13.0+cpu", "numpy": "2.4.6", "scipy": "1.17.1",
                        "tensordict": "0.14.3", "torchrl": "0.14.1"}


def skip_unless_kept_libraries() -> None:
    if (here := library_versions()) != KEPT_UNITS_LIBRARIES:
        pytest.skip(f"the kept units were made with {KEPT_UNITS_LIBRARIES}, this environment has {here}: "
                    "unit keys hold the library versions, so a rebuild here would train again")


#: The job versions docs/runs/protocol's units were made under: revision 2's code
#: (docs/runs/README.md). Revision 3 bumped the method version, so today's code trains those units
#: afresh instead of taking them for its own; a rebuild of the kept report reads them under these.
KEPT_UNITS_JOB_VERSIONS = {"method": 2, "cql": 2, "reference": 1}


def test_kept_units_are_the_files_their_code_looked_for(benchmark, monkeypatch):
    """Each revision-2 unit kept in docs/runs/protocol is the very file the paper-size defaults look
    for under revision 2's job versions, so `--cache docs/runs/protocol` read with those reads it
    back and trains nothing. A change to a default or a library version changes the key, and this
    fails. Under today's job versions the key differs: today's code never takes them for its own."""
    skip_unless_kept_libraries()
    folder = ROOT / "docs" / "runs" / "protocol"
    kept = sorted(folder.rglob("unit-*.json.gz"))
    assert kept
    # they predate the anchors and the pieces beyond the paper
    config = benchmark.parse_args(["--cache", str(folder), *extent_flags({})])
    for f in kept:
        domain, seed = f.parts[-3], int(f.parts[-2].removeprefix("seed"))
        assert unit_path(domain, seed, config) != f, f
    monkeypatch.setattr(protocol.cache, "JOB_VERSIONS", dict(KEPT_UNITS_JOB_VERSIONS))
    for f in kept:
        domain, seed = f.parts[-3], int(f.parts[-2].removeprefix("seed"))
        assert unit_path(domain, seed, config) == f, f


@pytest.mark.slow
def test_kept_report_rebuilds_from_its_units_byte_for_byte(benchmark, tmp_path, monkeypatch):
    """`python recipes/benchmark.py --cache docs/runs/protocol --out DIR` (with the kept report's
    domains and seeds, under the job versions the units were made with) reads every unit back, runs
    no job, and writes the kept `results.json` byte for byte."""
    kept = ROOT / "docs" / "runs" / "protocol_full" / "results.json"
    if not kept.exists():
        pytest.skip("docs/runs/protocol_full/results.json is built once the protocol's last unit is in")
    skip_unless_kept_libraries()

    def no_training(units, config):
        raise AssertionError(f"the kept units do not cover {[(u.domain, u.seed) for u in units]}")

    monkeypatch.setattr(backends, "run_local", no_training)
    monkeypatch.setattr(backends, "run_ray", no_training)
    monkeypatch.setattr(protocol.cache, "JOB_VERSIONS", dict(KEPT_UNITS_JOB_VERSIONS))
    config = json.loads(kept.read_bytes())["config"]
    benchmark.main(["--cache", str(ROOT / "docs" / "runs" / "protocol"), "--out", str(tmp_path),
                    "--domains", *config["domains"], "--seeds", *map(str, config["seeds"]),
                    "--no-progress", *extent_flags(config)])
    assert (tmp_path / "results.json").read_bytes() == kept.read_bytes()


def extent_flags(config: dict) -> list[str]:
    """The flags that give a sweep the pieces beyond the paper a kept run's results.json
    ``config`` had: each one appears there only when it was on (the anchors, the
    shaping-invariant reward recovery, experiment 3's Q-implied reward row, Experiment 4)."""
    return [f"--{'' if config.get(key) else 'no-'}{key.replace('_', '-')}"
            for key in ("anchors", "shaping_recovery", "q_reward_row", "exp4")]


#: revision 3's confirmatory run (seeds 3-5, anchors in): its units and the report built from them
REV3_UNITS = ROOT / "docs" / "runs" / "protocol_rev3"
REV3_REPORT = ROOT / "docs" / "runs" / "protocol_rev3_report" / "results.json"


def test_confirmatory_units_are_the_files_todays_defaults_look_for(benchmark):
    """Each unit of revision 3's confirmatory run is the file today's paper-size defaults (with
    the anchors, under today's job versions) look for without the pieces that came after it (the
    shaping-invariant recovery, the Q-implied reward row, Experiment 4), so `--cache
    docs/runs/protocol_rev3 --no-shaping-recovery --no-q-reward-row --no-exp4` reads it back and
    trains nothing; and it holds its own
    domain and seed, every experiment and the anchors. A change to a default, a job version or a
    library version changes the key, and this fails: the run's units would no longer match the
    code that stays."""
    skip_unless_kept_libraries()
    kept = sorted(REV3_UNITS.rglob("unit-*.json.gz"))
    assert kept
    config = benchmark.parse_args(["--cache", str(REV3_UNITS), "--no-shaping-recovery",
                                   "--no-q-reward-row", "--no-exp4"])
    assert config.anchors
    for f in kept:
        domain, seed = f.parts[-3], int(f.parts[-2].removeprefix("seed"))
        assert seed in (3, 4, 5), f
        assert unit_path(domain, seed, config) == f, f
        out = benchmark.load_unit(f)
        assert out.jobs == out.cached_jobs > 0
        assert {(r["domain"], r["seed"]) for r in out.records} == {(domain, seed)}
        assert {r["experiment"] for r in out.records} == set(benchmark.EXPERIMENTS)
        assert {"bc", "bc_pooled", "iq_learn"} <= {r["method"] for r in out.records}


@pytest.mark.slow
def test_confirmatory_report_rebuilds_from_its_units_byte_for_byte(benchmark, tmp_path, monkeypatch):
    """`python recipes/benchmark.py --seeds 3 4 5 --cache docs/runs/protocol_rev3 --out DIR
    --no-shaping-recovery --no-q-reward-row --no-exp4` reads every unit of revision 3's confirmatory run
    back, runs no job, and writes the kept `results.json` byte for byte."""
    if not REV3_REPORT.exists():
        pytest.skip("docs/runs/protocol_rev3_report/results.json is built once the run's last unit "
                    "is in")
    skip_unless_kept_libraries()

    def no_training(units, config):
        raise AssertionError(f"the kept units do not cover {[(u.domain, u.seed) for u in units]}")

    monkeypatch.setattr(backends, "run_local", no_training)
    monkeypatch.setattr(backends, "run_ray", no_training)
    config = json.loads(REV3_REPORT.read_bytes())["config"]
    assert config["seeds"] == [3, 4, 5] and config["anchors"]
    benchmark.main(["--cache", str(REV3_UNITS), "--out", str(tmp_path), "--domains",
                    *config["domains"], "--seeds", *map(str, config["seeds"]), "--no-progress",
                    *extent_flags(config)])
    assert (tmp_path / "results.json").read_bytes() == REV3_REPORT.read_bytes()


def test_unit_keys_follow_the_settings_a_unit_depends_on(benchmark, tmp_path, monkeypatch):
    base = ["--domains", "cartpole", "--cache", str(tmp_path), *TINY]
    key = unit_path("cartpole", 0, benchmark.parse_args(base))
    # the other domain's sizes, the permutations and the other seeds do not enter a unit
    assert key == unit_path("cartpole", 0, benchmark.parse_args(
        [*base, "--mars-iterations", "7", "--permutations", "199", "--seeds", "0", "5"]))
    for extra in (["--cartpole-cql-iterations", "3"], ["--cartpole-ablations"], ["--no-cql"],
                  ["--lr", "1e-3"], ["--anchors"], ["--shaping-recovery"],
                  ["--no-q-reward-row"], ["--exp4"]):
        assert key != unit_path("cartpole", 0, benchmark.parse_args([*base, *extra])), extra
    assert key != unit_path("cartpole", 1, benchmark.parse_args(base))
    # a bumped version of either job kind starts a fresh unit file
    for kind in ("method", "cql", "reference"):
        monkeypatch.setitem(protocol.cache.JOB_VERSIONS, kind, protocol.cache.JOB_VERSIONS[kind] + 1)
        assert key != unit_path("cartpole", 0, benchmark.parse_args(base)), kind
        monkeypatch.undo()
    assert key == unit_path("cartpole", 0, benchmark.parse_args(base))
    assert unit_path("cartpole", 0, benchmark.parse_args(TINY)) is None


@pytest.mark.slow
def test_cache_keys_follow_the_settings_a_job_depends_on(benchmark, tmp_path, monkeypatch):
    """Other CQL settings reuse the trained methods but not the CQL runs; the other domain's sizes,
    the permutations and the seed list touch no entry; a bumped job version does, for its kind
    (and a method's bump for the CQL runs that read its model)."""
    cache = tmp_path / "cache"
    base = ["--domains", "cartpole", "--cache", str(cache), *TINY]
    benchmark.main(["--out", str(tmp_path / "a"), *base])
    calls = count_training(benchmark, monkeypatch)
    benchmark.main(["--out", str(tmp_path / "b"), *base, "--cartpole-cql-iterations", "3",
                    "--mars-iterations", "7", "--permutations", "199"])
    assert calls == {"methods": 0, "cql": 28}  # 24, and the Q-implied reward row's 4
    calls.update(methods=0, cql=0)
    benchmark.main(["--out", str(tmp_path / "c"), *base, "--cql-weight", "0.5", "--cql-reward-scale", "max"])
    assert calls == {"methods": 0, "cql": 28}

    args = benchmark.parse_args(base)
    method, cql = JobSpec("method", "cartpole", 0, "droid"), JobSpec("cql", "cartpole", 0, "droid", 1)
    key = {spec.kind: protocol.cache.job_path(spec, args) for spec in (method, cql)}
    assert key["method"] == protocol.cache.job_path(method, benchmark.parse_args(base))
    # the anchors add jobs, but change no job of the paper's protocol
    with_anchors = benchmark.parse_args([*base, "--anchors"])
    assert key == {spec.kind: protocol.cache.job_path(spec, with_anchors) for spec in (method, cql)}
    assert key["method"] != protocol.cache.job_path(JobSpec("method", "cartpole", 1, "droid"), args)
    assert key["cql"] != protocol.cache.job_path(JobSpec("cql", "cartpole", 0, "droid", 2), args)
    lr = benchmark.parse_args([*base, "--lr", "1e-3"])
    assert key["method"] != protocol.cache.job_path(method, lr)
    assert key["cql"] != protocol.cache.job_path(cql, lr)
    monkeypatch.undo()  # the training spies
    versions = protocol.cache.JOB_VERSIONS
    monkeypatch.setitem(versions, "cql", versions["cql"] + 1)
    assert protocol.cache.job_path(method, args) == key["method"]
    assert protocol.cache.job_path(cql, args) != key["cql"]
    monkeypatch.undo()
    monkeypatch.setitem(versions, "method", versions["method"] + 1)
    assert protocol.cache.job_path(method, args) != key["method"]
    assert protocol.cache.job_path(cql, args) != key["cql"]
    monkeypatch.undo()
    assert protocol.cache.job_path(method, benchmark.parse_args(TINY)) is None


def test_cache_must_be_a_folder(benchmark, tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="--cache"):
        benchmark.parse_args(["--cache", str(tmp_path / "file")])




@pytest.mark.slow
def test_recipe_and_cli_run_the_package(tmp_path):
    """recipes/benchmark.py and ``droid-rl benchmark`` take the same flags as the package."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "droid_rl.cli", "benchmark", "--help"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: droid-rl benchmark") and "--cartpole-iterations" in r.stdout
    r = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark.py"), "--lr", "0"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 1 and r.stderr.strip() == "error: --lr: expected a finite number > 0, got 0.0"
    assert len((ROOT / "recipes" / "benchmark.py").read_text().splitlines()) < 150


def test_presets_are_the_flag_defaults(benchmark):
    """--quick is ProtocolConfig.quick(), no flag ProtocolConfig.paper(); a flag overrides its field."""
    assert benchmark.parse_args(["--quick"]) == protocol.ProtocolConfig.quick()
    assert benchmark.parse_args([]) == protocol.ProtocolConfig.paper()
    config = benchmark.parse_args(["--quick", "--mars-sols", "40", "--seeds", "3", "4"])
    assert config == protocol.ProtocolConfig.quick(mars_sols=40, seeds=(3, 4))
    assert config.mode() == "quick with overrides (mars_sols)"
    assert protocol.ProtocolConfig.paper().as_dict()["quick"] is False
    for bad, field in ((dict(mars_sols=3), "--mars-sols"), (dict(mars_sols="10"), "--mars-sols"),
                       (dict(lr="x"), "--lr"), (dict(domains=("moon",)), "--domains")):
        with pytest.raises(ConfigError, match=field):
            protocol.ProtocolConfig.quick(**bad)


@pytest.mark.slow
def test_results_carry_the_validity_check_and_the_reference_rows(benchmark, tiny_run):
    results = json.loads((tiny_run / "results.json").read_text())
    for domain in DOMAINS:
        check = results["experiment3_validity"][domain]["0"]
        assert set(check) >= {"valid", "p_value", "significant", "absolute_ok", "achieved", "required"}
        assert check["n"] == len({r["demonstration"] for r in results["records"]
                                  if r["domain"] == domain and r["experiment"] == benchmark.EXP3})
        for experiment in benchmark.EXPERIMENTS:
            room = results["headroom"][domain][experiment]
            assert set(room) == set(get_domain(domain).metrics)
            for metric, h in room.items():
                assert set(h["gap_closed"]) >= set(PAPER_METHODS)
                # the floor is uniform: its log-likelihood is -log A exactly
                if metric == "log_likelihood":
                    n_actions = {"cartpole": 2, "mars": 4096, "lunarlander": 4}[domain]
                    assert h["floor"] == pytest.approx(-np.log(n_actions))
    report = (tiny_run / "report.md").read_text()
    assert report.index("## Experiment 3's validity check") < report.index("## Summary")
    assert "*ceiling (demonstrators)*" in report and "*floor (uniform random)*" in report
    assert "Too close to separate methods:" in report


@pytest.mark.slow
def test_downstream_data_is_one_set_for_every_reward(benchmark, monkeypatch, tmp_path):
    """Every experiment-3 run of a unit trains on the same transitions (only the rewards differ),
    and on CartPole they include failing episodes that the demonstrations lack."""
    seen = []
    spy_cql_runs(monkeypatch, lambda demos, k: seen.append((
        demos["observation"].numpy().tobytes(), demos["action"].numpy().tobytes(),
        bool(demos[("next", "terminated")].any()), len(demos))))
    config = benchmark.parse_args(["--domains", "cartpole", "--out", str(tmp_path), *TINY,
                                   "--cartpole-cql-random-action-share", "0.5"])
    data = get_domain("cartpole").prepare(0, config)
    assert not bool(data["train"][("next", "terminated")].any())  # the experts never fail
    benchmark.main(["--domains", "cartpole", "--out", str(tmp_path), *TINY,
                    "--cartpole-cql-random-action-share", "0.5"])
    assert len(seen) == 28 and len({s[:2] for s in seen}) == 1  # 24, and the Q-implied row's 4
    assert seen[0][2] and seen[0][3] > len(data["train"])


def test_device_cpu_is_the_default_and_a_bad_device_is_named(benchmark, tmp_path):
    base = ["--domains", "cartpole", "--cache", str(tmp_path), *TINY]
    plain, cpu = benchmark.parse_args(base), benchmark.parse_args([*base, "--device", "cpu"])
    assert plain.as_dict() == cpu.as_dict() and "device" not in plain.as_dict()
    assert unit_path("cartpole", 0, plain) == unit_path("cartpole", 0, cpu)
    assert "device" in benchmark.parse_args([*base, "--device", "cuda"]).as_dict()
    with pytest.raises(ConfigError, match="--device"):
        benchmark.parse_args([*base, "--device", "gpu-please"])


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.slow
def test_tiny_protocol_runs_on_cuda(benchmark, tmp_path):
    results = benchmark.main(["--domains", "cartpole", "--out", str(tmp_path), "--device", "cuda", *TINY])
    assert results["config"]["device"] == "cuda" and results["records"]


# --------------------------------------------------------------------------------------------------
# the anchors (docs/protocol.md "Anchors")
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def anchors_run(benchmark, tmp_path_factory):
    out = tmp_path_factory.mktemp("anchors")
    benchmark.main(["--out", str(out), *TINY, "--anchors"])
    return out


@pytest.mark.slow
def test_anchors_write_their_section_and_results_entries(benchmark, anchors_run, tiny_run):
    from droid_rl.methods import ANCHORS

    results = json.loads((anchors_run / "results.json").read_text())
    report = (anchors_run / "report.md").read_text()
    assert results["config"]["anchors"] is True
    anchors = results["anchors"]
    assert anchors["methods"] == list(ANCHORS)
    records = anchors["records"]
    assert records and not {r["method"] for r in results["records"]} & set(ANCHORS)
    for domain in DOMAINS:
        mine = {(r["experiment"], r["method"]) for r in records if r["domain"] == domain}
        imitation = {(e, m) for e in (benchmark.EXP1, benchmark.EXP2) for m in ANCHORS}
        assert mine == imitation | {(benchmark.EXP3, "iq_learn")}  # BC has no reward
        comps = anchors["comparisons"][domain]
        assert set(comps) == set(benchmark.EXPERIMENTS)
        for experiment, metrics in comps.items():
            for c in metrics.values():
                want = ["iq_learn"] if experiment == benchmark.EXP3 else list(ANCHORS)
                assert list(c["posthoc"]) == [benchmark.LABEL[a] for a in want]
                assert c["friedman"]["dof"] == 3 + len(want)  # the paper's four + the anchors
        assert {v["method"] for v in anchors["verdicts"][domain]} == set(ANCHORS)
        label = "CartPole" if domain == "cartpole" else "Mars Path Planning"
        assert f"### Anchors ({label})" in report and f"**{label}: DROID vs the anchors**" in report
    assert report.index("## Anchors") > report.index("### Reward recovery (Mars Path Planning)")
    assert "| Policy Transferability | IQ-Learn |" in report
    # without the flag: neither
    assert "anchors" not in json.loads((tiny_run / "results.json").read_text())
    assert "Anchors" not in (tiny_run / "report.md").read_text()


@pytest.mark.slow
def test_anchors_leave_the_papers_tables_as_they_are(anchors_run, tiny_run):
    """results.json without its anchors entry, report.md without its Anchors section (and the
    header's wall time and sizes) and tables.tex are a sweep's without the anchors, byte for
    byte."""
    # the Q-implied reward row takes the anchors in (IQ-Learn's reward in its test): apart here too
    results = json.loads((anchors_run / "results.json").read_text())
    results.pop("anchors")
    results["config"].pop("anchors")
    plain_results = json.loads((tiny_run / "results.json").read_text())
    assert results.pop("q_reward_row") != plain_results.pop("q_reward_row")
    assert json.dumps(results, indent=1) == json.dumps(plain_results, indent=1)
    assert (anchors_run / "tables.tex").read_bytes() == (tiny_run / "tables.tex").read_bytes()

    def paper_part(report: str, first: str) -> str:  # up to the first section beyond the paper
        return report[:report.index(first)] + report[report.index("## Figures"):]

    report = paper_part((anchors_run / "report.md").read_text(), "## Anchors")
    lines = report.splitlines()
    plain = paper_part((tiny_run / "report.md").read_text(), "## Which reward to hand on").splitlines()
    assert len(lines) == len(plain)
    differ = [i for i, (a, b) in enumerate(zip(lines, plain)) if a != b]
    assert lines[4].replace(", `anchors=True`", "") == plain[4]  # the sizes line names the flag
    assert set(differ) <= {2, 4}  # this run's wall time, and the sizes


#: the first look of seed 0 with every piece beyond the paper (docs/findings/first_look_seed0.md)
FIRST_LOOK_UNITS = ROOT / "docs" / "runs" / "first_look_seed0"
FIRST_LOOK_REPORT = ROOT / "docs" / "runs" / "first_look_seed0_report" / "results.json"


def test_first_look_units_are_the_files_todays_defaults_look_for(benchmark):
    """Each kept first-look unit is the file today's paper-size defaults look for (the anchors,
    the shaping-invariant recovery, the Q-implied reward row and Experiment 4 on), with every
    piece in it; a change to a default, a job version or a library version changes the key."""
    skip_unless_kept_libraries()
    kept = sorted(FIRST_LOOK_UNITS.rglob("unit-*.json.gz"))
    assert kept
    config = benchmark.parse_args(["--cache", str(FIRST_LOOK_UNITS)])
    for f in kept:
        domain, seed = f.parts[-3], int(f.parts[-2].removeprefix("seed"))
        assert seed == 0, f
        assert unit_path(domain, seed, config) == f, f
        out = benchmark.load_unit(f)
        assert out.jobs == out.cached_jobs > 0
        assert out.shaping and out.exp4
        assert benchmark.DROID_Q in {r["method"] for r in out.records}


@pytest.mark.slow
def test_first_look_report_rebuilds_from_its_units_byte_for_byte(benchmark, tmp_path, monkeypatch):
    """`python recipes/benchmark.py --domains D --seeds 0 --cache docs/runs/first_look_seed0 --out
    DIR` reads the kept units back, runs no job, and writes the kept results.json byte for byte."""
    skip_unless_kept_libraries()

    def no_training(units, config):
        raise AssertionError(f"the kept units do not cover {[(u.domain, u.seed) for u in units]}")

    monkeypatch.setattr(backends, "run_local", no_training)
    monkeypatch.setattr(backends, "run_ray", no_training)
    config = json.loads(FIRST_LOOK_REPORT.read_bytes())["config"]
    benchmark.main(["--cache", str(FIRST_LOOK_UNITS), "--out", str(tmp_path), "--domains",
                    *config["domains"], "--seeds", "0", "--no-progress", *extent_flags(config)])
    assert (tmp_path / "results.json").read_bytes() == FIRST_LOOK_REPORT.read_bytes()
