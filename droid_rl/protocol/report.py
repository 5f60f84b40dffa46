"""A finished sweep's outputs (docs/protocol.md): ``results.json`` (every metric of every
demonstration, method, experiment, domain and seed), ``report.md`` (tables and a plain-words
summary generated from the statistics), ``tables.tex`` and ``timings.json``. The report's sections
on the run's own checks (Experiment 3's validity, headroom, assumptions, the reward posterior) are
in :mod:`droid_rl.protocol.report_checks`."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from droid_rl.methods import ABLATIONS, PAPER_METHODS
from droid_rl.protocol.analysis import verdict
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import (
    CEILING,
    EXP1,
    EXP2,
    EXP3,
    EXPERIMENTS,
    LABEL,
    METRIC_LABEL,
    REFERENCE,
    REFERENCE_ROWS,
    TRUE_REWARD,
)
from droid_rl.protocol.report_checks import (
    assumption_lines,
    headroom_lines,
    posterior_lines,
    validity_lines,
)
from droid_rl.protocol.report_format import fmt, means_rows, num, wtl_counts
from droid_rl.protocol.results import DomainAnalysis
from droid_rl.stats import apa_table

__all__ = [
    "droid_verdicts",
    "glance_lines",
    "latex_tables",
    "means_table",
    "render_report",
    "results_of",
    "summary_lines",
]


def results_of(
    config: ProtocolConfig, runs: dict, stats: dict[str, DomainAnalysis]
) -> dict:
    """``results.json``: the config, the experiments and metrics, every record, the reward
    recovery and the heterogeneity tests. Timings live apart (``timings.json``), so that two runs
    with the same seed write identical bytes."""
    records = [r for d in config.domains for run in runs[d] for r in run.records]
    recovery = [r for d in config.domains for run in runs[d] for r in run.recovery]
    posterior = [p for d in config.domains for p in stats[d].posterior]
    # units kept from before the posterior diagnostic was recorded have none: their results.json
    # stays as it was written
    extra = {"posterior_diagnostic": posterior} if posterior else {}
    # a domain that cannot compute some results names them (none for CartPole and Mars, whose
    # results.json stays as it was)
    missing = {d: [dataclasses.asdict(n) for n in get_domain(d).capabilities(config).not_computable]
               for d in config.domains}
    if any(missing.values()):
        extra["not_computable"] = missing
    run = {e for d in config.domains for e in config.experiments_of(d)}
    return {
        "config": config.as_dict(),
        "experiments": {e: EXPERIMENTS[e] for e in config.experiments() if e in run},
        "metrics": {
            d: {
                m: {"label": METRIC_LABEL[m], "higher_is_better": get_domain(d).higher_is_better[m]}
                for m in get_domain(d).metrics
            }
            for d in config.domains
        },
        "experiment3_validity": {
            d: {str(seed): check for seed, check in st.validity.items()}
            for d, st in stats.items()
        },
        "experiment3_pool": {
            d: dataclasses.asdict(st.experiment3_pool)
            for d, st in stats.items()
            if st.experiment3_pool is not None
        },
        "headroom": {d: st.headroom for d, st in stats.items()},
        "records": records,
        "reward_recovery": recovery,
        "heterogeneity": {
            d: {
                "labels": list(st.heterogeneity.labels),
                "p_adjusted": st.heterogeneity.p_adjusted.to_numpy().tolist(),
                "p_raw": st.heterogeneity.p_raw.to_numpy().tolist(),
                "statistic": st.heterogeneity.statistic.to_numpy().tolist(),
            }
            for d, st in stats.items()
        },
        **extra,
    }


def means_table(
    stats: DomainAnalysis, domain: str, experiment: str, kind: str, methods: list[str]
) -> list[str]:
    """Mean ± s.e.m. per method and metric (best mean in bold), like supplement Tables 4-5: one
    experiment's block tables of ``kind`` ("paper", "ablation"), a row per method."""
    rows = means_rows(get_domain(domain), stats.tables[(experiment, kind)], methods)
    return rows + reference_lines(stats, domain, experiment)


