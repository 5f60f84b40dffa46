"""Does Experiment 3's downstream CQL follow the reward, or only its scale?

Experiment 3 relabels the training transitions with a reward and trains the distributional CQL of
``droid_rl.downstream.train_cql`` on them. A test of *reward* generalisability needs that CQL to
follow the reward: to succeed on the true reward, fail on its negation, and behave the same on the
true reward scaled by a positive constant, which has the same optimal policy. This recipe trains
CQL on planner ``--planner``'s true reward and on transformations of it, alike in everything else,
and scores each policy on the held-out demonstrations with the benchmark's metric functions: on
Mars (``--domain mars``, the default) the final distance to the goal, the distance from the
demonstrated midpoint and the log-likelihood of the demonstrated waypoints (the final distance over
every held-out sol, since the goal does not depend on who planned the path; the other two over
planner ``--planner``'s held-out sols, the paths of the planner whose reward CQL learnt);
on CartPole the true return of the demonstrator, the episode length, the Fréchet distance and the
log-likelihood, over that demonstrator's held-out episodes (CartPole's rewards favour staying up, so
CQL that follows ``-true`` drops the pole early):

- ``true``, ``true x 0.01``, ``-true`` and ``zero`` (every reward 0), as relabelled;
- the same with the relabelled rewards divided by their largest magnitude over the training
  transitions, so that they lie in [-1, 1] (``/ max``; not possible for ``zero``).

    python studies/cql_reward_scale.py [--domain mars|cartpole] [--sols 48] [--planners 8] [--planner 0]
                                       [--iterations 200] [--lr 1e-4]
                                       [--cql-weights 1 ...] [--no-raw] [--seed 0] [--out DIR]

With several ``--cql-weights`` it repeats everything for each weight of the CQL regulariser: a
weight at which CQL succeeds on ``true`` and fails on ``-true`` is one at which Experiment 3 can
tell a reward from its opposite.

Prints one row per variant and writes ``DIR/cql_reward_scale.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

import envs  # noqa: F401  (registers droid/MarsPathPlanning-v0)
from droid_rl.data import make_demonstrations, relabel_rewards, scale_rewards
from droid_rl.downstream import train_cql
from droid_rl.evaluation import mars as mars_eval
from envs.mars import generate_demonstrations, generate_sols
from envs.mars.grid import N_ACTIONS
from envs.mars.planners import true_reward

METRICS = {"mars": ("final_distance", "midpoint_distance", "log_likelihood"),
           "cartpole": ("true_return", "length", "frechet", "log_likelihood")}
# name -> factor applied to the true reward
VARIANTS = {"true": 1.0, "true x 0.01": 0.01, "-true": -1.0, "zero": 0.0}
VARIANT_FLAGS = {"true": "true", "x0.01": "true x 0.01", "negated": "-true", "zero": "zero"}  # "-true" reads as a flag


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", choices=("mars", "cartpole"), default="mars")
    p.add_argument("--sols", type=int, default=48)
    p.add_argument("--planners", type=int, default=8)
    p.add_argument("--planner", type=int, default=0,
                   help="whose true reward relabels the transitions (a Mars planner or a CartPole demonstrator, 0-3)")
    p.add_argument("--episodes", type=int, nargs=2, default=[40, 20], metavar=("TRAIN", "HELDOUT"),
                   help="CartPole training and held-out episodes (40 20: the paper's)")
    p.add_argument("--max-steps", type=int, default=500, help="CartPole episode length cap (500)")
    p.add_argument("--iterations", type=int, default=None,
                   help="CQL iterations (Mars 200: as the full-size Mars run; CartPole 1000)")
    p.add_argument("--batch-size", type=int, default=None, help="CQL batch (Mars 16, CartPole 256)")
    p.add_argument("--lr", type=float, default=1e-4, help="CQL's Adam learning rate (1e-4: the benchmark's --cql-lr)")
    p.add_argument("--cql-weights", type=float, nargs="+", default=[1.0],
                   help="CQL regulariser weights to try (1: the benchmark's)")
    p.add_argument("--no-raw", action="store_true", help="only the '/ max' variants")
    p.add_argument("--variants", nargs="+", choices=list(VARIANT_FLAGS), default=list(VARIANT_FLAGS),
                   help="which relabelled rewards to try (default: all): " + ", ".join(
                       f"{flag} = {name!r}" for flag, name in VARIANT_FLAGS.items()))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("out/cql_reward_scale"))
    args = p.parse_args(argv)
    mars = args.domain == "mars"
    args.iterations = args.iterations or (200 if mars else 1000)
    args.batch_size = args.batch_size or (16 if mars else 256)
    if args.planners < 2 or args.sols < 2 * args.planners or min(args.iterations, args.batch_size) < 1:
        p.error("expected --planners >= 2, --sols >= 2 * planners, --iterations and --batch-size >= 1")
    if not 0 <= args.planner < (args.planners if mars else 4):
        p.error("expected 0 <= --planner < the number of planners (Mars) or 4 (CartPole)")
    if min(args.episodes) < 8 or args.max_steps < 2:
        p.error("expected --episodes >= 8 each (2 per CartPole demonstrator) and --max-steps >= 2")
    if any(not np.isfinite(w) or w < 0 for w in args.cql_weights):
        p.error("expected finite --cql-weights >= 0")
    if not (np.isfinite(args.lr) and args.lr > 0):
        p.error("expected a finite --lr > 0")
    torch.set_num_threads(1)

    # 1. data and split, as the benchmark (droid_rl.protocol) makes them
    if mars:
        sols = generate_sols(args.sols, args.planners, args.seed)
        raw = generate_demonstrations(sols)
        train, heldout = (make_demonstrations(raw[k], n_actions=N_ACTIONS, n_demonstrators=args.planners)
                          for k in ("train", "heldout"))
        n_actions = N_ACTIONS

        def truth(obs, feats):
            return true_reward(feats, obs, args.planner)

        def own(row, metric):  # see the module docstring
            return metric == "final_distance" or row["planner"] == args.planner

        def score(policy):
            return mars_eval.sol_metrics(lambda s, w, f: policy.act(s, f), lambda s, w, f: policy.log_probs(s, f),
                                         heldout, sols, seed=args.seed)
    else:
        from droid_rl.evaluation import cartpole as cartpole_eval
        from envs.cartpole import generate_demonstrations as cartpole_demonstrations
        from envs.cartpole import true_reward as cartpole_reward

        raw = cartpole_demonstrations(n_train=args.episodes[0], n_heldout=args.episodes[1], seed=args.seed,
                                      max_steps=args.max_steps)
        train, heldout = (make_demonstrations(raw[k], n_actions=2) for k in ("train", "heldout"))
        n_actions = 2

        def truth(obs, feats):
            return cartpole_reward(obs, args.planner)

        def own(row, metric):  # episode_metrics scores only this demonstrator's episodes
            return True

        def score(policy):
            return cartpole_eval.episode_metrics(lambda o, w: policy.act(o), lambda o, w: policy.log_probs(o),
                                                 heldout, raw["initial_state"], demonstrators=[args.planner],
                                                 max_steps=args.max_steps, seed=args.seed)

    rows = []
    for cql_weight, scaled, (name, factor) in itertools.product(
        args.cql_weights, (False, True), {k: v for k, v in VARIANTS.items() if k in {VARIANT_FLAGS[f] for f in args.variants}}.items()):
        if scaled and factor == 0.0 or args.no_raw and not scaled:
            continue  # a zero reward has no scale to divide by
        # 2. relabel every training transition (Experiment 3 uses them all), then train CQL
        def reward(obs, who, feats, factor=factor):
            return factor * truth(obs, feats)

        data = relabel_rewards(train, reward)
        if scaled:
            data = scale_rewards(data)
        t = time.perf_counter()
        policy = train_cql(data, n_actions=n_actions, iterations=args.iterations, batch_size=args.batch_size,
                           lr=args.lr, seed=args.seed, cql_weight=cql_weight, progress=False)
        # 3. its held-out paths / episodes
        metrics = score(policy)
        row = {"variant": name + (" / max" if scaled else ""), "cql_weight": cql_weight,
               **{m: float(np.mean([r[m] for r in metrics if own(r, m)])) for m in METRICS[args.domain]},
               "reward_range": [float(data["next", "reward"].min()), float(data["next", "reward"].max())],
               "seconds": time.perf_counter() - t}
        rows.append(row)
        print(f"cql weight {cql_weight:g}  {row['variant']:18s} " + "  ".join(f"{m} {row[m]:8.3f}" for m in METRICS[args.domain])
              + f"  rewards in [{row['reward_range'][0]:.3g}, {row['reward_range'][1]:.3g}]", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    (args.out / "cql_reward_scale.json").write_text(json.dumps({"config": config, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
