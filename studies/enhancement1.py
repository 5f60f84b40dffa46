"""Does Enhancement 1's KL, summed over Mars's 4096 actions, flatten DROID's learned reward?

Enhancement 1 puts the KL to the N(0, 1) reward prior on every action at a demonstrated state;
docs/method.md#avril sums it over the actions. On Mars that sum is hundreds of times the policy NLL. This recipe
trains DROID on generated Mars sols twice, alike except for that sum (``kl_action_reduction="sum"``,
the preset) or a mean over the actions, and prints the reward recovery (Pearson r with the true
reward at every action of the held-out states) and the held-out waypoint metrics.

    python studies/enhancement1.py [--sols 48] [--planners 8] [--iterations 300] [--seed 0] [--out DIR]

Writes ``DIR/enhancement1.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from droid_rl.data import make_demonstrations
from droid_rl.evaluation import LearnedModel
from droid_rl.evaluation import mars as mars_eval
from droid_rl.methods import get_method, network_inputs
from droid_rl.training import TrainingConfig, train_offline
from envs.mars import generate_demonstrations, generate_sols
from envs.mars.grid import N_ACTIONS

METRICS = ("midpoint_distance", "final_distance", "log_likelihood", "true_return")


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sols", type=int, default=48)
    p.add_argument("--planners", type=int, default=8)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("out/enhancement1"))
    args = p.parse_args(argv)
    if args.planners < 2 or args.sols < 2 * args.planners or min(args.iterations, args.batch_size) < 1:
        p.error("expected --planners >= 2, --sols >= 2 * planners, --iterations and --batch-size >= 1")
    torch.set_num_threads(1)

    sols = generate_sols(args.sols, args.planners, args.seed)
    raw = generate_demonstrations(sols)
    train, heldout = (make_demonstrations(raw[k], n_actions=N_ACTIONS, n_demonstrators=args.planners)
                      for k in ("train", "heldout"))
    net = network_inputs(train, n_actions=N_ACTIONS, n_demonstrators=args.planners)
    rows = []
    for reduction in ("sum", "mean"):
        torch.manual_seed(args.seed)
        loss = dataclasses.replace(get_method("droid"), kl_action_reduction=reduction).create(**net)
        training = TrainingConfig(iterations=args.iterations,
                                  batch_size=min(args.batch_size, len(train)), seed=args.seed)
        train_offline(loss, train, training=training, progress=False)
        model = LearnedModel(loss)
        recovery = mars_eval.reward_recovery(model, heldout, args.planners)
        metrics = mars_eval.sol_metrics(model.act, model.log_probs, heldout, sols, seed=args.seed)
        row = {"kl_action_reduction": reduction,
               "reward_r_mean": float(recovery["mean"]),
               "reward_r_task": float(recovery.get("task", float("nan"))),
               **{m: float(np.mean([r[m] for r in metrics])) for m in METRICS}}
        rows.append(row)
        print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "enhancement1.json").write_text(json.dumps({"config": {k: str(v) for k, v in vars(args).items()},
                                                             "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