def reference_lines(stats: DomainAnalysis, domain: str, experiment: str) -> list[str]:
    """The reference rows of one experiment's means table (mean ± s.e.m. over the same
    demonstrations; in italics: they are not entrants of the tests)."""
    d = get_domain(domain)
    lines = []
    for ref in REFERENCE_ROWS:
        cells = []
        for metric in d.metrics:
            v = np.asarray(
                [
                    r["value"]
                    for r in stats.records
                    if r["experiment"] == experiment and r["method"] == ref
                    and r["metric"] == metric
                ],
                dtype=float,
            )
            v = v[np.isfinite(v)]
            sem = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0
            cells.append(f"{num(v.mean())} ± {num(sem)}" if len(v) else "—")
        if any(c != "—" for c in cells):
            lines.append(f"| *{LABEL[ref]}* | " + " | ".join(cells) + " |")
    return lines


def droid_verdicts(domain: str, stats: DomainAnalysis) -> list[dict]:
    """Every comparison of DROID in one domain's tests, in the report's order: the paper
    methods in every experiment, then the ablations in Experiments 1-2. Each is a dict with
    ``experiment``, ``method``, ``metric``, ``verdict`` ("win" / "tie" / "loss",
    :func:`~droid_rl.protocol.analysis.verdict`) and ``counted`` (False for an Experiment 3 whose
    validity check failed: shown, not counted)."""
    d = get_domain(domain)
    excluded = stats.experiment3_valid is False
    out = []
    for kind, methods, experiments in (
        ("paper", PAPER_METHODS, list(EXPERIMENTS)),
        ("ablation", ABLATIONS, [EXP1, EXP2]),
    ):
        for experiment in experiments:
            comps = getattr(stats, kind).get(experiment)
            if not comps:
                continue
            for m in (m for m in methods if m != REFERENCE):
                for metric in d.metrics:
                    # a method the domain did not train has no test
                    if metric in comps and LABEL[m] in comps[metric].posthoc:
                        out.append({"experiment": experiment, "method": m, "metric": metric,
                                    "verdict": verdict(comps[metric], LABEL[m]),
                                    "counted": not (excluded and experiment == EXP3)})
    return out


def glance_lines(stats: dict[str, DomainAnalysis]) -> list[str]:
    """The results at a glance: per domain and experiment, DROID's wins, ties and losses (every
    comparison of :func:`droid_verdicts`) and the ceiling and floor: on how many metrics the
    demonstrators' own policies are significantly better than uniform random, and the median
    share of that gap DROID closes on those metrics."""
    lines = [
        "## Results at a glance",
        "",
        "| Domain | Experiment | wins | ties | losses | ceiling > floor | DROID's share of the gap |",
        "|:---|:---|---:|---:|---:|---:|---:|",
    ]
    rows = 0
    for domain, st in stats.items():
        d = get_domain(domain)
        verdicts = droid_verdicts(domain, st)
        rows += bool(verdicts)
        for experiment in EXPERIMENTS:
            mine = [v for v in verdicts if v["experiment"] == experiment]
            if not mine:
                continue
            count = wtl_counts(mine)
            head = st.headroom.get(experiment, {})
            separating = [h for h in head.values() if h["separates"]]
            gaps = [h["gap_closed"].get("droid", float("nan")) for h in separating]
            gaps = [g for g in gaps if np.isfinite(g)]
            share = fmt(float(np.median(gaps)), 2) if gaps else "—"
            # no ceiling row (a user's data set): no headroom to state
            ceiling = f"{len(separating)} of {len(head)} metrics" if head else "—"
            lines.append(
                f"| {d.label} | {EXPERIMENTS[experiment]} | " + " | ".join(count)
                + f" | {ceiling} | {share} |"
            )
    if not rows:  # DROID was not trained (a data set's --methods): nothing to count
        return []
    lines += [
        "",
        ("wins / ties / losses: DROID against the baselines (and, on Experiments 1-2 where they "
        "ran, the ablations) on every metric; win or loss is a significant Nemenyi test after a "
        "significant Friedman test, α = 0.05; *invalid*: fewer than two thirds of the seeds pass "
        "Experiment 3's validity check, so it is not counted. "
        "ceiling > floor: the metrics on which the demonstrators' own policies "
        "are significantly better than uniform random; DROID's share of the gap: the median over "
        "those metrics of (DROID − floor) / (ceiling − floor)."),
        "",
    ]
    return lines


