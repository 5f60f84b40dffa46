"""Calibrate Experiment 3's downstream learner on the true reward only.

Experiment 3 scores a learned reward by the CQL policy trained on it, so the CQL settings decide
whether the experiment can tell a good reward from a bad one at all. This study picks them without
looking at any learned reward: for every setting of a small grid it trains CQL, per demonstrator,
on the true reward and on the negated true reward, with the same data, and applies the validity
check of :func:`droid_rl.evaluation.validity.experiment3_validity` to the held-out returns.

Choice rule (fixed before any run): among the settings that pass the check on every calibration
seed, the one whose true-reward policy scores best on the absolute criterion (share of the
demonstrators' return on CartPole, share of sols with the goal reached on Mars), averaged over the
seeds; ties go to fewer iterations, then the smaller CQL weight, then the smaller learning rate. If
no setting passes, the study says so and picks by the same rule among all.

The calibration seeds (default 100, 101) are apart from the protocol's seeds (0, 1, 2). The data,
the downstream CQL runs, their scoring and the check are the protocol's own
(:mod:`droid_rl.protocol`), at the sizes given here.

    python studies/calibrate_downstream.py --domain cartpole --out docs/runs/calibration
    python studies/calibrate_downstream.py --domain mars --sols 64 --planners 4 --out docs/runs/calibration
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

from droid_rl.data import relabel_rewards, scale_rewards
from droid_rl.downstream import train_cql
from droid_rl.protocol import ProtocolConfig
from droid_rl.protocol.domains import get_domain


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", choices=("cartpole", "mars"), required=True)
    p.add_argument("--seeds", nargs="+", type=int, default=[100, 101])
    p.add_argument("--out", type=Path, default=Path("out/calibration"))
    p.add_argument("--cql-weights", nargs="+", type=float, default=[0.1, 1.0])
    p.add_argument("--reward-scales", nargs="+", choices=("none", "max"), default=["none", "max"])
    p.add_argument("--lrs", nargs="+", type=float, default=[1e-4, 1e-3])
    p.add_argument("--iterations", nargs="+", type=int, default=[1000])
    p.add_argument("--coverage", nargs="+", choices=("yes", "no"), default=["yes"],
                   help="CartPole: train on the demonstrations plus perturbed rollouts (yes) or alone (no)")
    p.add_argument("--coverage-episodes", type=int, default=40, help="CartPole perturbed episodes (40)")
    p.add_argument("--random-action-share", type=float, default=0.3, help="CartPole perturbation (0.3)")
    # sizes: the protocol's paper sizes by default
    p.add_argument("--train", type=int, default=40, help="CartPole training episodes (40)")
    p.add_argument("--heldout", type=int, default=20, help="CartPole held-out episodes (20)")
    p.add_argument("--max-steps", type=int, default=500, help="CartPole episode cap (500)")
    p.add_argument("--batch-size", type=int, default=None, help="CQL batch (CartPole 256, Mars 16)")
    p.add_argument("--sols", type=int, default=163, help="Mars sols (163)")
    p.add_argument("--planners", type=int, default=8, help="Mars planners (8)")
    return p.parse_args(argv)


def protocol_config(args, coverage: bool) -> ProtocolConfig:
    """The protocol's config at the study's sizes: its data job builds the downstream data."""
    return ProtocolConfig.paper(
        cartpole_train=args.train, cartpole_heldout=args.heldout, cartpole_max_steps=args.max_steps,
        cartpole_cql_coverage_episodes=args.coverage_episodes if coverage else 0,
        cartpole_cql_random_action_share=args.random_action_share,
        mars_sols=args.sols, mars_planners=args.planners)


def downstream_rows(domain, data: dict, i: int, sign: float, setting: dict, seed: int, config, args) -> dict:
    """CQL on ``sign`` x demonstrator ``i``'s true reward, on the unit's downstream data, scored on
    ``i``'s held-out demonstrations: ``demonstration -> row``."""
    true = domain.true_reward(i)
    demos = relabel_rewards(data["downstream"], lambda obs, who, feats: sign * true(obs, who, feats))
    if setting["reward_scale"] == "max":
        demos = scale_rewards(demos)
    _, batch = domain.cql_sizes(config)
    policy = train_cql(demos, n_actions=domain.n_actions, iterations=setting["iterations"], lr=setting["lr"],
                       batch_size=args.batch_size or batch, cql_weight=setting["cql_weight"], seed=seed)
    rows = domain.score(domain.cql_policy(policy), data["heldout"], data, seed=seed, config=config,
                        demonstrators=[i])
    return {r[domain.demonstration_key]: r for r in rows}


def check(domain, pos: dict, neg: dict) -> dict:
    """The protocol's validity check (:meth:`Domain.validity`) on the two rewards' rows."""
    _, criterion = domain.validity_criterion
    return domain.validity({k: r["true_return"] for k, r in pos.items()},
                           {k: r["true_return"] for k, r in neg.items()},
                           {k: r[criterion] for k, r in pos.items()})


def sizes(args: argparse.Namespace) -> dict:
    """The data and batch sizes a run used (its grid is in its rows)."""
    if args.domain == "cartpole":
        names = ("train", "heldout", "max_steps", "coverage_episodes", "random_action_share")
    else:
        names = ("sols", "planners")
    return {name: getattr(args, name) for name in (*names, "batch_size")}


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    coverage = args.coverage if args.domain == "cartpole" else ["no"]
    grid = [dict(cql_weight=w, reward_scale=s, lr=lr, iterations=it, coverage=c)
            for w, s, lr, it, c in itertools.product(args.cql_weights, args.reward_scales, args.lrs,
                                                       args.iterations, coverage)]
    domain = get_domain(args.domain)
    datasets = {}
    rows = []
    start = time.time()
    for seed in args.seeds:
        for setting in grid:
            config = protocol_config(args, setting["coverage"] == "yes")
            key = (seed, setting["coverage"])
            if key not in datasets:
                datasets[key] = domain.prepare(seed, config)
            data = datasets[key]
            pos, neg = {}, {}
            for i in range(domain.n_demonstrators(config)):
                pos |= downstream_rows(domain, data, i, 1.0, setting, seed, config, args)
                neg |= downstream_rows(domain, data, i, -1.0, setting, seed, config, args)
            rows.append({"seed": seed, **setting, **check(domain, pos, neg)})
            print(json.dumps(rows[-1]), flush=True)
    choice = choose(rows, grid)
    out = {"domain": args.domain, "seeds": args.seeds, "sizes": sizes(args), "rows": rows,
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
