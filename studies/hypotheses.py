"""The confirmatory run's three hypotheses, read off a protocol run's ``results.json``.

docs/protocol.md ("Confirmatory run (revision 3): hypotheses") wrote them down before the run;
this script decides each one from the run's records by the protocol's own tests, so the verdict
is a rule, not a reading:

- (H-a) DROID's log-likelihood is at least every baseline's in Experiments 1-2 on both domains:
  no Nemenyi loss (after a significant Friedman test, alpha 0.05) against AVRIL Batch, AVRIL
  Single or MSRD on the ``log_likelihood`` metric of either experiment, on any domain;
- (H-b) DROID's reward drives downstream CQL at least as well as every baseline's: no such loss on
  any Experiment 3 metric of a domain where Experiment 3 counts (its valid seeds pooled, as the
  report does);
- (H-c) the anchored Enhancement 1 keeps the posterior off its bound: for DROID and Ablations 3-6,
  on every seed, under 5 % of the demonstrated pairs within 0.1 of the bound
  (``reward_log_std_at_bound`` of the posterior diagnostic at the last training step).

The anchors (BC, BC Pooled, IQ-Learn) are not baselines here: they are compared in the report's
own section and this script prints their verdicts as context only.

    python studies/hypotheses.py docs/runs/protocol_rev3_report/results.json
    python studies/hypotheses.py RESULTS --json OUT.json   # the verdicts as data too

Trains nothing; a few seconds.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from droid_rl.methods import PAPER_METHODS
from droid_rl.protocol.analysis import compare, verdict
from droid_rl.protocol.experiments import (
    EXP1,
    EXP2,
    EXP3,
    EXPERIMENTS,
    LABEL,
    REFERENCE,
)

BASELINES = tuple(m for m in PAPER_METHODS if m != REFERENCE)
BOUNDED = ("droid", "ablation_3", "ablation_4", "ablation_5", "ablation_6")  # anchored Enh. 1
AT_BOUND_LIMIT = 0.05


@dataclass
class Hypothesis:
    """One hypothesis's verdict and the figures it rests on."""

    name: str
    held: bool | None = None  # None: nothing to decide it on
    losses: list[str] = field(default_factory=list)  # what broke it
    checked: list[str] = field(default_factory=list)  # what was tested
    note: str = ""


def _verdicts(records, domain, experiment, methods, metrics) -> list[tuple[str, str, str]]:
    """(metric, method, 'win' / 'tie' / 'loss') of DROID against each of ``methods``."""
    comparisons, _, _ = compare(records, domain, experiment, [*methods, REFERENCE])
    return [
        (m, b, verdict(comparisons[m], LABEL[b]))
        for m in metrics
        if m in comparisons
        for b in methods
    ]


def decide(results: dict) -> tuple[list[Hypothesis], list[str]]:
    """The three hypotheses of ``results`` (results.json's content) and the anchors' context."""
    records, domains = results["records"], results["config"]["domains"]
    pool = results.get("experiment3_pool", {})
    h_a, h_b = Hypothesis("H-a"), Hypothesis("H-b")
    context = []
    for domain in domains:
        for experiment in (EXP1, EXP2):
            for metric, base, v in _verdicts(
                records, domain, experiment, BASELINES, ["log_likelihood"]
            ):
                cell = f"{domain} {EXPERIMENTS[experiment]} {metric} vs {LABEL[base]}: {v}"
                h_a.checked.append(cell)
                if v == "loss":
                    h_a.losses.append(cell)
            # the anchors' comparisons are the report's own section (results["anchors"]), run
            # with the baselines and the anchors together in one Friedman test
            for row in results.get("anchors", {}).get("verdicts", {}).get(domain, []):
                if row["experiment"] == experiment and row["metric"] == "log_likelihood":
                    context.append(f"{domain} {EXPERIMENTS[experiment]} log_likelihood vs "
                                   f"{LABEL[row['method']]}: {row['verdict']}")
        p = pool.get(domain)
        if p is None or not p["counts"]:
            h_b.note += f"{domain}: Experiment 3 does not count ({p}). "
            continue
        kept = [r for r in records if r["experiment"] != EXP3 or r["seed"] in p["seeds"]]
        metrics = list(results["metrics"][domain])
        for metric, base, v in _verdicts(kept, domain, EXP3, BASELINES, metrics):
            cell = f"{domain} {EXPERIMENTS[EXP3]} {metric} vs {LABEL[base]}: {v}"
            h_b.checked.append(cell)
            if v == "loss":
                h_b.losses.append(cell)
    for h in (h_a, h_b):
        h.held = None if not h.checked else not h.losses

    h_c = Hypothesis("H-c")
    rows = [p for p in results.get("posterior_diagnostic", []) if p["method"] in BOUNDED]
    for p in rows:
        cell = (
            f"{p['domain']} seed {p['seed']} {LABEL[p['method']]}: "
            f"{100 * p['reward_log_std_at_bound']:.1f} % of pairs at the bound, "
            f"mean log-std {p['reward_log_std']:.2f}"
        )
        h_c.checked.append(cell)
        if not p["reward_log_std_at_bound"] < AT_BOUND_LIMIT:
            h_c.losses.append(cell)
    h_c.held = None if not rows else not h_c.losses
    if not rows:
        h_c.note = "no posterior diagnostic in these results (units made before it was recorded)"
    return [h_a, h_b, h_c], context


def main(argv=None) -> list[Hypothesis]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", type=Path, help="a protocol run's results.json")
    p.add_argument("--json", type=Path, help="also write the verdicts here")
    args = p.parse_args(argv)
    hypotheses, context = decide(json.loads(args.results.read_text()))
    for h in hypotheses:
        word = {True: "held", False: "NOT held", None: "undecided"}[h.held]
        print(f"{h.name}: {word} ({len(h.checked)} checked, {len(h.losses)} against) {h.note}")
        for cell in h.losses:
            print(f"  against: {cell}")
    if context:
        print("anchors (context, not a hypothesis):")
        for cell in context:
            print(f"  {cell}")
    if args.json:
        doc = {"hypotheses": [asdict(h) for h in hypotheses], "anchors": context}
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
    return hypotheses


if __name__ == "__main__":
    main()
