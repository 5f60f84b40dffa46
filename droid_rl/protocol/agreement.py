"""Whether two runs of the protocol tell the same story (docs/speed.md, "Checking a run that is not
bitwise exact").

A change that is not bitwise exact (another device, reduced precision, compiled kernels) becomes a
default only if a side-by-side run gives the same conclusions: the same verdict of DROID against
every other method in every test, the same Experiment 3 validity per seed, and every metric mean
within the standard error of the difference of the two means. :func:`agreement` checks that on
two ``results.json`` contents, over the (domain, seed) cells both hold, so one seed run on a GPU
is checked against the same seed of a full CPU report.
"""

from __future__ import annotations

import math

from droid_rl.errors import DroidInputError
from droid_rl.methods import ABLATIONS, PAPER_METHODS
from droid_rl.protocol.analysis import compare, metric_means, validity, verdict
from droid_rl.protocol.experiments import EXP1, EXP2, LABEL, REFERENCE, TRUE_REWARD

__all__ = ["agreement"]


def _records(results: dict, name: str) -> list[dict]:
    records = results.get("records") if isinstance(results, dict) else None
    if not isinstance(records, list) or not records:
        raise DroidInputError(f"{name}: expected a results.json content with a non-empty 'records' list")
    keys = {"domain", "seed", "experiment", "method", "demonstration", "metric", "value"}
    for r in records:
        if not isinstance(r, dict) or not keys <= r.keys():
            raise DroidInputError(f"{name}: each record needs the fields {sorted(keys)}, got {r!r}")
    return records


def _verdicts(records: list[dict], domain: str) -> dict[tuple, tuple[str, float]]:
    """(kind, experiment, method, metric) -> (DROID's verdict against that method, the post-hoc
    test's p-value)."""
    present = {r["method"] for r in records if r["domain"] == domain}
    experiments = sorted({r["experiment"] for r in records if r["domain"] == domain})
    out = {}
    groups = [("paper", [m for m in PAPER_METHODS if m in present], experiments)]
    ablations = [m for m in ABLATIONS if m in present]
    if ablations:
        groups.append(("ablation", [*ablations, REFERENCE], [e for e in (EXP1, EXP2) if e in experiments]))
    for kind, methods, exps in groups:
        if REFERENCE not in methods or len(methods) < 2:
            continue
        for experiment in exps:
            comparisons, _, _ = compare(records, domain, experiment, methods)
            for metric, c in comparisons.items():
                for m in methods:
                    if m != REFERENCE:
                        out[(kind, experiment, m, metric)] = (verdict(c, LABEL[m]),
                                                              float(c.posthoc[LABEL[m]].p_value))
    return out


