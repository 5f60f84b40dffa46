"""One sweep from a config to its outputs: build the job graph, run it on a backend, analyse,
report (docs/protocol.md). :func:`run_protocol` is what ``recipes/benchmark.py`` and
``droid-rl benchmark`` run."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from droid_rl.protocol.analysis import analyse
from droid_rl.protocol.anchors import analyse_anchors, anchor_results, anchors_section
from droid_rl.protocol.backends import run_graph
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.experiment4 import (
    analyse_exp4,
    exp4_figure,
    exp4_results,
    exp4_section,
)
from droid_rl.protocol.figures import draw_figures
from droid_rl.protocol.flags import parse_args
from droid_rl.protocol.jobs import build_graph
from droid_rl.protocol.q_reward_row import (
    analyse_q_reward,
    q_reward_results,
    q_reward_section,
)
from droid_rl.protocol.report import (
    latex_tables,
    render_report,
    results_of,
    write_outputs,
)
from droid_rl.protocol.reward_recovery import (
    analyse_shaping,
    shaping_results,
    shaping_section,
)
from droid_rl.protocol.tracking import log_curves, log_wandb_summary, make_tracker

__all__ = ["main", "run_protocol"]


def run_protocol(config: ProtocolConfig) -> dict:
    """Run the sweep ``config`` describes and write results.json, timings.json, report.md,
    tables.tex and figures/ into ``config.out``. Returns the results (results.json's content).

    Sets ``OMP_NUM_THREADS=1`` in this process's environment (the one place the package changes
    it, and only here, at run time): the PERMANOVA of the analysis runs scikit-bio's OpenMP loops,
    which crawl when other jobs share the cores, and its OpenMP runtime reads the variable once,
    when :func:`~droid_rl.stats.permanova_pairwise` first loads it. Ray workers get the same
    setting through their runtime environment (:mod:`.backends`)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(config.threads)
    figures_dir = config.out / "figures"
    figures_dir.mkdir(parents=True, exist_ok=True)
    logger = make_tracker(config)  # before the sweep: a missing wandb fails fast
    t0 = time.perf_counter()

    # 1. the job graph: one unit per (domain, seed), each a small graph of jobs
    units = build_graph(config)
    # 2. run it (finished units are read back from the cache's unit files)
    outputs = run_graph(units, config)
    runs = {
        d: [out for unit, out in zip(units, outputs) if unit.domain == d] for d in config.domains
    }
    seconds = {d: sum(run.seconds for run in runs[d]) for d in config.domains}  # job time
    seconds[f"sweep ({config.backend})"] = time.perf_counter() - t0
    cached = sum(run.cached_jobs for d in config.domains for run in runs[d])
    if config.cache is not None:  # a cached job's seconds are those measured when it ran
        print(
            f"--cache: {cached} of {sum(run.jobs for d in config.domains for run in runs[d])} "
            f"jobs read from {config.cache}",
            file=sys.stderr,
        )
    # where the time goes, per domain and stage (summed over seeds): timings.json only
    # a stage a unit lacks (reward recovery, in a unit kept from before it existed) took 0 s there
    stages = {
        f"{d}: {stage}": sum(run.stage_seconds.get(stage, 0.0) for run in runs[d])
        for d in config.domains
        for stage in dict.fromkeys(s for run in runs[d] for s in run.stage_seconds)
    }

    # 3. the statistics, per domain over its seeds, and the figures
    t = time.perf_counter()
    stats = {d: analyse(d, runs[d], config) for d in config.domains}
    anchors = {d: analyse_anchors(d, stats[d], config) for d in config.domains} if config.anchors else {}
    # the methods each domain's units trained, in their order (the pieces beyond the paper read
    # which of them are there)
    trained = {d: list(dict.fromkeys(m for u in units if u.domain == d for m in u.methods))
               for d in config.domains}
    shaping = {d: a for d in config.domains
               if (a := analyse_shaping(d, runs[d], trained[d])) is not None}
    q_rows = {d: a for d in config.domains
              if (a := analyse_q_reward(d, stats[d], config, trained[d])) is not None}
    exp4 = {d: a for d in config.domains
            if (a := analyse_exp4(d, runs[d], trained[d], config)) is not None}
    exp4_figures = {d: str(f) for d, a in exp4.items()
                    if (f := exp4_figure(d, a, figures_dir)) is not None}
    figures = draw_figures(stats, runs, config, figures_dir)
    seconds["statistics and figures"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t0

    # 4. the outputs
    results = results_of(config, runs, stats)
    if anchors:  # their records and tests apart from the paper's (droid_rl.protocol.anchors)
        results = anchor_results(results, anchors)
    if q_rows:  # apart from the paper's too (droid_rl.protocol.q_reward_row)
        results = q_reward_results(results, q_rows)
    if shaping:
        results = shaping_results(results, shaping)
    if exp4:
        results = exp4_results(results, exp4)
    sections = [*(anchors_section(anchors, config) if anchors else []),
                *(q_reward_section(q_rows) if q_rows else []),
                *(shaping_section(shaping) if shaping else []),
                *(exp4_section(exp4, exp4_figures) if exp4 else [])]
    report = render_report(
        stats, results["reward_recovery"], config, seconds, [str(f) for f in figures], cached,
        sections=sections,
    )
    write_outputs(
        config.out,
        results,
        {**seconds, **stages, "jobs from the cache": cached},
        report,
        latex_tables(stats),
    )
    if logger is not None:
        n_points = log_curves(logger, runs)
        if config.logger == "wandb":
            log_wandb_summary(logger, results, stats, report,
                              [*figures, *map(Path, exp4_figures.values())], config.out)
        print(f"logged {n_points} training-curve points to {logger.log_dir}", file=sys.stderr)
    print(report)
    return results


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> dict:
    """Parse the benchmark's flags (:mod:`droid_rl.protocol.flags`) and run the sweep."""
    return run_protocol(parse_args(argv, prog=prog))
