"""Mars rover path planning: AVRIL Batch, AVRIL Single, MSRD and DROID on generated sols.

Top to bottom: generate the sol dataset (Mars-like terrains occluded from the rover's mast camera,
8 synthetic rover planners with known rewards, uneven sols per planner), split into training and
held-out sols, train each method offline on the same data with the same networks, iterations and
learning rate (supplement Table 1); the networks score all 4096 candidate waypoints of a state from
``[state, features(s, a)]``, so they carry over to unseen terrain. Then, for training and held-out
sols:

- distance from the predicted midpoint to the demonstrated midpoint (m);
- distance from the final chosen waypoint to the goal (m);
- undirected Hausdorff distance between the predicted and demonstrated waypoint sets (m);
- average log-likelihood of the planner's waypoints under its learned policy (nats);
- return of the learned path under the planner's *true* reward, next to the planner's own;
- correlation of the learned reward with the true reward at every action of the held-out states.

Rollouts go through ``droid/MarsPathPlanning-v0``, from the sol's start towards its goal.

``recipes/mars.py`` and ``droid-rl train mars`` run :func:`main`:

    droid-rl train mars --quick --out out/mars

writes ``results.json``, ``report.md``, ``heldout_sol.png``, one model file per method
(``<method>.pt``) and the dataset (``data/``) under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

import envs  # noqa: F401  (registers droid/MarsPathPlanning-v0)
from droid_rl.data import make_demonstrations, save_demonstrations
from droid_rl.errors import ConfigError
from droid_rl.evaluation.mars import (
    METRICS,
    demonstrated_paths,
    reward_recovery,
    sol_metrics,
)
from droid_rl.evaluation.model import LearnedModel
from droid_rl.loggers import make_logger
from droid_rl.methods import PAPER_METHODS, get_method, save_method
from droid_rl.training import TrainingConfig, train_offline
from envs.mars import generate_demonstrations, generate_sols
from envs.mars.features import FEATURE_NAMES
from envs.mars.grid import N_ACTIONS, build_grid
from envs.mars.render import render_paths

ENV_ID = "droid/MarsPathPlanning-v0"


# TorchRL announces every replay-buffer storage at INFO level; keep the recipe's output readable
logging.getLogger("torchrl").setLevel(logging.WARNING)


def parse_args(argv=None, prog: str | None = None) -> argparse.Namespace:
    """The recipe's flags (``--help`` lists them), with the ``--quick`` defaults filled in.

    Raises:
        ConfigError: an unknown method, too few sols per planner or a size below 1.
    """
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="fewer sols and iterations (< 5 min on 2 cores)")
    p.add_argument("--out", type=Path, default=Path("out/mars"), help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the dataset and of training")
    p.add_argument("--methods", nargs="+", default=list(PAPER_METHODS),
                   help="methods (keys of METHODS)")
    p.add_argument("--sols", type=int, default=None, help="number of sols (default 163; quick 48)")
    p.add_argument("--planners", type=int, default=8, help="number of rover planners")
    p.add_argument("--iterations", type=int, default=None,
                   help="training iterations (default 1000; quick 100)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="transitions per step (default 16; quick 8)")
    p.add_argument("--logger", choices=["csv", "wandb", "none"], default="csv",
                   help="training logger")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads (default: all cores)")
    args = p.parse_args(argv)
    for m in args.methods:
        get_method(m)
    args.sols = args.sols if args.sols is not None else (48 if args.quick else 163)
    if args.iterations is None:
        args.iterations = 100 if args.quick else 1000
    args.batch_size = args.batch_size if args.batch_size is not None else (8 if args.quick else 16)
    if args.planners < 1 or args.sols < 2 * args.planners:
        raise ConfigError(f"--sols: expected at least 2 per planner ({2 * args.planners}), "
                          f"got {args.sols}")
    if (args.iterations < 1 or args.batch_size < 1
            or (args.threads is not None and args.threads < 1)):
        raise ConfigError("--iterations, --batch-size, --threads: expected integers >= 1")
    return args


SUMMARY = (*METRICS, "expert_true_return")


def main(argv=None, prog: str | None = None) -> dict:
    """Parse the flags and run the recipe (what ``droid-rl train mars ARGS`` runs)."""
    return run(parse_args(argv, prog=prog))


def run(args: argparse.Namespace) -> dict:
    """The whole experiment for the flags ``args`` (:func:`parse_args`); writes results.json,
    report.md, heldout_sol.png, the model files and the dataset into ``args.out`` and returns the
    results."""
    args.out.mkdir(parents=True, exist_ok=True)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()

    # 1. the sol dataset: terrains, planners, demonstrations (two decisions per sol)
    sols = generate_sols(args.sols, args.planners, args.seed)
    data = generate_demonstrations(sols)
    train = make_demonstrations(data["train"], n_actions=N_ACTIONS, n_demonstrators=args.planners)
    heldout = make_demonstrations(data["heldout"], n_actions=N_ACTIONS,
                                  n_demonstrators=args.planners)
    save_demonstrations(train, args.out / "data" / "train", n_actions=N_ACTIONS, overwrite=True,
                        metadata={"seed": args.seed, "sols": args.sols})
    save_demonstrations(heldout, args.out / "data" / "heldout", n_actions=N_ACTIONS, overwrite=True,
                        metadata={"seed": args.seed, "sols": args.sols})
    sols.save(args.out / "data" / "sols.json")
    print(f"data: {len(sols)} sols ({len(train) // 2} train / {len(heldout) // 2} held-out), "
          f"{args.planners} planners, {time.perf_counter() - t0:.1f} s")

    # 2. every method on the same data, networks, iterations and learning rate
    results = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "feature_names": list(FEATURE_NAMES), "methods": {}}
    logger = make_logger(args.logger, log_dir=args.out / "logs", exp_name="mars")
    training = TrainingConfig(iterations=args.iterations, batch_size=args.batch_size,
                              seed=args.seed)
    for name in args.methods:
        torch.manual_seed(args.seed)
        # sizes (9 state numbers, 4096 actions of F features) and input standardisation from the
        # training data (droid_rl.methods.network_inputs)
        loss = get_method(name).create(train, n_demonstrators=args.planners)
        t = time.perf_counter()
        history = train_offline(loss, train, training=training, logger=logger,
                                progress=not args.no_progress, desc=name)
        train_s = time.perf_counter() - t
        save_method(args.out / f"{name}.pt", loss, domain="mars", seed=args.seed)

        # 3. evaluation on training and held-out sols
        model = LearnedModel(loss)
        res = {"train_seconds": train_s, "final_loss": history[-1]["loss"]}
        for split_name, split in (("train", train), ("heldout", heldout)):
            rows = sol_metrics(model.act, model.log_probs, split, sols, seed=args.seed)
            summary = {m: float(np.mean([r[m] for r in rows])) for m in SUMMARY}
            res[split_name] = {"sols": rows, "summary": summary}
        # the anchors have no reward posterior to correlate (docs/method.md#anchors)
        res["reward_recovery"] = (reward_recovery(model, heldout, args.planners) if model.has_reward
                                  else None)
        results["methods"][name] = res
        s = res["heldout"]["summary"]
        print(f"{name:>13}: {train_s:5.1f} s  held-out midpoint {s['midpoint_distance']:.1f} m  "
              f"final {s['final_distance']:.1f} m  loglik {s['log_likelihood']:.2f}")

    # 4. one held-out sol: the planner's path against every method's
    first = min(demonstrated_paths(heldout).items())  # the lowest sol id
    sol_id, demo = first
    paths = {"expert": demo["waypoints"].tolist()}
    for name, res in results["methods"].items():
        paths[name] = next(r["path"] for r in res["heldout"]["sols"] if r["sol"] == sol_id)
    terrain = sols.terrain(sol_id)
    render_paths(terrain, build_grid(terrain), paths, args.out / "heldout_sol.png",
                 title=f"held-out sol {sol_id} (planner {demo['planner']})")

    results["seconds"] = time.perf_counter() - t0
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    report = render_report(results)
    (args.out / "report.md").write_text(report)
    print(report)
    return results


def render_report(results: dict) -> str:
    """report.md: the metric tables of both splits, reward recovery and the held-out sol's
    figure."""
    lines = ["# Mars path planning", "",
             f"Config: `{json.dumps(results['config'])}`; total {results['seconds']:.0f} s.", ""]
    for split in ("train", "heldout"):
        lines += [f"## {'Training' if split == 'train' else 'Held-out'} sols", "",
                  ("| method | midpoint dist. (m) | final dist. to goal (m) | Hausdorff (m) "
                   "| log-likelihood | true return | planner's true return |"),
                  "|---|---|---|---|---|---|---|"]
        for name, res in results["methods"].items():
            s = res[split]["summary"]
            lines.append(f"| {name} | {s['midpoint_distance']:.2f} | "
                         f"{s['final_distance']:.2f} | {s['hausdorff']:.2f} | "
                         f"{s['log_likelihood']:.3f} | {s['true_return']:.1f} | "
                         f"{s['expert_true_return']:.1f} |")
        lines.append("")
    lines += ["## Reward recovery (Pearson r, every action at the held-out states)", "",
              "| method | mean over planners | task part |", "|---|---|---|"]
    for name, res in results["methods"].items():
        rr = res["reward_recovery"]
        if rr is None:
            lines.append(f"| {name} | n/a (no reward posterior) | n/a |")
            continue
        task = f"{rr['task']:.3f}" if "task" in rr else "n/a"
        lines.append(f"| {name} | {rr['mean']:.3f} | {task} |")
    lines += ["", "![held-out sol](heldout_sol.png)"]
    return "\n".join(lines) + "\n"

