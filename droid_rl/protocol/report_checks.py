"""The report's sections on whether a run can tell methods apart, beside its results
(:mod:`droid_rl.protocol.report`): Experiment 3's validity check and the seeds it pools, the
headroom between the ceiling and floor references, the rank tests' assumption checks, and the
reward posterior's diagnostic (docs/protocol.md)."""

from __future__ import annotations

import numpy as np

from droid_rl.methods import PAPER_METHODS
from droid_rl.modules.heads import LOG_STD_BOUND
from droid_rl.objectives.avril import AT_BOUND_MARGIN
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import Domain, get_domain
from droid_rl.protocol.experiments import EXPERIMENTS, LABEL, METRIC_LABEL
from droid_rl.protocol.report_format import fmt, num
from droid_rl.protocol.results import DomainAnalysis

__all__ = ["assumption_lines", "headroom_lines", "posterior_lines", "validity_lines"]


def validity_lines(stats: dict[str, DomainAnalysis]) -> list[str]:
    """The report's first table: Experiment 3's validity check per domain and seed, then which
    seeds each domain's Experiment 3 pools and every seed it leaves out, with that seed's check."""
    rows = [(d, seed, c) for d, st in stats.items() for seed, c in st.validity.items()]
    if not rows:
        return []
    domains = [get_domain(d) for d in dict.fromkeys(d for d, _, _ in rows)]
    # every domain of one report names its reward alike: the built-ins a true reward, a user's
    # data set (which runs alone) its recorded one
    reward, ret = domains[0].reference_reward_name, domains[0].return_name
    goals = " or ".join(d.validity_goal for d in domains)
    lines = [
        "## Experiment 3's validity check",
        "",
        (
            f"CQL on the {reward} against CQL on the negated {reward}, same data and "
            f"settings, scored on the held-out demonstrations. Valid: the {reward}'s policy has "
            f"the significantly higher {ret} (one-sided Wilcoxon signed-rank, α = 0.05) *and* "
            f"{goals}. Where it fails, Experiment 3 cannot tell a reward from its "
            "negation on that seed: Experiment 3 pools only the seeds that pass, and counts for a "
            "domain when at least two thirds of its seeds pass (two of three); otherwise its "
            "comparisons are shown but kept out of the win/tie/loss counts."
        ),
        "",
        (
            f"| Domain | Seed | {ret.capitalize()} ({reward}) | {ret.capitalize()} (negated) | p "
            "| Criterion | Achieved | Valid |"
        ),
        "|:---|---:|---:|---:|---:|:---|---:|:---:|",
    ]
    for d, seed, c in rows:
        lines.append(
            f"| {get_domain(d).label} | {seed} | {num(c['true_return_mean'])} | "
            f"{num(c['negated_return_mean'])} | {c['p_value']:.3g} | {c['criterion']} "
            f"(≥ {c['required']:.2f}) | {fmt(c['achieved'], 2)} | "
            f"{'yes' if c['valid'] else '**no**'} |"
        )
    lines.append("")
    for d, st in stats.items():
        pool = st.experiment3_pool
        if pool is None:
            continue
        seeds = ", ".join(map(str, pool.seeds))
        if not pool.left_out:
            lines.append(f"- {get_domain(d).label}: Experiment 3 pools every seed ({seeds}).")
            continue
        why = "; ".join(_left_out(seed, st.validity[seed], get_domain(d))
                        for seed in pool.left_out)
        verdict_text = ("counts" if pool.counts else
                        "does not count (fewer than two thirds of the seeds pass)")
        pooled = f"pools seeds {seeds}" if pool.seeds != tuple(st.validity) else (
            f"pools every seed ({seeds}) for display only")
        lines.append(f"- {get_domain(d).label}: Experiment 3 {pooled} and {verdict_text}; "
                     f"left out: {why}.")
    return lines + [""]


def _left_out(seed: int, c: dict, domain: Domain) -> str:
    """One left-out seed and its check's figures: which part failed."""
    failed = []
    if not c["significant"]:
        failed.append(f"the {domain.reference_reward_name}'s policy is not significantly better "
                      f"(p {c['p_value']:.3g})")
    if not c["absolute_ok"]:
        failed.append(f"{c['criterion']} {fmt(c['achieved'], 2)}, short of {c['required']:.2f}")
    return (f"seed {seed} ({domain.return_name} {num(c['true_return_mean'])} against "
            f"{num(c['negated_return_mean'])} for the negated reward, p {c['p_value']:.3g}; "
            + ", ".join(failed) + ")")