def summary_lines(domain: str, stats: DomainAnalysis) -> list[str]:
    """The plain-words summary of one domain, generated from the tests: a win / tie / loss grid
    and the list of every significant win and loss."""
    d = get_domain(domain)
    het = stats.heterogeneity
    n_pairs = len(het.labels) * (len(het.labels) - 1) // 2
    n_sig = int(np.triu(het.significant.to_numpy(), 1).sum())
    lines = [
        f"**{d.label}.** Heterogeneity: {n_sig} of {n_pairs} {d.demonstrator_key} pairs differ "
        "significantly (pairwise PERMANOVA, Holm)"
        + (
            " — the demonstrators are heterogeneous."
            if n_sig
            else " — no evidence here that the demonstrators differ."
        ),
        "",
    ]
    verdicts = droid_verdicts(domain, stats)
    if not verdicts:  # DROID was not trained (a data set's --methods)
        return lines + ["No comparisons of DROID: it is not among the methods trained here.", ""]
    lines += [
        "| Experiment | DROID vs | " + " | ".join(METRIC_LABEL[m] for m in d.metrics) + " |",
        "|:---|:---|" + ":---:|" * len(d.metrics),
    ]
    total, wins, losses = {"win": 0, "tie": 0, "loss": 0}, [], []
    excluded = stats.experiment3_valid is False
    rows: dict[tuple[str, str], list[str]] = {}
    for v in verdicts:
        cells = rows.setdefault((v["experiment"], v["method"]), ["—"] * len(d.metrics))
        col = d.metrics.index(v["metric"])
        if not v["counted"]:
            cells[col] = f"({v['verdict']}: invalid)"
            continue
        total[v["verdict"]] += 1
        where = f"{METRIC_LABEL[v['metric']]} ({EXPERIMENTS[v['experiment']]}, vs {LABEL[v['method']]})"
        (wins if v["verdict"] == "win" else losses if v["verdict"] == "loss" else []).append(where)
        cells[col] = {"win": "win", "tie": "tie", "loss": "**loss**"}[v["verdict"]]
    for (experiment, m), cells in rows.items():
        lines.append(f"| {EXPERIMENTS[experiment]} | {LABEL[m]} | " + " | ".join(cells) + " |")
    lines += [
        "",
        (
            f"DROID wins {total['win']}, ties {total['tie']} and loses {total['loss']} of "
            f"{sum(total.values())} comparisons (win / loss: significant Nemenyi test after a "
            "significant Friedman test, in DROID's favour / against it; tie: either test not "
            "significant)."
        ),
    ]
    if excluded:
        lines.append(
            f"Experiment 3 is invalid on {d.label} (fewer than two thirds of its seeds pass the "
            "validity check), so its comparisons are left out of these counts."
        )
    lines.append("Significantly better: " + ("; ".join(wins) if wins else "nowhere") + ".")
    lines.append("Significantly worse: " + ("; ".join(losses) if losses else "nowhere") + ".")
    if n_sig and total["win"] <= total["loss"]:
        lines.append(
            "DROID does not beat the other methods here although the demonstrators are "
            "heterogeneous; docs/protocol.md discusses what limits this run."
        )
    return lines + [""]


def _apa(comparisons: dict, **kwargs) -> str:
    """An APA table of ``experiment -> metric -> comparison`` with the report's labels."""
    return apa_table(
        {
            EXPERIMENTS[e]: {METRIC_LABEL[m]: c for m, c in v.items()}
            for e, v in comparisons.items()
            if v
        },
        **kwargs,
    )


