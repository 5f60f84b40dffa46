"""Calibrate Experiment 3's downstream learner on the true reward only.

Experiment 3 scores a learned reward by the CQL policy trained on it, so the CQL settings decide
whether the experiment can tell a good reward from a bad one at all. This study picks them without
looking at any learned reward: for every setting of a small grid it trains CQL, per demonstrator,
on the true reward and on the negated true reward, with the same data, and applies the validity
check of :func:`droid_rl.evaluation.validity.experiment3_validity` to the held-out returns.

Choice rule (fixed before any run): among the settings that pass the check on every calibration
seed, the one whose true-reward policy scores best on the absolute criterion (share of the
demonstrators' return on CartPole and Lunar Lander, share of sols with the goal reached on Mars),
averaged over the seeds; ties go to fewer iterations, then the smaller CQL weight, then the smaller learning rate. If
no setting passes, the study says so and picks by the same rule among all.

The calibration seeds (default 100, 101) are apart from the protocol's seeds (0, 1, 2). The data,
the downstream CQL runs (the protocol's anchor jobs: stacked where the domain's CQL stacks, each
run bitwise its own), their scoring and the check are the protocol's own
(:mod:`droid_rl.protocol`), at the sizes given here.

    python studies/calibrate_downstream.py --domain cartpole --out docs/runs/calibration
    python studies/calibrate_downstream.py --domain mars --sols 64 --planners 4 --out docs/runs/calibration
    python studies/calibrate_downstream.py --domain lunarlander --seeds 100 --cql-weights 0.001 \
        --reward-scales max --lrs 1e-3 --iterations 50000 --out docs/runs/calibration
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

from droid_rl.downstream import SUPPORTS
from droid_rl.protocol import ProtocolConfig
from droid_rl.protocol.analysis import validity
from droid_rl.protocol.cache import JobSpec
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import NEGATED_REWARD, TRUE_REWARD
from droid_rl.protocol.jobs import run_cql_group, stacked_groups

#: the size flags of the episodic domains (their data are episodes plus perturbed rollouts)
_EPISODIC = {"train": "train", "heldout": "heldout", "max_steps": "max_steps",
             "coverage_episodes": "cql_coverage_episodes",
             "random_action_share": "cql_random_action_share", "batch_size": "batch_size"}
#: each domain's size flags of this study: flag name -> the domain's setting
SIZE_FLAGS = {"cartpole": _EPISODIC, "lunarlander": _EPISODIC,
              "mars": {"sols": "sols", "planners": "planners", "batch_size": "cql_batch_size"}}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", choices=tuple(SIZE_FLAGS), required=True)
    p.add_argument("--seeds", nargs="+", type=int, default=[100, 101])
    p.add_argument("--out", type=Path, default=Path("out/calibration"))
    p.add_argument("--cache", type=Path, default=None,
                   help="job cache: a stopped study picks up its finished CQL runs from here")
    p.add_argument("--cql-weights", nargs="+", type=float, default=[0.1, 1.0])
    p.add_argument("--reward-scales", nargs="+", choices=("none", "max"), default=["none", "max"])
    p.add_argument("--lrs", nargs="+", type=float, default=[1e-4, 1e-3])
    p.add_argument("--iterations", nargs="+", type=int, default=[1000])
    p.add_argument("--support", choices=SUPPORTS, default=None,
                   help="a domain with a cql_support setting (Lunar Lander): the C51 support "
                        "(droid_rl.downstream.SUPPORTS)")
    p.add_argument("--coverage", nargs="+", choices=("yes", "no"), default=["yes"],
                   help="CartPole, Lunar Lander: train on the demonstrations plus perturbed rollouts "
                        "(yes) or alone (no)")
    # sizes: the protocol's paper sizes of the domain where not given
    p.add_argument("--coverage-episodes", type=int, default=None, help="perturbed episodes (40)")
    p.add_argument("--random-action-share", type=float, default=None, help="their perturbation (0.3)")
    p.add_argument("--train", type=int, default=None, help="training episodes (40)")
    p.add_argument("--heldout", type=int, default=None, help="held-out episodes (20)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode cap (CartPole 500, Lunar Lander 1000)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="CQL batch (CartPole, Lunar Lander 256, Mars 16)")
    p.add_argument("--sols", type=int, default=None, help="Mars sols (163)")
    p.add_argument("--planners", type=int, default=None, help="Mars planners (8)")
    args = p.parse_args(argv)
    foreign = [f for f in set().union(*SIZE_FLAGS.values()) - set(SIZE_FLAGS[args.domain])
               if getattr(args, f) is not None]
    if foreign:
        p.error(f"--{foreign[0].replace('_', '-')}: not a size of --domain {args.domain}")
    if args.support is not None and not hasattr(get_domain(args.domain).settings_type, "cql_support"):
        p.error(f"--support: not a setting of --domain {args.domain} (its support is the rewards' bound)")
    return args


def protocol_config(args, setting: dict) -> ProtocolConfig:
    """The protocol's paper config at the study's sizes with one setting of the grid as the
    domain's Experiment 3 CQL settings: the protocol's data job builds the downstream data and
    its anchor jobs train and score the CQL runs."""
    d = args.domain
    flat = {f"{d}_{field}": getattr(args, flag) for flag, field in SIZE_FLAGS[d].items()
            if getattr(args, flag) is not None}
    if setting["coverage"] == "no" and "coverage_episodes" in SIZE_FLAGS[d]:
        flat[f"{d}_cql_coverage_episodes"] = 0
    if args.support is not None:
        flat[f"{d}_cql_support"] = args.support
    flat |= {f"{d}_cql_weight": setting["cql_weight"], f"{d}_cql_reward_scale": setting["reward_scale"],
             f"{d}_cql_lr": setting["lr"], f"{d}_cql_iterations": setting["iterations"]}
    return ProtocolConfig.paper(domains=(d,), seeds=tuple(args.seeds), cache=args.cache, **flat)


def anchor_check(domain, data: dict, seed: int, config: ProtocolConfig) -> dict:
    """Experiment 3's anchor runs of one unit (CQL per demonstrator on its true reward and on the
    negated true reward, stacked where the domain's CQL stacks) and the protocol's validity check
    on their held-out records (:func:`droid_rl.protocol.analysis.validity`), with each reward's
    held-out means of the domain's metrics and extra metrics beside it (``means``: what the
    policies do, for example how often they land and how long their episodes last; and
    ``per_demonstrator``, the same per demonstrator, to tell which of them fail and how)."""
    n = domain.n_demonstrators(config)
    specs = [JobSpec("cql", domain.name, seed, name, i)
             for name in (TRUE_REWARD, NEGATED_REWARD) for i in range(n)]
    records = [record for group in stacked_groups(specs, config)
               for out in run_cql_group(group, config, data, [None] * len(group))
               for record in out.records]
    metrics = (*domain.metrics, *domain.extra_metrics)

    def mean(name: str, metric: str, i: int | None = None) -> float:
        return float(np.mean([r["value"] for r in records if r["method"] == name
                              and r["metric"] == metric and i in (None, r["demonstrator"])]))

    means = {name: {metric: mean(name, metric) for metric in metrics}
             for name in (TRUE_REWARD, NEGATED_REWARD)}
    per_demonstrator = {name: {str(i): {metric: mean(name, metric, i) for metric in metrics}
                               for i in range(n)}
                        for name in (TRUE_REWARD, NEGATED_REWARD)}
    return {**validity(records, domain.name, [seed])[seed], "means": means,
            "per_demonstrator": per_demonstrator}


def sizes(args: argparse.Namespace, config: ProtocolConfig) -> dict:
    """The data and batch sizes a run used (its grid is in its rows): the domain's settings
    under ``config``, any of the run's configs."""
    s = get_domain(args.domain).settings(config)
    return {flag: getattr(s, field) for flag, field in SIZE_FLAGS[args.domain].items()}


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    coverage = args.coverage if args.domain != "mars" else ["no"]
    grid = [dict(cql_weight=w, reward_scale=s, lr=lr, iterations=it, coverage=c)
            for w, s, lr, it, c in itertools.product(args.cql_weights, args.reward_scales, args.lrs,
                                                       args.iterations, coverage)]
    domain = get_domain(args.domain)
    datasets = {}
    rows = []
    start = time.time()
    for seed in args.seeds:
        for setting in grid:
            config = protocol_config(args, setting)
            key = (seed, setting["coverage"])
            if key not in datasets:
                datasets[key] = domain.prepare(seed, config)
            rows.append({"seed": seed, **setting, "support": domain.cql_support(config),
                         **anchor_check(domain, datasets[key], seed, config)})
            print(json.dumps(rows[-1]), flush=True)
    choice = choose(rows, grid)
    ran = sizes(args, protocol_config(args, {**grid[0], "coverage": "yes"}))
    out = {"domain": args.domain, "seeds": args.seeds, "sizes": ran, "rows": rows,
           "choice": choice, "seconds": round(time.time() - start, 1)}
    (args.out / f"{args.domain}.json").write_text(json.dumps(out, indent=1) + "\n")
    (args.out / f"{args.domain}.md").write_text(table(out) + "\n")
    print(table(out))
    return out