def agreement(reference: dict, other: dict) -> dict:
    """Compare two runs: ``reference`` and ``other`` are ``results.json`` contents
    (:func:`droid_rl.protocol.report.results_of`).

    Only the (domain, seed) cells both runs hold are compared (the statistics are recomputed on
    them), so ``reference`` may cover more seeds than ``other``.

    Returns a dict with:

    - ``cells``: the compared ``[domain, seed]`` pairs;
    - ``config_differences``: every config field the runs set differently, other than ``device``,
      ``domains`` and ``seeds``, as ``[reference, other]`` (reported, not judged: a check of one
      setting differs in it);
    - ``verdicts``: one row per test of DROID against another method (``domain``, ``kind``
      "paper"/"ablation", ``experiment``, ``method``, ``metric``, ``reference``, ``other``: "win" /
      "tie" / "loss", or ``None`` where one run has no such test; ``reference_p``, ``other_p``:
      the Nemenyi p-values); ``same_verdicts``;
    - ``tallies``: per domain and run, the counts of wins, ties and losses;
    - ``means``: one row per (domain, experiment, method, metric): both means and standard errors,
      ``n`` of each, the difference and its standard error ``sqrt(se_a^2 + se_b^2)``, and
      ``within`` (``|difference| <= its standard error``, and the same ``n``);
      ``means_within_se``;
    - ``validity``: per domain and seed, Experiment 3's check in each run (``None`` without
      Experiment 3); ``same_validity``;
    - ``agree``: all three hold.

    Raises:
        DroidInputError: a run without records, or no (domain, seed) cell in common.
    """
    ref_all, oth_all = _records(reference, "reference"), _records(other, "other")
    cells = sorted({(r["domain"], r["seed"]) for r in ref_all} & {(r["domain"], r["seed"]) for r in oth_all})
    if not cells:
        raise DroidInputError("reference, other: the two runs share no (domain, seed); compare runs of the same "
                              "domains and seeds")
    keep = set(cells)
    ref = [r for r in ref_all if (r["domain"], r["seed"]) in keep]
    oth = [r for r in oth_all if (r["domain"], r["seed"]) in keep]
    domains = sorted({d for d, _ in cells})

    verdict_rows, tallies = [], {}
    for domain in domains:
        a, b = _verdicts(ref, domain), _verdicts(oth, domain)
        for key in sorted(a.keys() | b.keys()):
            (va, pa), (vb, pb) = a.get(key, (None, math.nan)), b.get(key, (None, math.nan))
            verdict_rows.append({"domain": domain, "kind": key[0], "experiment": key[1], "method": key[2],
                                 "metric": key[3], "reference": va, "other": vb,
                                 "reference_p": pa, "other_p": pb})
        tallies[domain] = {name: {v: sum(x[0] == v for x in run.values()) for v in ("win", "tie", "loss")}
                           for name, run in (("reference", a), ("other", b))}

    a_means = {row[:4]: row[4:] for row in metric_means(ref)}
    b_means = {row[:4]: row[4:] for row in metric_means(oth)}
    mean_rows = []
    for key in sorted(a_means.keys() | b_means.keys()):
        (ma, sa, na), (mb, sb, nb) = (a_means.get(key, (math.nan, math.nan, 0)),
                                      b_means.get(key, (math.nan, math.nan, 0)))
        diff, se = mb - ma, math.hypot(sa, sb)
        # two equal constants: difference 0, s.e. 0; no finite value in either run: both undefined
        within = na == nb and (diff == 0 or abs(diff) <= se or (na == 0 and math.isnan(diff)))
        mean_rows.append({"domain": key[0], "experiment": key[1], "method": key[2], "metric": key[3],
                          "reference_mean": ma, "reference_se": sa, "reference_n": na,
                          "other_mean": mb, "other_se": sb, "other_n": nb,
                          "difference": diff, "difference_se": se, "within": bool(within)})

    checks = {}
    for domain in domains:
        seeds = [s for d, s in cells if d == domain]
        has3 = [any(r["method"] == TRUE_REWARD and r["domain"] == domain for r in run) for run in (ref, oth)]
        pair = [validity(run, domain, seeds) if ok else None for run, ok in zip((ref, oth), has3)]
        checks[domain] = {str(s): {"reference": None if pair[0] is None else pair[0][s]["valid"],
                                   "other": None if pair[1] is None else pair[1][s]["valid"]} for s in seeds}

    # what the two runs were told apart from where they ran and which cells they hold: a
    # side-by-side check of a setting differs in that setting only
    ca, cb = reference.get("config") or {}, other.get("config") or {}
    config_differences = {k: [ca.get(k), cb.get(k)] for k in sorted(ca.keys() | cb.keys())
                          if k not in ("device", "domains", "seeds") and ca.get(k) != cb.get(k)}

    same_verdicts = all(r["reference"] == r["other"] for r in verdict_rows)
    within = all(r["within"] for r in mean_rows)
    same_validity = all(v["reference"] == v["other"] for d in checks.values() for v in d.values())
    return {
        "cells": [list(c) for c in cells],
        "config_differences": config_differences,
        "verdicts": verdict_rows,
        "same_verdicts": same_verdicts,
        "tallies": tallies,
        "means": mean_rows,
        "means_within_se": within,
        "validity": checks,
        "same_validity": same_validity,
        "agree": same_verdicts and within and same_validity,
    }
