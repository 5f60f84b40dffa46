"""Tracking a sweep (``--logger``): the training curves as CSV or W&B, and for W&B the final
metrics, the report tables and the figures. Tracking reads finished results only, so it never
changes results.json."""

from __future__ import annotations

import html
import json
import os
from pathlib import Path

from droid_rl.loggers import make_logger
from droid_rl.protocol.analysis import comparison_rows, metric_means
from droid_rl.protocol.config import ProtocolConfig

__all__ = ["log_curves", "log_wandb_summary", "make_tracker"]


def make_tracker(config: ProtocolConfig):
    """The ``--logger`` (``droid_rl.loggers.make_logger``), made before the sweep so that a
    missing wandb fails fast; ``None`` for ``"none"``."""
    if config.logger == "none":
        return None
    log_dir = config.out / ("wandb" if config.logger == "wandb" else "logs")
    if config.logger == "wandb":
        os.environ.setdefault("WANDB_SILENT", "true")  # no run summary of every key on the console
    logger = make_logger(config.logger, log_dir=log_dir, exp_name="benchmark")
    if config.logger == "wandb":
        logger.log_hparams(json.loads(json.dumps(config.as_dict(), default=str)))
    return logger


def log_curves(logger, runs: dict) -> int:
    """Replay the units' training curves into the logger
    (``domain/seed/method[/demonstrator]/...``);
    the number of points logged."""
    n = 0
    for domain_runs in runs.values():
        for run in domain_runs:
            for name, step, value in run.curves:
                logger.log_scalar(name, value, step=step)
                n += 1
    return n


def log_wandb_summary(
    logger, results: dict, stats: dict, report: str, figures: list[Path], out: Path
) -> None:
    """The final metrics (run summary + a table), the report tables (tables + the report as HTML)
    and the figures (images) of a ``--logger wandb`` run; then the run is finished."""
    import wandb

    run = logger.experiment
    means = metric_means(results["records"])
    for domain, experiment, method, metric, mean, _, _ in means:
        run.summary[f"final/{domain}/{experiment}/{method}/{metric}"] = mean
    for r in results["reward_recovery"]:
        key = f"reward_recovery/{r['domain']}/seed{r['seed']}/{r['method']}/{r['demonstrator']}"
        run.summary[key] = r["value"]
    payload = {
        "tables/metric_means": wandb.Table(
            columns=["domain", "experiment", "method", "metric", "mean", "sem", "n"],
            data=[list(m) for m in means],
        ),
        "tables/comparisons": wandb.Table(
            columns=[
                "domain",
                "kind",
                "experiment",
                "metric",
                "versus",
                "friedman_chi2",
                "friedman_p",
                "friedman_significant",
                "nemenyi_statistic",
                "nemenyi_p",
                "nemenyi_significant",
                "verdict",
            ],
            data=[list(r) for r in comparison_rows(stats)],
        ),
        "report": wandb.Html(f"<pre>{html.escape(report)}</pre>"),
        **{f"figures/{Path(f).stem}": wandb.Image(str(f)) for f in figures},
    }
    run.log(payload)
    for name in ("report.md", "results.json", "tables.tex"):
        run.save(str(out / name), base_path=str(out), policy="now")
    run.finish()