def choose(rows: list[dict], grid: list[dict]) -> dict:
    """The choice rule of the module docstring."""
    def of(setting):
        return [r for r in rows if all(r[k] == v for k, v in setting.items())]

    valid = [s for s in grid if all(r["valid"] for r in of(s))]
    pool = valid or grid
    best = min(pool, key=lambda s: (-float(np.mean([r["achieved"] for r in of(s)])), s["iterations"],
                                    s["cql_weight"], s["lr"]))
    return {**best, "passes_everywhere": bool(valid)}


def table(out: dict) -> str:
    lines = [f"Calibration of the downstream CQL, {out['domain']}, seeds {out['seeds']} ({out['seconds']:.0f} s)",
             "", ("| seed | CQL weight | reward scale | lr | iterations | coverage | true return | negated return "
                  "| p (Wilcoxon) | criterion achieved | valid |"), "|" + "---|" * 11]
    for r in out["rows"]:
        lines.append(f"| {r['seed']} | {r['cql_weight']:g} | {r['reward_scale']} | {r['lr']:g} | {r['iterations']} "
                     f"| {r['coverage']} | {r['true_return_mean']:.2f} | {r['negated_return_mean']:.2f} "
                     f"| {r['p_value']:.2g} | {r['achieved']:.2f} | {'yes' if r['valid'] else 'no'} |")
    c = out["choice"]
    lines += ["", f"Chosen: CQL weight {c['cql_weight']:g}, reward scale {c['reward_scale']}, lr {c['lr']:g}, "
              f"{c['iterations']} iterations, coverage {c['coverage']}"
              + ("" if c["passes_everywhere"] else " (no setting passed the check on every seed)")]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
