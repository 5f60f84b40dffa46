"""The benchmark's execution backends and tracking (droid_rl.protocol): ``--backend ray`` gives a results.json
byte-identical to the local backend's, ``--logger wandb`` (offline) logs the curves, the final
metrics, the report tables and the figures, and bad ``--backend`` / ``--address`` / ``--logger``
values get clear errors.

Two tiny runs (one local with ``--logger wandb``, one on a 2-CPU local Ray): about a minute."""

from __future__ import annotations

import json
import re
import struct
import sys
from pathlib import Path

import pytest
from test_benchmark import DOMAINS, TINY, load_benchmark

from droid_rl.errors import ConfigError
from droid_rl.protocol.config import ProtocolConfig

# one Ray at a time (tests/conftest.py); the Ray run compares with this module's local run
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="module")
def benchmark():
    return load_benchmark()


@pytest.fixture(scope="module")
def wandb_run(benchmark, tmp_path_factory):
    """The tiny configuration on the local backend with ``--logger wandb`` in offline mode."""
    pytest.importorskip("wandb")
    out = tmp_path_factory.mktemp("local_wandb")
    mp = pytest.MonkeyPatch()
    mp.setenv("WANDB_MODE", "offline")
    mp.setenv("WANDB_SILENT", "true")
    try:
        benchmark.main(["--out", str(out), "--logger", "wandb", *TINY])
    finally:
        mp.undo()
    return out


# ------------------------------------------------------------------------------------------------
# reading an offline run: the .wandb file is a LevelDB-style log of protobuf records


def wandb_records(path: Path):
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    assert data[:4] == b":W&B", "not a W&B transaction log"
    pos, block, buf = 7, 32768, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # a block's tail too short for a header is padding
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0 and length == 0:
            pos += left
            continue
        chunk = data[pos + 7:pos + 7 + length]
        pos += 7 + length
        buf = chunk if kind in (1, 2) else buf + chunk  # 1 full, 2 first, 3 middle, 4 last
        if kind in (1, 4):
            record = pb.Record()
            record.ParseFromString(buf)
            yield record
            buf = b""


def logged(run_dir: Path) -> dict[str, dict]:
    """From the run's .wandb file: history and summary key -> the last value logged (decoded JSON;
    a media value, which wandb stores as nested items, as a dict of its fields)."""
    (log,) = run_dir.glob("run-*.wandb")
    out = {"history": {}, "summary": {}}
    for r in wandb_records(log):
        kind = r.WhichOneof("record_type")
        items = r.history.item if kind == "history" else r.summary.update if kind == "summary" else ()
        for i in items:
            target = out[kind]
            path = [i.key] if i.key else list(i.nested_key)
            for part in path[:-1]:
                target = target.setdefault(part, {})
            target[path[-1]] = json.loads(i.value_json)
    return out


# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_ray_backend_gives_identical_results(benchmark, wandb_run, tmp_path, capsys):
    ray = pytest.importorskip("ray")
    out = tmp_path / "ray"
    capsys.readouterr()
    # with progress on: the driver's bar of finished tasks, which the numbers do not depend on
    results = benchmark.main(["--out", str(out), "--backend", "ray", "--ray-cpus", "2",
                              *[f for f in TINY if f != "--no-progress"]])
    assert not ray.is_initialized()  # the Ray it started is shut down again
    bars = re.findall(r"ray: jobs: +(\d+)%\|.*?\| *(\d+)/(\d+) \[", capsys.readouterr().err)
    assert bars and bars[-1][0] == "100" and bars[-1][1] == bars[-1][2] and int(bars[-1][2]) > 10
    local = (wandb_run / "results.json").read_bytes()
    assert (out / "results.json").read_bytes() == local
    # not trivially equal: every domain, every experiment, and neither backend nor logger in the config
    assert {r["domain"] for r in results["records"]} == set(DOMAINS)
    assert len({r["experiment"] for r in results["records"]}) == 3
    assert not {"backend", "address", "logger", "ray_cpus"} & set(json.loads(local)["config"])
    timings = json.loads((out / "timings.json").read_text())
    assert "sweep (ray)" in timings and all(timings[d] > 0 for d in DOMAINS)
    for domain in DOMAINS:  # the stages add up to the domain's job time
        stages = [v for k, v in timings.items() if k.startswith(f"{domain}: ")]
        assert {f"{domain}: {s}" for s in ("data", "methods", "downstream CQL", "reference rows")} \
            <= set(timings)
        assert min(stages) > 0 and sum(stages) == pytest.approx(timings[domain])
    for name in ("report.md", "tables.tex", "figures/mars_sol.png"):
        assert (out / name).stat().st_size > 0, name


