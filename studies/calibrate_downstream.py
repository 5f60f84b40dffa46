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

The calibration seeds (default 100, 101) are apart from the protocol's seeds (0, 1, 2).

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

import envs  # noqa: F401  (registers the Gymnasium ids)
from droid_rl.data import make_demonstrations, relabel_rewards, scale_rewards
from droid_rl.downstream import train_cql
from droid_rl.evaluation import cartpole as cartpole_eval
from droid_rl.evaluation import mars as mars_eval
from droid_rl.evaluation.validity import experiment3_validity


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


def cartpole_data(seed: int, args, coverage: bool) -> dict:
    from envs.cartpole import coverage_dataset, generate_demonstrations

    raw = generate_demonstrations(args.train, args.heldout, 4, seed=seed, max_steps=args.max_steps)
    train = raw["train"]
    if coverage:  # a seed stream of its own, so the demonstrations stay those of the seed
        train = coverage_dataset(train, args.coverage_episodes, 4, seed=10_000 + seed, max_steps=args.max_steps,
                                 random_action_share=args.random_action_share)
    return {"train": make_demonstrations(train, n_actions=2), "heldout": make_demonstrations(raw["heldout"], n_actions=2),
            "initial_state": raw["initial_state"], "n": 4}


def mars_data(seed: int, args) -> dict:
    from envs.mars import generate_demonstrations, generate_sols

    sols = generate_sols(args.sols, args.planners, seed)
    raw = generate_demonstrations(sols)
    return {k: make_demonstrations(raw[k], n_actions=4096, n_demonstrators=args.planners) for k in ("train", "heldout")} | {
        "sols": sols, "n": args.planners}


def true_reward_fn(domain: str, i: int, sign: float):
    if domain == "cartpole":
        from envs.cartpole import true_reward

        return lambda obs, who, feats: sign * true_reward(obs, i)
    from envs.mars.planners import true_reward

    return lambda obs, who, feats: sign * true_reward(feats, obs, i)


def downstream_rows(domain: str, data: dict, i: int, sign: float, setting: dict, seed: int, args) -> list[dict]:
    """CQL on ``sign`` x demonstrator ``i``'s true reward, scored on ``i``'s held-out demonstrations."""
    demos = relabel_rewards(data["train"], true_reward_fn(domain, i, sign))
    if setting["reward_scale"] == "max":
        demos = scale_rewards(demos)
    n_actions = 2 if domain == "cartpole" else 4096
    batch = args.batch_size or (256 if domain == "cartpole" else 16)
    policy = train_cql(demos, n_actions=n_actions, iterations=setting["iterations"], lr=setting["lr"],
                       batch_size=batch, cql_weight=setting["cql_weight"], seed=seed)
    if domain == "cartpole":
        return cartpole_eval.episode_metrics(lambda o, w: policy.act(o), lambda o, w: policy.log_probs(o),
                                             data["heldout"], data["initial_state"], demonstrators=[i],
                                             max_steps=args.max_steps, seed=seed)
    return mars_eval.sol_metrics(lambda s, p, f: policy.act(s, f), lambda s, p, f: policy.log_probs(s, f),
                                 data["heldout"], data["sols"], seed=seed, planners=[i])


def check(domain: str, pos: list[dict], neg: list[dict]) -> dict:
    key = "demonstrator_return" if domain == "cartpole" else "final_distance"
    ref = [r["expert_true_return"] for r in pos] if domain == "cartpole" else [r["final_distance"] for r in pos]
    return experiment3_validity([r["true_return"] for r in pos], [r["true_return"] for r in neg], **{key: ref})


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    coverage = args.coverage if args.domain == "cartpole" else ["no"]
    grid = [dict(cql_weight=w, reward_scale=s, lr=lr, iterations=it, coverage=c)
            for w, s, lr, it, c in itertools.product(args.cql_weights, args.reward_scales, args.lrs,
                                                       args.iterations, coverage)]
    datasets = {}
    rows = []
    start = time.time()
    for seed in args.seeds:
        for setting in grid:
            key = (seed, setting["coverage"])
            if key not in datasets:
                datasets[key] = (cartpole_data(seed, args, setting["coverage"] == "yes") if args.domain == "cartpole"
                                 else mars_data(seed, args))
            data = datasets[key]
            pos, neg = [], []
            for i in range(data["n"]):
                pos += downstream_rows(args.domain, data, i, 1.0, setting, seed, args)
                neg += downstream_rows(args.domain, data, i, -1.0, setting, seed, args)
            result = check(args.domain, pos, neg)
            rows.append({"seed": seed, **setting, **result})
            print(json.dumps(rows[-1]), flush=True)
    choice = choose(rows, grid)
    out = {"domain": args.domain, "seeds": args.seeds, "rows": rows, "choice": choice,
           "seconds": round(time.time() - start, 1)}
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
