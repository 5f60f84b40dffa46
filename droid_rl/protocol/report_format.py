"""The report's number formats and its means tables, shared by its sections
(:mod:`droid_rl.protocol.report`, :mod:`droid_rl.protocol.report_checks`,
:mod:`droid_rl.protocol.anchors`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from droid_rl.protocol.experiments import LABEL, METRIC_LABEL

__all__ = ["fmt", "means_rows", "num", "wtl_counts"]


def fmt(x: float, d: int = 3) -> str:
    """``d`` decimals, or "n/a" for a value that is not finite."""
    return "n/a" if not np.isfinite(x) else f"{x:.{d}f}"


def num(x: float) -> str:
    """Three decimals, or four significant digits for large values (CartPole KL can reach 1e5)."""
    return f"{x:.3f}" if abs(x) < 1000 else f"{x:.4g}"


def means_rows(domain, tables: Mapping[str, np.ndarray], methods: Sequence[str]) -> list[str]:
    """A means table's header and rows: mean ± s.e.m. per method and metric of the block tables
    ``tables[metric]`` (``[blocks, methods]``, columns in the order of ``methods``), the best mean
    of each metric in bold, "—" where a metric has no table. ``domain``: its
    :class:`~droid_rl.protocol.domains.Domain` (metrics and their directions)."""
    d = domain
    head = "| Method | " + " | ".join(
        f"{METRIC_LABEL[m]} {'↑' if d.higher_is_better[m] else '↓'}" for m in d.metrics) + " |"
    lines = [head, "|:---|" + "---:|" * len(d.metrics)]
    cells = {}
    for metric in d.metrics:
        t = tables.get(metric)
        if t is None or len(t) == 0:
            continue
        mean = t.mean(0)
        sem = t.std(0, ddof=1) / np.sqrt(len(t)) if len(t) > 1 else np.zeros(len(methods))
        best = int(np.argmax(mean) if d.higher_is_better[metric] else np.argmin(mean))
        for j in range(len(methods)):
            text = f"{num(mean[j])} ± {num(sem[j])}"
            cells[(j, metric)] = f"**{text}**" if j == best else text
    for j, m in enumerate(methods):
        lines.append(f"| {LABEL[m]} | "
                     + " | ".join(cells.get((j, metric), "—") for metric in d.metrics) + " |")
    return lines


def wtl_counts(verdicts: Sequence[Mapping]) -> list[str]:
    """The win / tie / loss counts of one experiment's verdicts, or "invalid" three times where
    the experiment is not counted (Experiment 3 without enough valid seeds)."""
    if not verdicts[0]["counted"]:
        return ["invalid"] * 3
    return [str(sum(v["verdict"] == k for v in verdicts)) for k in ("win", "tie", "loss")]
