"""The sweep's figures: mean ± s.e.m. bar charts per experiment and metric (supplement Figures
1-2), the heterogeneity heat map, and each domain's own figures (Mars: a held-out sol's paths)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from droid_rl.methods import ABLATIONS
from droid_rl.protocol.analysis import verdict
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import (
    EXP1,
    EXP2,
    EXPERIMENTS,
    LABEL,
    METRIC_LABEL,
    REFERENCE,
)
from droid_rl.protocol.results import DomainAnalysis, UnitOutput

__all__ = ["bar_chart", "draw_figures", "heterogeneity_figure"]


def bar_chart(
    stats: DomainAnalysis,
    domain: str,
    kind: str,
    methods: list[str],
    experiments: list[str],
    path: Path,
) -> None:
    """Mean ± s.e.m. over blocks of each metric per method (supplement Figures 1-2); a star over
    each method whose Nemenyi test against DROID is significant (after a significant Friedman
    test)."""
    d = get_domain(domain)
    metrics = d.metrics
    fig, axes = plt.subplots(
        len(experiments),
        len(metrics),
        figsize=(3.2 * len(metrics), 2.8 * len(experiments)),
        squeeze=False,
    )
    colours = [
        "tab:red" if m == REFERENCE else "tab:grey" if m.startswith("ablation") else "tab:blue"
        for m in methods
    ]
    for row, experiment in enumerate(experiments):
        comps, tables = getattr(stats, kind)[experiment], stats.tables[(experiment, kind)]
        for col, metric in enumerate(metrics):
            ax, table = axes[row, col], tables[metric]
            if len(table) == 0:
                ax.set_axis_off()
                continue
            mean = table.mean(0)
            sem = (
                table.std(0, ddof=1) / np.sqrt(len(table))
                if len(table) > 1
                else np.zeros(len(methods))
            )
            xs = np.arange(len(methods))
            ax.bar(xs, mean, yerr=sem, color=colours, capsize=3)
            comp = comps.get(metric)
            lo, hi = ax.get_ylim()
            ax.set_ylim(lo, hi + 0.15 * (hi - lo))  # headroom for the stars, above +/- bars
            for j, m in enumerate(methods):
                if comp is not None and m != REFERENCE and verdict(comp, LABEL[m]) != "tie":
                    ax.annotate(
                        "*",
                        (j, 0.99),
                        xycoords=("data", "axes fraction"),
                        ha="center",
                        va="top",
                        fontsize=14,
                    )
            ax.set_xticks(xs, [LABEL[m] for m in methods], rotation=60, ha="right", fontsize=7)
            arrow = "↑" if d.higher_is_better[metric] else "↓"
            ax.set_title(f"{METRIC_LABEL[metric]} {arrow}", fontsize=9)
            if col == 0:
                ax.set_ylabel(EXPERIMENTS[experiment], fontsize=8)
    fig.suptitle(
        f"{d.label}: mean ± s.e.m. over (seed, demonstration); "
        f"* = significantly different from DROID (Friedman + Nemenyi, α = 0.05)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def heterogeneity_figure(result, domain: str, path: Path) -> None:
    """Heat map of the Holm-adjusted pairwise PERMANOVA p-values between demonstrators."""
    d = get_domain(domain)
    p = result.p_adjusted.to_numpy()
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * len(p), 0.6 + 0.6 * len(p)))
    im = ax.imshow(p, vmin=0, vmax=1, cmap="viridis_r")
    for i in range(len(p)):
        for j in range(len(p)):
            if i != j:
                ax.text(
                    j,
                    i,
                    f"{p[i, j]:.3f}" + ("*" if p[i, j] < result.alpha else ""),
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="white" if p[i, j] < 0.5 else "black",
                )
    ax.set_xticks(range(len(p)), result.labels)
    ax.set_yticks(range(len(p)), result.labels)
    ax.set_xlabel(d.demonstrator_key)
    ax.set_ylabel(d.demonstrator_key)
    ax.set_title(f"{d.label}: PERMANOVA p (Holm); * < {result.alpha:g}", fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def draw_figures(
    stats: dict[str, DomainAnalysis],
    runs: dict[str, list[UnitOutput]],
    config: ProtocolConfig,
    folder: Path,
) -> list[Path]:
    """Every figure of a sweep, written into ``folder``: per domain the methods' and (where run)
    the ablations' bar charts and the heterogeneity map, then each domain's own figures of its
    first seed's unit."""
    figures = []
    for domain, st in stats.items():
        paper = config.paper_methods_of(domain)
        if paper:  # none where a domain chose anchors only
            path = folder / f"{domain}_methods.png"
            bar_chart(st, domain, "paper", paper, config.experiments_of(domain), path)
            figures.append(path)
        if st.ablation:
            path = folder / f"{domain}_ablations.png"
            bar_chart(st, domain, "ablation", [*ABLATIONS, REFERENCE], [EXP1, EXP2], path)
            figures.append(path)
        path = folder / f"{domain}_heterogeneity.png"
        heterogeneity_figure(st.heterogeneity, domain, path)
        figures.append(path)
    for domain in config.domains:
        figures += get_domain(domain).unit_figures(runs[domain][0], config.seeds[0], folder, config)
    return figures
