"""The anchors beyond the paper in the protocol (docs/protocol.md "Anchors"): behavioural cloning
(``bc``, ``bc_pooled``) and offline IQ-Learn (``iq_learn``), trained on every domain and seed like
every method, compared with DROID by the same Friedman / Nemenyi procedure in a section of their
own. The paper's comparisons and their win / tie / loss counts are left exactly as they are: the
anchors' records go into results.json's ``anchors`` entry, not its ``records``.

Each experiment's anchor test has one family: the paper's four methods and the anchors that have
that experiment (all three in Experiments 1-2; IQ-Learn alone in Experiment 3, through its reward:
behavioural cloning has none). The post-hoc tests reported are DROID's against each anchor. The
paper's baselines stay in the family because the Friedman test needs three methods at least
(Experiment 3 would otherwise have two), and one family in every experiment keeps the anchors'
tests alike across experiments.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from droid_rl.methods import ANCHORS, PAPER_METHODS
from droid_rl.protocol.analysis import compare, comparison_data, verdict
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import (
    EXP3,
    EXPERIMENTS,
    LABEL,
    METRIC_LABEL,
    REFERENCE,
)
from droid_rl.protocol.report_format import means_rows, wtl_counts
from droid_rl.protocol.results import DomainAnalysis
from droid_rl.stats import MetricComparison, apa_table

__all__ = [
    "ANCHOR_REWARDS",
    "AnchorAnalysis",
    "analyse_anchors",
    "anchor_cql_runs",
    "anchor_methods",
    "anchor_results",
    "anchors_section",
    "entrants",
]

#: The anchors with a reward, so in Experiment 3 (IQ-Learn's transition reward).
ANCHOR_REWARDS = ("iq_learn",)


def anchor_methods(config: ProtocolConfig) -> list[str]:
    """The anchors a unit trains (after the paper's methods): all of them with ``anchors``."""
    return list(ANCHORS) if config.anchors else []


def anchor_cql_runs(config: ProtocolConfig, n_demonstrators: int) -> list[tuple[str, int]]:
    """Experiment 3's downstream runs of the anchors with a reward, one per demonstrator."""
    if not (config.anchors and config.runs_experiment3):
        return []
    return [(name, i) for name in ANCHOR_REWARDS for i in range(n_demonstrators)]


def entrants(
    experiment: str, trained: tuple[str, ...] | None = None
) -> tuple[list[str], list[str]]:
    """``(family, anchors)`` of one experiment's anchor test: the methods of its Friedman test
    (DROID last) and the anchors DROID is compared with; of the ``trained`` methods only, where a
    domain names its methods (:meth:`~droid_rl.protocol.domains.Domain.chosen_methods`)."""
    def kept(m: str) -> bool:
        return trained is None or m in trained

    anchors = [a for a in ANCHORS if (experiment != EXP3 or a in ANCHOR_REWARDS) and kept(a)]
    baselines = [m for m in PAPER_METHODS if m != REFERENCE and kept(m)]
    return [*baselines, *anchors, *([REFERENCE] if kept(REFERENCE) else [])], anchors


@dataclass(frozen=True)
class AnchorAnalysis:
    """The anchor tests of one domain.

    Attributes:
        comparisons: experiment -> metric -> the Friedman test of the experiment's family and the
            Nemenyi tests of DROID against each anchor (the family's other post-hoc tests are the
            paper's business and left out).
        tables: experiment -> metric -> the ``[n_blocks, n_methods]`` block table (columns in
            :func:`entrants` order).
        notes: metrics left untested and blocks left out, in words.
        experiment3_valid: Experiment 3's validity check over the domain's seeds (``None``
            without Experiment 3): where it fails, Experiment 3's verdicts are shown, not counted.
        trained: the methods the domain's units trained, where it names them (``None``: every
            paper method and anchor).
    """

    comparisons: dict[str, dict[str, MetricComparison]]
    tables: dict[str, dict]
    notes: list[str]
    experiment3_valid: bool | None
    trained: tuple[str, ...] | None = None

    def entrants(self, experiment: str) -> tuple[list[str], list[str]]:
        """:func:`entrants` of one experiment, of the methods trained."""
        return entrants(experiment, self.trained)

    def verdicts(self) -> list[dict]:
        """DROID against each anchor, per experiment and metric: ``experiment``, ``method``,
        ``metric``, ``verdict`` ("win" / "tie" / "loss") and ``counted``."""
        out = []
        for experiment, comps in self.comparisons.items():
            for anchor in self.entrants(experiment)[1]:
                for metric, c in comps.items():
                    out.append({"experiment": experiment, "method": anchor, "metric": metric,
                                "verdict": verdict(c, LABEL[anchor]),
                                "counted": not (experiment == EXP3
                                                and self.experiment3_valid is False)})
        return out


def analyse_anchors(
    domain: str, stats: DomainAnalysis, config: ProtocolConfig
) -> AnchorAnalysis:
    """The anchor tests of ``domain`` from its analysis (``stats``: what
    :func:`~droid_rl.protocol.analysis.analyse` returns, whose pooled records hold the
    anchors')."""
    comparisons, tables, notes = {}, {}, []
    trained = get_domain(domain).chosen_methods(config)
    for experiment in config.experiments_of(domain):
        family, anchors = entrants(experiment, trained)
        if not family:  # e.g. Experiment 3 of a data set whose --methods are BC alone
            continue
        comps, tabs, why = compare(stats.records, domain, experiment, family)
        keep = [LABEL[a] for a in anchors]
        comparisons[experiment] = {
            m: dataclasses.replace(c, posthoc={k: c.posthoc[k] for k in keep})
            for m, c in comps.items()
        }
        tables[experiment] = tabs
        notes += [f"{EXPERIMENTS[experiment]}: {n}" for n in why]
    return AnchorAnalysis(comparisons, tables, notes, stats.experiment3_valid, trained)


def anchor_results(results: dict, analyses: dict[str, AnchorAnalysis]) -> dict:
    """results.json with the anchors: their records move from ``records`` into ``anchors``
    (so that every other entry is what a sweep without them writes), beside the anchor tests
    per domain, experiment and metric and DROID's verdicts against each anchor."""
    names = set(ANCHORS)
    first = next(iter(analyses.values()))  # the domains' families are alike unless one chose
    out = dict(results)
    out["records"] = [r for r in results["records"] if r["method"] not in names]
    out["anchors"] = {
        "methods": [a for a in ANCHORS if first.trained is None or a in first.trained],
        "entrants": {e: first.entrants(e)[0] for e in results["experiments"]},
        "comparisons": {
            d: {e: {m: comparison_data(c) for m, c in comps.items()}
                for e, comps in a.comparisons.items()}
            for d, a in analyses.items()
        },
        "verdicts": {d: a.verdicts() for d, a in analyses.items()},
        "records": [r for r in results["records"] if r["method"] in names],
    }
    return out


def _means_lines(domain: str, a: AnchorAnalysis, experiment: str) -> list[str]:
    """Mean ± s.e.m. of every entrant of one experiment's anchor test (best mean in bold)."""
    return means_rows(get_domain(domain), a.tables[experiment], a.entrants(experiment)[0])


def anchors_section(analyses: dict[str, AnchorAnalysis], config: ProtocolConfig) -> list[str]:
    """The report's "Anchors" section: per domain the anchor tests (APA table), DROID's
    win / tie / loss against each anchor and the means of every entrant."""
    lines = [
        "## Anchors",
        "",
        ("What a researcher would try instead of an IRL method (docs/method.md#anchors): "
         "behavioural cloning per demonstrator (BC) and on pooled data (BC Pooled), and offline "
         "IQ-Learn per demonstrator, trained on the same data, iterations, learning rate, batch "
         "size and networks as every method. Each experiment's Friedman test takes the paper's "
         "four methods and the anchors of that experiment (IQ-Learn alone in Experiment 3, "
         "through its reward; BC has no reward); the Nemenyi tests shown are DROID's against "
         "each anchor (α = 0.05). These tests are apart from the paper's: its tables and "
         "win / tie / loss counts above do not include the anchors."),
        "",
    ]
    for domain, a in analyses.items():
        d = get_domain(domain)
        lines += [f"### Anchors ({d.label})", ""]
        shown = {EXPERIMENTS[e]: {METRIC_LABEL[m]: c for m, c in comps.items()}
                 for e, comps in a.comparisons.items() if comps}
        if shown:
            lines += [apa_table(shown, title=f"{d.label}: DROID vs the anchors"), ""]
        verdicts = a.verdicts()
        if verdicts:  # none where DROID was not trained
            lines += [
                "| Experiment | DROID vs | wins | ties | losses |",
                "|:---|:---|---:|---:|---:|",
            ]
        for experiment in a.comparisons:
            for anchor in a.entrants(experiment)[1]:
                mine = [v for v in verdicts
                        if v["experiment"] == experiment and v["method"] == anchor]
                if not mine:
                    continue
                count = wtl_counts(mine)
                lines.append(f"| {EXPERIMENTS[experiment]} | {LABEL[anchor]} | "
                             + " | ".join(count) + " |")
        if verdicts:
            lines.append("")
        for experiment in a.comparisons:
            lines += [f"Means ± s.e.m. of the anchor test's entrants, {EXPERIMENTS[experiment]}:",
                      ""]
            lines += _means_lines(domain, a, experiment) + [""]
        if a.notes:
            lines += ["Notes: " + "; ".join(a.notes) + ".", ""]
    return lines