def domain_section(
    domain: str, stats: DomainAnalysis, recovery: list[dict], config: ProtocolConfig
) -> list[str]:
    """One domain's part of the report: its tests' tables, per-experiment means, assumption
    checks, heterogeneity and reward recovery."""
    d = get_domain(domain)
    able, experiments = d.capabilities(config), config.experiments_of(domain)
    paper = config.paper_methods_of(domain)
    lines = [f"## {d.label}", ""]
    if able.not_computable:
        lines += ["Not computable here, and why:", ""]
        lines += [f"- {n.what}: {n.reason}" for n in able.not_computable] + [""]
    paper_results = {e: stats.paper[e] for e in experiments if stats.paper[e]}
    if paper_results:
        lines += [
            _apa(paper_results, title=f"{d.label}: DROID vs baselines (cf. supplement Tables 2-3)"),
            "",
        ]
    for experiment in experiments if paper else []:  # none where only anchors were chosen
        lines += [f"Means ± s.e.m., {EXPERIMENTS[experiment]}:", ""]
        lines += means_table(stats, domain, experiment, "paper", paper) + [""]
    exp3 = [r for r in stats.records if r["experiment"] == EXP3 and r["method"] == TRUE_REWARD]
    if exp3:
        # the built-in domains' wording as it was; a user's data names its own reward
        reward = ("*true* reward" if d.reference_reward_name == "true reward"
                  else f"*{d.reference_reward_name}*")
        lines += [
            f"Reference (not tested): CQL on the {reward} of each demonstrator, held-out: "
            + ", ".join(
                f"{METRIC_LABEL[m]} {np.mean([r['value'] for r in exp3 if r['metric'] == m]):.3f}"
                for m in d.metrics
            )
            + ".",
            "",
        ]
    if stats.ablation:
        lines += [
            _apa(
                stats.ablation,
                title=f"{d.label}: DROID vs ablations (cf. supplement Tables 4-5)",
                first_column="Ablation",
            ),
            "",
        ]
        for experiment in (EXP1, EXP2):
            lines += [
                f"Ablation means ± s.e.m., {EXPERIMENTS[experiment]} (bold: best; cf. Tables 4-5):",
                "",
            ]
            lines += means_table(stats, domain, experiment, "ablation", [*ABLATIONS, REFERENCE]) + [
                ""
            ]
    if stats.notes:
        lines += ["Notes: " + "; ".join(stats.notes) + ".", ""]
    if CEILING in able.references:
        lines += headroom_lines(d, stats, experiments)
    lines += assumption_lines(d, stats) + _heterogeneity(d, stats.heterogeneity)
    if able.reward_recovery:
        lines += _recovery(d, recovery, config)
    lines += posterior_lines(d, stats.posterior, config)
    return lines + d.report_lines(stats, config)


def _heterogeneity(d, het) -> list[str]:
    who = d.demonstrator_key
    lines = [
        f"### Heterogeneity ({d.label})",
        "",
        (
            f"Pairwise PERMANOVA ({het.permutations} permutations, Euclidean distance on "
            f"standardised {d.feature_description}) between {who}s over "
            f"{d.heterogeneity_scope}; Holm-adjusted p-values (* < {het.alpha:g})."
        ),
        "",
        f"| {who} | " + " | ".join(het.labels) + " |",
        "|---|" + "---:|" * len(het.labels),
    ]
    p = het.p_adjusted.to_numpy()
    for i, a in enumerate(het.labels):
        lines.append(
            f"| {a} | "
            + " | ".join(
                "—" if i == j else f"{p[i, j]:.3f}" + ("*" if p[i, j] < het.alpha else "")
                for j in range(len(het.labels))
            )
            + " |"
        )
    return lines + [""]


