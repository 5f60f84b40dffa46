"""The statistics of a finished sweep (docs/protocol.md, supplement §3): per domain, the Friedman
test per experiment and metric with (seed, demonstration) blocks, the Nemenyi post-hoc test of
DROID against each baseline and each ablation, Shapiro-Wilk and Levene checks, and the pairwise
PERMANOVA of the demonstrators' heterogeneity; beside the tests, Experiment 3's validity check
per seed (Experiment 3 pools the seeds that pass it, :func:`experiment3_pool`) and the headroom of
every metric between the reference rows (ceiling and floor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from droid_rl.errors import DroidInputError
from droid_rl.methods import PAPER_METHODS
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import (
    CEILING,
    EXP1,
    EXP2,
    EXP3,
    EXPERIMENTS,
    FLOOR,
    LABEL,
    METRIC_LABEL,
    NEGATED_REWARD,
    REFERENCE,
    TRUE_REWARD,
)
from droid_rl.protocol.results import DomainAnalysis, UnitOutput
from droid_rl.stats import (
    compare_methods,
    homoscedasticity,
    normality,
)
from droid_rl.stats.headroom import gap_closed, separates

__all__ = [
    "Experiment3Pool",
    "analyse",
    "assumption_rows",
    "block_table",
    "compare",
    "comparison_data",
    "comparison_rows",
    "experiment3_pool",
    "headroom",
    "metric_means",
    "validity",
    "verdict",
]


def block_table(
    records: list[dict], domain: str, experiment: str, metric: str, methods: list[str]
) -> tuple[np.ndarray, int]:
    """``[n_blocks, n_methods]`` table of one metric, a block per ``(seed, demonstration)`` that
    every method has a finite value for; the number of blocks dropped for a non-finite value."""
    cell = {
        (r["seed"], r["demonstration"], r["method"]): r["value"]
        for r in records
        if r["domain"] == domain and r["experiment"] == experiment and r["metric"] == metric
    }
    blocks = sorted({(s, d) for s, d, _ in cell})
    rows = [[cell.get((s, d, m), np.nan) for m in methods] for s, d in blocks]
    table = np.asarray(rows, dtype=float).reshape(len(blocks), len(methods))
    keep = np.isfinite(table).all(axis=1)
    return table[keep], int((~keep).sum())


def compare(
    records, domain: str, experiment: str, methods: list[str]
) -> tuple[dict, dict, list[str]]:
    """Friedman + Nemenyi (DROID vs each other method) per metric of one experiment.

    Returns ``(comparisons, tables, notes)``: metric -> MetricComparison (a metric whose test is
    undefined — fewer than 3 blocks, or every block tied — is left out and explained in
    ``notes``), metric -> its block table, and the notes.
    """
    d = get_domain(domain)
    comparisons, tables, notes = {}, {}, []
    for metric in d.metrics:
        table, dropped = block_table(records, domain, experiment, metric, methods)
        tables[metric] = table
        if REFERENCE not in methods:  # DROID not trained (a data set's --methods): no tests,
            continue                   # as its capabilities say
        if dropped:
            notes.append(
                f"{METRIC_LABEL[metric]}: {dropped} block(s) with a non-finite value left out"
            )
        try:
            comparisons[metric] = compare_methods(
                table,
                [LABEL[m] for m in methods],
                reference=LABEL[REFERENCE],
                higher_is_better=d.higher_is_better[metric],
            )
        except DroidInputError as err:
            notes.append(f"{METRIC_LABEL[metric]}: not tested ({err})")
    return comparisons, tables, notes


def verdict(comparison, baseline_label: str) -> str:
    """'win' / 'tie' / 'loss' of DROID against one baseline: significant post-hoc test after a
    significant Friedman test, in DROID's favour or not; everything else is a tie."""
    post = comparison.posthoc[baseline_label]
    if not (comparison.friedman.significant and post.significant):
        return "tie"
    return "win" if post.statistic > 0 else "loss"