@pytest.mark.slow
def test_wandb_logs_metrics_tables_and_figures(benchmark, wandb_run):
    runs = list((wandb_run / "wandb" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, runs
    run = runs[0]
    keys = logged(run)
    history, summary = keys["history"], keys["summary"]
    # training curves of every method, and of the downstream CQL policies (experiment 3)
    for prefix in ("cartpole/seed0/droid/train", "mars/seed0/ablation_3/train", "cartpole/seed0/msrd/demonstrator2/cql",
                   "mars/seed0/true_reward/planner1/cql"):
        assert f"{prefix}/loss" in history, prefix
    # the final metrics, as the run summary, equal to the means of results.json
    results = json.loads((wandb_run / "results.json").read_text())
    values = [r["value"] for r in results["records"] if (r["domain"], r["experiment"], r["method"], r["metric"])
              == ("cartpole", benchmark.EXP2, "droid", "frechet")]
    key = f"final/cartpole/{benchmark.EXP2}/droid/frechet"
    assert summary[key] == pytest.approx(sum(values) / len(values))
    assert any(k.startswith("reward_recovery/mars/seed0/droid/") for k in summary)
    # the report tables (wandb.Table), the report (HTML) and every figure (wandb.Image)
    assert history["tables/metric_means"]["_type"] == history["tables/comparisons"]["_type"] == "table-file"
    assert history["tables/metric_means"]["nrows"] > 100
    assert history["report"]["_type"] == "html-file"
    figures = sorted(p.stem for p in (wandb_run / "figures").glob("*.png"))
    assert len(figures) >= 6
    for stem in figures:
        image = history[f"figures/{stem}"]
        assert image["_type"] == "image-file", stem
        assert (run / "files" / image["path"]).read_bytes() == (wandb_run / "figures" / f"{stem}.png").read_bytes()
    (means,) = (run / "files" / "media" / "table" / "tables").glob("metric_means_*.table.json")
    table = json.loads(means.read_text())
    assert table["columns"][:4] == ["domain", "experiment", "method", "metric"]
    assert ["mars", benchmark.EXP1, "ablation_6", "hausdorff"] in [row[:4] for row in table["data"]]
    (comparisons,) = (run / "files" / "media" / "table" / "tables").glob("comparisons_*.table.json")
    assert {row[-1] for row in json.loads(comparisons.read_text())["data"]} <= {"win", "tie", "loss"}
    html = next((run / "files" / "media" / "html").glob("report_*.html")).read_text()
    assert "DROID vs baselines" in html and "Reward recovery" in html
    assert (run / "files" / "report.md").read_text() == (wandb_run / "report.md").read_text()


@pytest.mark.slow
def test_local_backend_with_csv_logger_needs_no_ray(benchmark, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError: the local backend never asks
    out = tmp_path / "csv"
    benchmark.main(["--out", str(out), "--logger", "csv", "--domains", "cartpole", *TINY])
    curve = out / "logs" / "benchmark" / "scalars" / "cartpole" / "seed0" / "droid" / "train" / "loss.csv"
    steps = [int(line.split(",")[0]) for line in curve.read_text().splitlines()]
    assert steps == [0, 2]  # 3 iterations: the first and the last step are logged


@pytest.mark.parametrize("argv, message", [
    (["--address", "auto"], "only with --backend ray"),
    (["--ray-cpus", "2"], "only with --backend ray"),
    (["--backend", "ray", "--address", "not an address"], "expected 'auto', 'host:port'"),
    (["--backend", "ray", "--address", "10.0.0.1"], "expected 'auto', 'host:port'"),
    (["--backend", "ray", "--address", "head:70000"], "port out of range"),
    (["--backend", "ray", "--address", "auto", "--ray-cpus", "2"], "only for a local Ray"),
    (["--backend", "ray", "--ray-cpus", "0"], "expected an integer >= 1"),
])
def test_bad_backend_options_are_config_errors(benchmark, argv, message):
    with pytest.raises(ConfigError, match=message):
        benchmark.parse_args(argv)


@pytest.mark.parametrize("argv", [["--backend", "spark"], ["--logger", "tensorboard"]])
def test_unknown_backend_or_logger_is_a_usage_error(benchmark, argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        benchmark.parse_args(argv)
    assert exit_info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_ray_backend_without_ray_names_the_extra(benchmark, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConfigError, match=r"droid-rl\[ray\]"):
        benchmark.main(["--out", str(tmp_path), "--backend", "ray", *TINY])
    assert not (tmp_path / "results.json").exists()


def test_unreachable_address_fails_fast(benchmark, tmp_path):
    pytest.importorskip("ray")
    with pytest.raises(ConfigError, match="no Ray head node answers"):
        benchmark.main(["--out", str(tmp_path), "--backend", "ray", "--address", "127.0.0.1:1", *TINY])


@pytest.mark.slow
def test_the_ray_bar_fetches_each_result_once_and_stops_at_a_failed_task():
    """The driver's bar fetches every task's result as it finishes (the sweep reads those, not a
    second copy); at a failed task it stops waiting for the rest, so a sweep raises the error
    without waiting for the tasks still running."""
    ray = pytest.importorskip("ray")
    from droid_rl.protocol.backends import _gather_with_progress

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        @ray.remote
        def job(value, wait=0.0, fail=False):
            import time

            time.sleep(wait)
            if fail:
                raise ValueError("job failed")
            return value

        quick, failing, slow = job.remote(1), job.remote(2, wait=1.0, fail=True), job.remote(3, wait=120.0)
        fetched = _gather_with_progress([quick, failing, slow], ProtocolConfig(no_progress=True))
        assert fetched == {quick: 1}  # the slow task still runs: the gather did not wait for it
        with pytest.raises(ValueError, match="job failed"):
            ray.get(failing)
        assert _gather_with_progress([quick], ProtocolConfig(no_progress=True)) == {quick: 1}
    finally:
        ray.shutdown()