def headroom_lines(d, stats: DomainAnalysis, experiments: list[str]) -> list[str]:
    """Per experiment and metric: ceiling, floor, whether they separate, and the gap each paper
    method closes."""
    lines = [
        f"### Headroom ({d.label})",
        "",
        (
            "Share of the floor-to-ceiling gap each method closes, (method − floor) / (ceiling − "
            "floor) of the means: 0 is the uniform-random floor, 1 the demonstrators' own "
            "soft-optimal policies. A metric is *too close to separate methods* when the ceiling "
            "is not significantly better than the floor on it (one-sided paired Wilcoxon, "
            "α = 0.05): every method lies between the two, so its rank tests there have nothing "
            "to find."
        ),
        "",
        "| Experiment | Metric | Ceiling | Floor | p | "
        + " | ".join(LABEL[m] for m in PAPER_METHODS)
        + " |",
        "|:---|:---|---:|---:|---:|" + "---:|" * len(PAPER_METHODS),
    ]
    close = []
    for experiment in experiments:
        for metric, h in stats.headroom.get(experiment, {}).items():
            gaps = " | ".join(fmt(h["gap_closed"].get(m, float("nan")), 2) for m in PAPER_METHODS)
            flag = "" if h["separates"] else " (too close)"
            lines.append(
                f"| {EXPERIMENTS[experiment]} | {METRIC_LABEL[metric]}{flag} | {num(h['ceiling'])} "
                f"| {num(h['floor'])} | {h['p_value']:.3g} | {gaps} |"
            )
            if not h["separates"]:
                close.append(f"{METRIC_LABEL[metric]} ({EXPERIMENTS[experiment]})")
    lines += [
        "",
        "Too close to separate methods: " + ("; ".join(close) if close else "none") + ".",
        "",
    ]
    return lines


def assumption_lines(d, stats: DomainAnalysis) -> list[str]:
    """Shapiro-Wilk and Levene on the paper methods' samples, per experiment and metric: whether
    the parametric tests' assumptions hold (they need not: the tests are non-parametric)."""
    lines = [
        f"### Assumption checks ({d.label}, paper methods)",
        "",
        "| Experiment | Metric | Shapiro–Wilk: non-normal samples | min p | Levene p |",
        "|:---|:---|---:|---:|---:|",
    ]
    n_tests = n_nonnormal = n_lev = n_lev_rej = 0
    for experiment, rows in stats.assumptions.items():
        for r in rows:
            n_tests += r["n_samples"]
            n_nonnormal += r["non_normal"]
            n_lev += int(np.isfinite(r["levene_p"]))
            n_lev_rej += int(r["levene_rejected"])
            lines.append(
                f"| {EXPERIMENTS[experiment]} | {METRIC_LABEL[r['metric']]} | "
                f"{r['non_normal']} / {r['n_samples']} | {fmt(r['min_shapiro_p'], 4)} | "
                f"{fmt(r['levene_p'], 4)} |"
            )
    lines += [
        "",
        f"Shapiro–Wilk rejects normality for {n_nonnormal} of {n_tests} method samples and "
        f"Levene rejects equal variances for {n_lev_rej} of {n_lev} metric families"
        + (
            ": the parametric ANOVA assumptions do not hold throughout, hence the "
            "non-parametric Friedman test (supplement §3)."
            if n_nonnormal + n_lev_rej
            else ": no violation detected at this size; the non-parametric tests remain valid."
        ),
        "",
    ]
    return lines


def posterior_lines(d, posterior: list[dict], config: ProtocolConfig) -> list[str]:
    """The reward posterior's diagnostic per method: its mean log-std at the demonstrated pairs and
    the share of those pairs at the bound, at the last training step, mean over seeds. Nothing for
    units kept from before it was recorded."""
    rows = [p for p in posterior if p["domain"] == d.name]
    if not rows:
        return []
    lines = [
        f"### Reward posterior at the demonstrated pairs ({d.label})",
        "",
        (
            "The learned reward posterior's mean log-std at the demonstrated (state, action) pairs "
            f"and the share of those pairs within {AT_BOUND_MARGIN:g} of the reward head's lower "
            f"bound ({-LOG_STD_BOUND:g}), in the last training step's batch; mean over seeds. A "
            "share near 1 is a posterior collapsed onto its bound (docs/method.md, \"The "
            "posterior diagnostic\")."
        ),
        "",
        "| Method | mean log-std | share at the bound |",
        "|:---|---:|---:|",
    ]
    for m in config.methods_of(d.name):
        mine = [p for p in rows if p["method"] == m]
        cells = [
            fmt(float(np.mean(v)), digits) if (v := [p[k] for p in mine if k in p]) else "—"
            for k, digits in (("reward_log_std", 2), ("reward_log_std_at_bound", 2))
        ]
        if mine:
            lines.append(f"| {LABEL[m]} | " + " | ".join(cells) + " |")
    return lines + [""]
