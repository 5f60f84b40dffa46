"""Reward recovery that potential shaping cannot move, in the protocol (docs/protocol.md "Reward
recovery"): for every method with a reward, its reward head's mean (``"posterior"``) and its
Q-implied reward ``r_Q`` (``"q"``; docs/method.md, "The Q-implied reward") scored against the true
rewards by the domain's shaping metrics (:attr:`~droid_rl.protocol.domains.Domain.shaping_metrics`:
CartPole's EPIC distance and episode-return r, Mars's path-return r and the demonstrated path's
rank), with a Friedman test per metric over the blocks (seed and the domain's
:attr:`~droid_rl.protocol.domains.Domain.shaping_block`) and the Nemenyi tests of DROID's head and
of DROID's ``r_Q`` against every other reward.

The step correlation of the paper's reward recovery stays as it was; these figures sit beside it,
in a section and a results.json entry (``shaping_recovery``) of their own, and enter no win / tie
/ loss count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from droid_rl.errors import DroidInputError
from droid_rl.methods import get_method
from droid_rl.protocol.analysis import comparison_data
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import LABEL, REFERENCE
from droid_rl.protocol.report_format import fmt, num
from droid_rl.protocol.results import JobResult, UnitOutput
from droid_rl.stats import MetricComparison, apa_table, compare_methods

__all__ = [
    "SOURCES",
    "ShapingAnalysis",
    "analyse_shaping",
    "entrant_label",
    "has_a_reward",
    "recovery_job",
    "shaping_results",
    "shaping_section",
]

#: a reward's source -> its words in the report
SOURCES = {"posterior": "head", "q": "r_Q"}


def has_a_reward(method: str) -> bool:
    """Whether a method learns a reward: a reward head or a Bellman identity (every AVRIL-type
    method and IQ-Learn; behavioural cloning learns a policy only)."""
    return get_method(method).objective != "bc"


def recovery_job(spec, data: dict, method, config) -> JobResult:
    """One method's shaping-invariant reward recovery job (``spec``: a ``"recovery"``
    :class:`~droid_rl.protocol.cache.JobSpec`; :meth:`Domain.shaping_recovery`) from its trained
    model (``method``: its :func:`~droid_rl.protocol.jobs.method_job` result): its records, each
    with the domain, seed and method."""
    domain = get_domain(spec.domain)
    rows = domain.shaping_recovery(method.model, data, seed=spec.seed, config=config)
    keys = ("source", "demonstration", "demonstrator", "metric", "value")
    return JobResult([{"domain": domain.name, "seed": spec.seed, "method": spec.name,
                       **{k: r[k] for k in keys}} for r in rows])


def entrant_label(method: str, source: str) -> str:
    """``"DROID (head)"``, ``"IQ-Learn (r_Q)"``: one reward of one method."""
    return f"{LABEL[method]} ({SOURCES[source]})"


@dataclass(frozen=True)
class ShapingAnalysis:
    """One domain's shaping-invariant recovery over its seeds.

    Attributes:
        entrants: ``(method, source)`` of every reward scored, in the unit's method order, head
            before ``r_Q``.
        tables: metric -> ``[n_blocks, n_entrants]`` (a block per (seed, block id) that every
            entrant has a finite value for).
        comparisons: reference label (DROID's head, DROID's ``r_Q``) -> metric -> its Friedman and
            Nemenyi tests against every other entrant.
        per_demonstrator: metric -> entrant label -> demonstrator -> the mean over its blocks.
        notes: metrics left untested and blocks left out, in words.
        records: every record (domain, seed, method, source, demonstration, demonstrator,
            metric, value).
    """

    entrants: list[tuple[str, str]]
    tables: dict[str, np.ndarray]
    comparisons: dict[str, dict[str, MetricComparison]]
    per_demonstrator: dict[str, dict[str, dict[int, float]]]
    notes: list[str]
    records: list[dict]

    @property
    def labels(self) -> list[str]:
        return [entrant_label(m, s) for m, s in self.entrants]


def analyse_shaping(domain: str, runs: list[UnitOutput], methods: list[str]) -> ShapingAnalysis | None:
    """The shaping-invariant recovery of ``domain`` from its units' ``shaping`` records (``None``
    where they have none), its entrants in the order of ``methods``."""
    records = [r for run in runs for r in run.shaping]
    if not records:
        return None
    d = get_domain(domain)
    present = {(r["method"], r["source"]) for r in records}
    entrants = [(m, s) for m in methods for s in SOURCES if (m, s) in present]
    labels = [entrant_label(m, s) for m, s in entrants]
    tables, comparisons, per, notes = {}, {}, {}, []
    references = [entrant_label(REFERENCE, s) for s in SOURCES if (REFERENCE, s) in present]
    for metric in d.shaping_metrics:
        cell = {(r["seed"], r["demonstration"], r["method"], r["source"]): r["value"]
                for r in records if r["metric"] == metric}
        blocks = sorted({(s, b) for s, b, _, _ in cell})
        table = np.asarray([[cell.get((s, b, m, src), np.nan) for m, src in entrants]
                            for s, b in blocks], dtype=float).reshape(len(blocks), len(entrants))
        keep = np.isfinite(table).all(axis=1)
        if (~keep).any():
            notes.append(f"{d.shaping_labels[metric]}: {int((~keep).sum())} block(s) with a "
                         "non-finite value left out")
        tables[metric] = table[keep]
        per[metric] = {
            label: {int(i): float(np.nanmean([r["value"] for r in records
                                              if r["metric"] == metric and r["method"] == m
                                              and r["source"] == src and r["demonstrator"] == i]))
                    for i in sorted({r["demonstrator"] for r in records})}
            for (m, src), label in zip(entrants, labels)
        }
        for ref in references:
            try:
                comparisons.setdefault(ref, {})[metric] = compare_methods(
                    table[keep], labels, reference=ref,
                    higher_is_better=d.shaping_higher_is_better[metric])
            except DroidInputError as err:
                notes.append(f"{d.shaping_labels[metric]} ({ref}): not tested ({err})")
    return ShapingAnalysis(entrants, tables, comparisons, per, notes, records)


def shaping_results(results: dict, analyses: dict[str, ShapingAnalysis]) -> dict:
    """results.json with the shaping-invariant recovery: per domain its entrants, per-demonstrator
    means and tests, beside every record (``shaping_recovery``)."""
    out = dict(results)
    out["shaping_recovery"] = {
        d: {"entrants": [list(e) for e in a.entrants],
            "per_demonstrator": {m: {label: {str(i): v for i, v in by.items()}
                                     for label, by in rows.items()}
                                 for m, rows in a.per_demonstrator.items()},
            "comparisons": {ref: {m: comparison_data(c) for m, c in comps.items()}
                            for ref, comps in a.comparisons.items()},
            "notes": a.notes,
            "records": a.records}
        for d, a in analyses.items()
    }
    return out


def _means_lines(d, a: ShapingAnalysis) -> list[str]:
    """One row per reward: per metric the mean ± s.e.m. over the blocks (the best in bold), then
    the per-demonstrator means of each metric."""
    who = sorted({r["demonstrator"] for r in a.records})
    head = ["Reward"]
    for m in d.shaping_metrics:
        head.append(f"{d.shaping_labels[m]} {'↑' if d.shaping_higher_is_better[m] else '↓'}")
    for m in d.shaping_metrics:
        head += [f"{d.shaping_labels[m]}, {d.demonstrator_key} {i}" for i in who]
    lines = ["| " + " | ".join(head) + " |", "|:---|" + "---:|" * (len(head) - 1)]
    best = {}
    for m in d.shaping_metrics:
        t = a.tables[m]
        if len(t):
            mean = t.mean(0)
            best[m] = int(np.argmax(mean) if d.shaping_higher_is_better[m] else np.argmin(mean))
    for j, label in enumerate(a.labels):
        cells = []
        for m in d.shaping_metrics:
            t = a.tables[m]
            if not len(t):
                cells.append("—")
                continue
            sem = t[:, j].std(ddof=1) / np.sqrt(len(t)) if len(t) > 1 else 0.0
            text = f"{num(t[:, j].mean())} ± {num(sem)}"
            cells.append(f"**{text}**" if best.get(m) == j else text)
        for m in d.shaping_metrics:
            cells += [fmt(a.per_demonstrator[m][label].get(i, float("nan"))) for i in who]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def shaping_section(analyses: dict[str, ShapingAnalysis]) -> list[str]:
    """The report's "Reward recovery that shaping cannot move" section, per domain: the means per
    reward (over the blocks, and per demonstrator) and the tests of DROID's two rewards against
    every other one."""
    lines = [
        "## Reward recovery that shaping cannot move",
        "",
        ("Beyond the paper (docs/protocol.md \"Reward recovery\"): every learned reward scored "
         "against the true rewards by figures that potential shaping cannot move, for the reward "
         "head (its posterior mean) and for the Q-implied reward r_Q = Q(s, a) − γ (1 − d) V(s') "
         "read with the method's own next value and discount. A step correlation, the paper's "
         "reward recovery above, cannot tell a wrong reward from a shaped right one; these can. "
         "One Friedman test per metric, a block per seed and block id; the Nemenyi tests are "
         "DROID's head's and DROID's r_Q's against every other reward (α = 0.05). None of it "
         "enters the win / tie / loss counts."),
        "",
    ]
    for domain, a in analyses.items():
        d = get_domain(domain)
        n_blocks = max((len(t) for t in a.tables.values()), default=0)
        lines += [f"### Reward recovery that shaping cannot move ({d.label})", "",
                  (f"{'; '.join(d.shaping_labels[m] for m in d.shaping_metrics)}: mean ± s.e.m. "
                   f"over {n_blocks} blocks (a block: a seed and a {d.shaping_block}), then the "
                   f"mean per {d.demonstrator_key}."), ""]
        lines += _means_lines(d, a) + [""]
        for ref, comps in a.comparisons.items():
            if comps:
                lines += [apa_table({"Reward recovery": {d.shaping_labels[m]: c
                                                         for m, c in comps.items()}},
                                    title=f"{d.label}: {ref} vs every other reward",
                                    first_column="Reward"), ""]
        if a.notes:
            lines += ["Notes: " + "; ".join(a.notes) + ".", ""]
    return lines