def comparison_data(c) -> dict:
    """One metric's Friedman test and Nemenyi tests (a :class:`~droid_rl.stats.MetricComparison`)
    as results.json holds them: blocks, statistic, p-value, degrees of freedom, mean ranks and each
    post-hoc test with the reference's verdict."""
    return {
        "n_blocks": c.friedman.n_blocks,
        "friedman": {"statistic": c.friedman.statistic, "p_value": c.friedman.p_value,
                     "dof": c.friedman.dof, "significant": c.friedman.significant},
        "mean_ranks": dict(c.friedman.mean_ranks),
        "posthoc": {b: {"statistic": p.statistic, "p_value": p.p_value,
                        "significant": p.significant, "verdict": verdict(c, b)}
                    for b, p in c.posthoc.items()},
    }


def assumption_rows(tables: dict, methods: list[str]) -> list[dict]:
    """Shapiro-Wilk per method sample and Levene across methods, for each metric's block table."""
    out = []
    for metric, table in tables.items():
        if len(table) < 3:
            continue
        shapiro = []
        for j in range(table.shape[1]):
            try:
                shapiro.append(normality(table[:, j]))
            except DroidInputError:  # a constant sample: Shapiro-Wilk is undefined
                pass
        try:
            levene = homoscedasticity(list(table.T))
        except DroidInputError:
            levene = None
        out.append(
            {
                "metric": metric,
                "n_samples": len(shapiro),
                "non_normal": sum(c.rejected for c in shapiro),
                "min_shapiro_p": min((c.p_value for c in shapiro), default=float("nan")),
                "levene_p": levene.p_value if levene else float("nan"),
                "levene_rejected": bool(levene and levene.rejected),
            }
        )
    return out


def validity(records: list[dict], domain: str, seeds) -> dict[int, dict]:
    """Experiment 3's validity check per seed (:meth:`Domain.validity`): CQL on the true reward
    against CQL on its negation, on the held-out demonstrations."""
    d = get_domain(domain)
    _, criterion_metric = d.validity_criterion
    out = {}
    for seed in seeds:
        def values(method: str, metric: str, seed=seed) -> dict:
            return {
                r["demonstration"]: r["value"]
                for r in records
                if r["domain"] == domain and r["seed"] == seed and r["experiment"] == EXP3
                and r["method"] == method and r["metric"] == metric
            }

        out[seed] = d.validity(
            values(TRUE_REWARD, d.return_metric),
            values(NEGATED_REWARD, d.return_metric),
            values(TRUE_REWARD, criterion_metric),
        )
    return out


@dataclass(frozen=True)
class Experiment3Pool:
    """Which seeds one domain's Experiment 3 pools, and whether it counts.

    Attributes:
        seeds: the seeds pooled into Experiment 3's tests: those whose validity check passes (every
            seed when none passes: its comparisons are then only shown).
        left_out: the seeds whose validity check fails.
        counts: Experiment 3 enters the win / tie / loss counts: at least two thirds of the seeds
            (rounded up: 2 of 3, 1 of 1) pass.
    """

    seeds: tuple[int, ...]
    left_out: tuple[int, ...]
    counts: bool