def _recovery(d, recovery: list[dict], config: ProtocolConfig) -> list[str]:
    lines = [
        f"### Reward recovery ({d.label})",
        "",
        (
            "Pearson r between learned (posterior mean) and true rewards at every action of the "
            "held-out states; mean over seeds (± s.d. over seeds where there are several)."
        ),
        "",
        f"| Method | mean over {d.demonstrator_key}s | task part |",
        "|:---|---:|---:|",
    ]
    for m in config.methods_of(d.name):
        rows = [r for r in recovery if r["domain"] == d.name and r["method"] == m]
        per_seed = [
            np.nanmean([r["value"] for r in rows if r["seed"] == s and r["demonstrator"] != "task"])
            for s in config.seeds
        ]
        task = [r["value"] for r in rows if r["demonstrator"] == "task"]
        spread = f" ± {np.std(per_seed, ddof=1):.3f}" if len(per_seed) > 1 else ""
        lines.append(
            f"| {LABEL[m]} | {fmt(float(np.mean(per_seed)))}{spread} | "
            f"{fmt(float(np.nanmean(task))) if task else 'n/a'} |"
        )
    return lines + [""]


def render_report(
    stats: dict[str, DomainAnalysis],
    recovery: list[dict],
    config: ProtocolConfig,
    seconds: dict,
    figures: list[str],
    cached: int = 0,
    sections: Sequence[str] = (),
) -> str:
    """``report.md``: the run's mode, sizes and times, the summary, one section per domain, the
    lines of ``sections`` (e.g. the anchors', :mod:`droid_rl.protocol.anchors`) and the figures.
    ``seconds``: per domain the job time, per stage this run's wall time, ``total``."""
    # a domain's job time is stored with each job, so it can far exceed this run's wall time when
    # the jobs were read back; the two are stated apart so that the line does not read as a
    # contradiction
    domains = [k for k in seconds if k in config.domains]
    stages = [k for k in seconds if k not in domains and k != "total"]
    reused = (
        f" {cached} jobs were read from the cache; their times are those measured when they ran."
        if cached
        else ""
    )
    sizes = ", ".join(
        f"`{k}={v}`" for k, v in config.as_dict().items() if k not in ("quick", "seeds")
    )
    lines = [
        "# DROID benchmark: the paper's protocol",
        "",
        f"Mode: {config.mode()}; seeds {list(config.seeds)}. "
        f"This run: {seconds['total']:.0f} s wall time "
        f"({', '.join(f'{k} {seconds[k]:.0f} s' for k in stages)}). "
        f"Job time: {', '.join(f'{k} {seconds[k]:.0f} s' for k in domains)}." + reused,
        "",
        "Sizes: " + sizes,
        "",
        "Blocks are (seed, demonstration) pairs: the seeds' demonstrations are pooled into one "
        "Friedman test per experiment and metric (Experiment 3: the seeds whose validity check "
        "passes). "
        + (
            "Experiment 3 scores, for each held-out demonstration, the CQL policy trained on its "
            "own demonstrator's learned reward."
            if any(EXP3 in config.experiments_of(d) for d in config.domains)
            else "Experiment 3 was not run (--no-cql)."
            if not config.runs_experiment3
            else "Experiment 3 was not run: its domain cannot (see \"Not computable\" below)."
        ),
        "",
    ]
    lines += validity_lines(stats)  # first: it says whether Experiment 3 counts at all
    lines += glance_lines(stats)
    lines += ["## Summary (generated from the tests, α = 0.05)", ""]
    for domain, st in stats.items():
        lines += summary_lines(domain, st)
    for domain, st in stats.items():
        lines += domain_section(domain, st, recovery, config)
    lines += list(sections)
    lines += (
        ["## Figures", ""] + [f"![{Path(f).stem}](figures/{Path(f).name})" for f in figures] + [""]
    )
    return "\n".join(lines)


def latex_tables(stats: dict[str, DomainAnalysis]) -> str:
    """``tables.tex``: the APA tables of every domain and kind, as LaTeX."""
    return "\n".join(
        _apa(getattr(st, kind), fmt="latex", title=f"{get_domain(d).label} ({kind})")
        for d, st in stats.items()
        for kind in ("paper", "ablation")
        if any(getattr(st, kind).values())
    )


def write_outputs(out: Path, results: dict, timings: dict, report: str, latex: str) -> None:
    """results.json, timings.json, report.md and tables.tex into ``out``."""
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "timings.json").write_text(json.dumps(timings, indent=1))
    (out / "report.md").write_text(report)
    (out / "tables.tex").write_text(latex)
