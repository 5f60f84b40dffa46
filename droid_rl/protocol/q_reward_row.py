"""Experiment 3's row beyond the paper, "DROID (Q-implied reward)" (docs/protocol.md "Which reward
to hand on"): CQL on DROID's Q-implied reward ``r_Q(s, a, s') = Q(s, a) − γ (1 − d) V(s')``
(docs/method.md, "The Q-implied reward") instead of its reward head's mean, trained and scored
exactly as every other reward of Experiment 3 (the same data, CQL settings, seeds and validity
rule).

It answers a user's question, not the paper's: of the rewards DROID learned, which one should be
handed on to a downstream learner? Its Friedman test takes the paper's four methods, IQ-Learn
where the anchors ran (its reward is its own Q-implied one) and this row; the Nemenyi tests shown
are this row's against DROID's reward head and against IQ-Learn. Its records go into
results.json's ``q_reward_row`` entry, not its ``records``, so the paper's tables and win / tie /
loss counts are exactly what a sweep without it gives.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from droid_rl.errors import DroidInputError
from droid_rl.methods import PAPER_METHODS
from droid_rl.protocol.analysis import block_table, comparison_data, verdict
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import (
    DROID_Q,
    EXP3,
    EXPERIMENTS,
    LABEL,
    METRIC_LABEL,
    REFERENCE,
)
from droid_rl.protocol.report_format import means_rows, wtl_counts
from droid_rl.protocol.results import DomainAnalysis
from droid_rl.stats import MetricComparison, apa_table, compare_methods

__all__ = [
    "DROID_Q",
    "QRewardAnalysis",
    "analyse_q_reward",
    "cql_model_name",
    "q_reward_results",
    "q_reward_runs",
    "q_reward_section",
]

#: the rewards this row is compared with in the report (where they were trained)
OPPONENTS = (REFERENCE, "iq_learn")


def q_reward_runs(config: ProtocolConfig, methods: list[str], n_demonstrators: int) -> list[tuple[str, int]]:
    """The row's downstream runs of one unit, one per demonstrator: with ``q_reward_row``,
    Experiment 3 and DROID among the unit's ``methods``."""
    if not (config.q_reward_row and config.runs_experiment3 and REFERENCE in methods):
        return []
    return [(DROID_Q, i) for i in range(n_demonstrators)]


def cql_model_name(name: str) -> str:
    """The method whose model a downstream run of ``name`` relabels with (this row: DROID's)."""
    return REFERENCE if name == DROID_Q else name


def entrants(trained: list[str]) -> list[str]:
    """The row's Friedman family, of the ``trained`` methods: the paper's methods, IQ-Learn, DROID
    and the row last (the reference of its Nemenyi tests)."""
    return [*(m for m in (*PAPER_METHODS, "iq_learn") if m in trained and m != REFERENCE),
            REFERENCE, DROID_Q]


@dataclass(frozen=True)
class QRewardAnalysis:
    """The row's tests in one domain.

    Attributes:
        family: the methods of its Friedman test (:func:`entrants`), the row last.
        comparisons: metric -> the Friedman test and the Nemenyi tests of the row against DROID's
            reward head and IQ-Learn (where trained).
        tables: metric -> the ``[n_blocks, n_methods]`` block table (columns in ``family`` order).
        notes: metrics left untested, in words.
        experiment3_valid: Experiment 3's validity over the domain's seeds: where it fails, the
            verdicts are shown, not counted.
    """

    family: list[str]
    comparisons: dict[str, MetricComparison]
    tables: dict
    notes: list[str]
    experiment3_valid: bool | None

    def verdicts(self) -> list[dict]:
        """The row against each opponent, per metric: ``method`` (the opponent), ``metric``,
        ``verdict`` (the row's "win" / "tie" / "loss") and ``counted``."""
        return [{"method": o, "metric": metric, "verdict": verdict(c, LABEL[o]),
                 "counted": self.experiment3_valid is not False}
                for o in OPPONENTS if o in self.family for metric, c in self.comparisons.items()]


