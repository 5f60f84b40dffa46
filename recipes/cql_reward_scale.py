"""Does Experiment 3's downstream CQL follow the reward, or only its scale? (Mars)

Experiment 3 relabels the training transitions with a reward and trains the distributional CQL of
``droid_rl.downstream.train_cql`` on them. A test of *reward* generalisability needs that CQL to
follow the reward: to succeed on the true reward, fail on its negation, and behave the same on the
true reward scaled by a positive constant, which has the same optimal policy. This recipe trains
CQL on planner ``--planner``'s true reward and on transformations of it, alike in everything else,
and scores each policy on the held-out sols (final distance to the goal, distance from the
demonstrated midpoint, log-likelihood of the demonstrated waypoints):

- ``true``, ``true x 0.01``, ``-true`` and ``zero`` (every reward 0), as relabelled;
- the same with the relabelled rewards divided by their standard deviation over the training
  transitions (``/ std``; not possible for ``zero``).

    python recipes/cql_reward_scale.py [--sols 48] [--planners 8] [--planner 0] [--iterations 200]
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
from droid_rl.data import make_demonstrations, relabel_rewards
from droid_rl.downstream import train_cql
from droid_rl.evaluation import mars as mars_eval
from envs.mars import generate_demonstrations, generate_sols
from envs.mars.grid import N_ACTIONS
from envs.mars.planners import true_reward

METRICS = ("final_distance", "midpoint_distance", "log_likelihood")
# name -> factor applied to the true reward
VARIANTS = {"true": 1.0, "true x 0.01": 0.01, "-true": -1.0, "zero": 0.0}


def unit_std(demos):
    """The relabelled demonstrations with their rewards divided by the rewards' standard deviation:
    a positive rescaling, so every optimal policy stays optimal."""
    out = demos.clone()
    reward = out["next", "reward"]
    out["next", "reward"] = reward / reward.std()
    return out


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sols", type=int, default=48)
    p.add_argument("--planners", type=int, default=8)
    p.add_argument("--planner", type=int, default=0, help="whose true reward relabels the transitions")
    p.add_argument("--iterations", type=int, default=200, help="CQL iterations (200: as the full-size Mars run)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--cql-weights", type=float, nargs="+", default=[1.0],
                   help="CQL regulariser weights to try (1: the benchmark's)")
    p.add_argument("--no-raw", action="store_true", help="only the '/ std' variants")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("out/cql_reward_scale"))
    args = p.parse_args(argv)
    if args.planners < 2 or args.sols < 2 * args.planners or min(args.iterations, args.batch_size) < 1:
        p.error("expected --planners >= 2, --sols >= 2 * planners, --iterations and --batch-size >= 1")
    if not 0 <= args.planner < args.planners:
        p.error(f"expected 0 <= --planner < {args.planners}")
    if any(not np.isfinite(w) or w < 0 for w in args.cql_weights):
        p.error("expected finite --cql-weights >= 0")
    torch.set_num_threads(1)

    # 1. data and split, as recipes/benchmark.py makes them
    sols = generate_sols(args.sols, args.planners, args.seed)
    raw = generate_demonstrations(sols)
    train, heldout = (make_demonstrations(raw[k], n_actions=N_ACTIONS, n_demonstrators=args.planners)
                      for k in ("train", "heldout"))

    rows = []
    for cql_weight, scaled, (name, factor) in itertools.product(
        args.cql_weights, (False, True), VARIANTS.items()):
        if scaled and factor == 0.0 or args.no_raw and not scaled:
            continue  # a zero reward has no scale to divide by
        # 2. relabel every training transition (Experiment 3 uses them all), then train CQL
        def reward(obs, who, feats, factor=factor):
            return factor * true_reward(feats, obs, args.planner)

        data = relabel_rewards(train, reward)
        if scaled:
            data = unit_std(data)
        t = time.perf_counter()
        policy = train_cql(data, n_actions=N_ACTIONS, iterations=args.iterations, batch_size=args.batch_size,
                           seed=args.seed, cql_weight=cql_weight, progress=False)
        # 3. its held-out paths
        metrics = mars_eval.sol_metrics(lambda s, w, f: policy.act(s, f), lambda s, w, f: policy.log_probs(s, f),
                                        heldout, sols, seed=args.seed)
        row = {"variant": name + (" / std" if scaled else ""), "cql_weight": cql_weight,
               **{m: float(np.mean([r[m] for r in metrics])) for m in METRICS},
               "reward_range": [float(data["next", "reward"].min()), float(data["next", "reward"].max())],
               "seconds": time.perf_counter() - t}
        rows.append(row)
        print(f"cql weight {cql_weight:g}  {row['variant']:18s} " + "  ".join(f"{m} {row[m]:8.3f}" for m in METRICS)
              + f"  rewards in [{row['reward_range'][0]:.3g}, {row['reward_range'][1]:.3g}]", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    (args.out / "cql_reward_scale.json").write_text(json.dumps({"config": config, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