def experiment3_pool(checks: dict[int, dict]) -> Experiment3Pool:
    """Experiment 3's pooling rule (docs/protocol.md, Experiment 3's validity check) from the
    validity check of each seed (:func:`validity`): pool the seeds that pass; count the experiment
    when they are at least two thirds of the seeds run, rounded up, so that a majority of the
    seeds, and at least two of them wherever two or more ran, stand behind its tests."""
    valid = tuple(s for s, c in checks.items() if c["valid"])
    left_out = tuple(s for s in checks if s not in valid)
    needed = -(-2 * len(checks) // 3)  # ceil(2 n / 3) in integers
    return Experiment3Pool(seeds=valid or tuple(checks), left_out=left_out,
                           counts=bool(valid) and len(valid) >= needed)


def headroom(records: list[dict], domain: str, experiment: str, methods: list[str]) -> dict:
    """Per metric of one experiment: whether the ceiling is significantly better than the floor
    (:func:`droid_rl.stats.headroom.separates`, over the (seed, demonstration) blocks) and the
    share of the floor-to-ceiling gap each of ``methods`` closes (means over the blocks it shares
    with both reference rows)."""
    d = get_domain(domain)
    out = {}
    for metric in d.metrics:
        table, _ = block_table(records, domain, experiment, metric, [CEILING, FLOOR])
        if len(table) == 0:
            continue
        row = separates(table[:, 0], table[:, 1], higher_is_better=d.higher_is_better[metric])
        row["n"] = len(table)
        gaps = {}
        for m in methods:
            t, _ = block_table(records, domain, experiment, metric, [m, CEILING, FLOOR])
            if len(t):
                gaps[m] = gap_closed(t[:, 0].mean(), t[:, 1].mean(), t[:, 2].mean())
        row["gap_closed"] = gaps
        out[metric] = row
    return out


def analyse(domain: str, runs: list[UnitOutput], config: ProtocolConfig) -> DomainAnalysis:
    """Every statistic of one domain (:class:`~droid_rl.protocol.results.DomainAnalysis`), from
    the pooled records of its seeds' unit outputs; Experiment 3's tests, means and headroom from
    the seeds :func:`experiment3_pool` pools only."""
    records = [r for run in runs for r in run.records]
    out = {"paper": {}, "ablation": {}, "tables": {}, "notes": [], "assumptions": {}}
    out["validity"], out["experiment3_valid"], out["experiment3_pool"] = {}, None, None
    experiments = config.experiments_of(domain)
    if EXP3 in experiments:
        out["validity"] = validity(records, domain, config.seeds)
        pool = experiment3_pool(out["validity"])
        out["experiment3_pool"], out["experiment3_valid"] = pool, pool.counts
        # Experiment 3's tests, means and headroom read the pooled seeds only
        records = [r for r in records if r["experiment"] != EXP3 or r["seed"] in pool.seeds]
    paper = config.paper_methods_of(domain)
    for experiment in experiments:
        comps, tables, notes = compare(records, domain, experiment, paper)
        out["paper"][experiment], out["tables"][(experiment, "paper")] = comps, tables
        out["notes"] += [f"{EXPERIMENTS[experiment]}: {n}" for n in notes]
        out["assumptions"][experiment] = assumption_rows(tables, paper)
    ablations = [m for m in config.methods_of(domain) if m not in PAPER_METHODS]
    if ablations:
        for experiment in (EXP1, EXP2):
            comps, tables, notes = compare(records, domain, experiment, [*ablations, REFERENCE])
            out["ablation"][experiment], out["tables"][(experiment, "ablation")] = comps, tables
            out["notes"] += [f"ablations, {EXPERIMENTS[experiment]}: {n}" for n in notes]
    ablation_entrants = [m for m in config.methods_of(domain) if m not in PAPER_METHODS]
    out["headroom"] = {
        e: headroom(records, domain, e, paper + (ablation_entrants if e != EXP3 else []))
        for e in experiments
    }
    out["heterogeneity"] = get_domain(domain).heterogeneity(runs, config)
    out["records"] = records
    # a method without a reward posterior (the anchors) logs no diagnostic: its record says nothing
    out["posterior"] = [p for run in runs for p in run.posterior if "reward_log_std" in p]
    return DomainAnalysis(**out)


def metric_means(records: list[dict]) -> list[tuple]:
    """(domain, experiment, method, metric, mean, s.e.m., n) over every seed and demonstration."""
    cells: dict[tuple, list[float]] = {}
    for r in records:
        cells.setdefault((r["domain"], r["experiment"], r["method"], r["metric"]), []).append(
            r["value"]
        )
    out = []
    for key, values in cells.items():
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        sem = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
        out.append((*key, float(v.mean()) if len(v) else float("nan"), sem, len(v)))
    return out


def comparison_rows(stats: dict[str, DomainAnalysis]) -> list[tuple]:
    """The report's DROID-vs tables as rows: Friedman and Nemenyi per domain, kind, experiment,
    metric."""
    rows = []
    for domain, st in stats.items():
        for kind in ("paper", "ablation"):
            for experiment, comps in getattr(st, kind).items():
                for metric, c in comps.items():
                    for baseline, post in c.posthoc.items():
                        rows.append(
                            (
                                domain,
                                kind,
                                experiment,
                                metric,
                                baseline,
                                float(c.friedman.statistic),
                                float(c.friedman.p_value),
                                bool(c.friedman.significant),
                                float(post.statistic),
                                float(post.p_value),
                                bool(post.significant),
                                verdict(c, baseline),
                            )
                        )
    return rows