def analyse_q_reward(domain: str, stats: DomainAnalysis, config: ProtocolConfig,
                     trained: list[str]) -> QRewardAnalysis | None:
    """The row's tests of ``domain`` from its analysis (whose pooled records hold the row's
    Experiment 3 records, from the seeds Experiment 3 pools), or ``None`` where it has none."""
    if not any(r["method"] == DROID_Q for r in stats.records):
        return None
    d = get_domain(domain)
    family = entrants(trained)
    comparisons, tables, notes = {}, {}, []
    for metric in d.metrics:
        table, dropped = block_table(stats.records, domain, EXP3, metric, family)
        tables[metric] = table
        if dropped:
            notes.append(f"{METRIC_LABEL[metric]}: {dropped} block(s) with a non-finite value left out")
        try:
            c = compare_methods(table, [LABEL[m] for m in family], reference=LABEL[DROID_Q],
                                higher_is_better=d.higher_is_better[metric])
        except DroidInputError as err:
            notes.append(f"{METRIC_LABEL[metric]}: not tested ({err})")
            continue
        keep = [LABEL[o] for o in OPPONENTS if o in family]
        comparisons[metric] = dataclasses.replace(c, posthoc={k: c.posthoc[k] for k in keep})
    return QRewardAnalysis(family, comparisons, tables, notes, stats.experiment3_valid)


def q_reward_results(results: dict, analyses: dict[str, QRewardAnalysis]) -> dict:
    """results.json with the row: its records move from ``records`` into ``q_reward_row``, beside
    its tests per domain and metric and its verdicts (every other entry is what a sweep without
    it writes)."""
    out = dict(results)
    out["records"] = [r for r in results["records"] if r["method"] != DROID_Q]
    out["q_reward_row"] = {
        "method": DROID_Q,
        "family": {d: a.family for d, a in analyses.items()},
        "comparisons": {d: {m: comparison_data(c) for m, c in a.comparisons.items()}
                        for d, a in analyses.items()},
        "verdicts": {d: a.verdicts() for d, a in analyses.items()},
        "records": [r for r in results["records"] if r["method"] == DROID_Q],
    }
    return out


def q_reward_section(analyses: dict[str, QRewardAnalysis]) -> list[str]:
    """The report's "Which reward to hand on" section: per domain the row's tests (APA table),
    its verdicts against DROID's head and IQ-Learn, and the means of its family."""
    lines = [
        "## Which reward to hand on: DROID's Q-implied reward (Experiment 3)",
        "",
        ("Beyond the paper: CQL on DROID's Q-implied reward r_Q(s, a, s') = Q(s, a) − γ (1 − d) "
         "V(s') (docs/method.md, \"The Q-implied reward\") instead of its reward head's mean, "
         "trained and scored exactly as every reward of Experiment 3 (the same data, CQL settings "
         "and seeds). The Friedman test takes the paper's four methods, IQ-Learn where the "
         "anchors ran, and this row; the Nemenyi tests shown are the row's against DROID's reward "
         "head and against IQ-Learn (α = 0.05). None of it enters the paper's tables or counts."),
        "",
    ]
    for domain, a in analyses.items():
        d = get_domain(domain)
        lines += [f"### DROID (Q-implied reward), {d.label}", ""]
        if a.comparisons:
            lines += [apa_table({EXPERIMENTS[EXP3]: {METRIC_LABEL[m]: c
                                                     for m, c in a.comparisons.items()}},
                                title=f"{d.label}: DROID (Q-implied reward) vs DROID's head and "
                                      "IQ-Learn"), ""]
        verdicts = a.verdicts()
        if verdicts:
            lines += ["| DROID (Q-implied reward) vs | wins | ties | losses |", "|:---|---:|---:|---:|"]
            for o in OPPONENTS:
                mine = [v for v in verdicts if v["method"] == o]
                if mine:
                    lines.append(f"| {LABEL[o]} | " + " | ".join(wtl_counts(mine)) + " |")
            lines.append("")
        lines += ["Means ± s.e.m. of the family, held-out:", ""]
        lines += means_rows(d, a.tables, a.family) + [""]
        if a.notes:
            lines += ["Notes: " + "; ".join(a.notes) + ".", ""]
    return lines
