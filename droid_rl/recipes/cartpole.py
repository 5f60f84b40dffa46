"""Heterogeneous CartPole: AVRIL Batch, AVRIL Single, MSRD and DROID on generated demonstrations.

Top to bottom: generate demonstrations from 4 demonstrators with known rewards, split by episode,
train each method offline on the same data with the same networks, iterations and learning rate
(supplement Table 1), then evaluate on the training and held-out demonstrations:

- average log-likelihood of the experts' actions under each demonstrator's learned policy;
- for the learned greedy policy rolled out from the expert episode's initial state: Fréchet,
  KDE-KL and Hausdorff distances to the expert trajectory, return under the demonstrator's *true*
  reward and episode length (``droid_rl.evaluation.cartpole``);
- correlation of the learned reward with the true reward at every action of the held-out states
  (per demonstrator, and for the task part where the method has one);
- downstream (reward generalisability): for each demonstrator ``i``, all training demonstrations
  relabelled with ``i``'s reward — the true one as a reference, then each method's learned
  posterior mean — train an offline CQL policy (distributional, dueling, double Q); it is rolled out
  from the initial states of ``i``'s held-out episodes and compared with the expert (episode length
  and true return, as ratios).

``recipes/cartpole.py`` and ``droid-rl train cartpole`` run :func:`main`:

    droid-rl train cartpole --quick --out out/cartpole

writes ``out/cartpole/results.json``, ``out/cartpole/report.md`` and one model file per method
(``out/cartpole/<method>.pt``) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

import envs  # noqa: F401  (registers droid/HeteroCartPole-v0)
from droid_rl.data import (
    LearnedRewardTransform,
    learned_reward_fn,
    make_demonstrations,
    relabel_rewards,
)
from droid_rl.downstream import train_cql
from droid_rl.errors import ConfigError
from droid_rl.evaluation.cartpole import METRICS, episode_metrics, reward_recovery
from droid_rl.evaluation.model import LearnedModel
from droid_rl.loggers import make_logger
from droid_rl.methods import PAPER_METHODS, get_method, save_method
from droid_rl.training import TrainingConfig, train_offline
from envs.cartpole import generate_demonstrations, true_reward

ENV_ID = "droid/HeteroCartPole-v0"


# TorchRL announces every replay-buffer storage at INFO level; keep the recipe's output readable
logging.getLogger("torchrl").setLevel(logging.WARNING)


def parse_args(argv=None, prog: str | None = None) -> argparse.Namespace:
    """The recipe's flags (``--help`` lists them), with the ``--quick`` defaults filled in.

    Raises:
        ConfigError: an unknown method or a size below its minimum.
    """
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="short episodes and fewer iterations (< 3 min on 2 cores)")
    p.add_argument("--out", type=Path, default=Path("out/cartpole"), help="output folder")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of data generation, splits and training")
    p.add_argument("--methods", nargs="+", default=list(PAPER_METHODS),
                   help="methods to train (keys of METHODS)")
    p.add_argument("--iterations", type=int, default=None,
                   help="training iterations (default 1000; quick 500)")
    p.add_argument("--batch-size", type=int, default=256, help="transitions per training step")
    p.add_argument("--cql-iterations", type=int, default=None,
                   help="downstream CQL iterations (default 1000; quick 300)")
    p.add_argument("--no-downstream", action="store_true", help="skip the downstream CQL stage")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode length cap (default 500; quick 200)")
    p.add_argument("--logger", choices=["csv", "wandb", "none"], default="csv",
                   help="training logger")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (1: CartPole's tiny networks only lose from more)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = p.parse_args(argv)
    for m in args.methods:
        get_method(m)  # a clear ConfigError for an unknown name
    if args.iterations is None:
        args.iterations = 500 if args.quick else 1000
    if args.cql_iterations is None:
        args.cql_iterations = 300 if args.quick else 1000
    if args.max_steps is None:
        args.max_steps = 200 if args.quick else 500
    if (min(args.iterations, args.batch_size, args.cql_iterations, args.threads) < 1
            or args.max_steps < 2):
        raise ConfigError("--iterations, --batch-size, --cql-iterations, --threads: expected >= 1; "
                          "--max-steps: expected >= 2")
    return args


def downstream(reward_for, train, heldout, starts, n_demo: int, args) -> dict:
    """Per demonstrator ``i``: CQL on all training data relabelled with ``reward_for(i)``, rolled
    out from the initial states of ``i``'s held-out episodes and compared with the expert's."""
    out = {}
    for i in range(n_demo):
        policy = train_cql(relabel_rewards(train, reward_for(i)), n_actions=2,
                           iterations=args.cql_iterations, seed=args.seed)
        rows = episode_metrics(lambda obs, who, p=policy: p.act(obs),
                               lambda obs, who, p=policy: p.log_probs(obs), heldout, starts,
                               max_steps=args.max_steps, seed=args.seed, demonstrators=[i])
        length, expert_length = np.mean([r["length"] for r in rows]), expert_length_of(heldout, i)
        ret = np.mean([r["true_return"] for r in rows])
        expert_ret = np.mean([r["expert_true_return"] for r in rows])
        out[i] = {"length": float(length), "true_return": float(ret),
                  "expert_length": expert_length, "expert_true_return": float(expert_ret),
                  "length_ratio": float(length / expert_length),
                  "return_ratio": float(ret / expert_ret)}
    return out


def expert_length_of(demos, i: int) -> float:
    """Mean episode length of demonstrator ``i``'s episodes."""
    mine = demos["episode"][demos["demonstrator"] == i].numpy()
    return float(np.mean(np.unique(mine, return_counts=True)[1]))


def summarise(rows: list[dict]) -> dict:
    """The mean over episodes of each metric."""
    return {k: float(np.mean([r[k] for r in rows]))
            for k in (*METRICS, "expert_true_return", "length")}


def main(argv=None, prog: str | None = None) -> dict:
    """Parse the flags and run the recipe (what ``droid-rl train cartpole ARGS`` runs)."""
    return run(parse_args(argv, prog=prog))


def run(args: argparse.Namespace) -> dict:
    """The whole experiment for the flags ``args`` (:func:`parse_args`); writes results.json,
    report.md and the model files into ``args.out`` and returns the results."""
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()

    # 1. demonstrations from 4 demonstrators with known rewards (40 train + 20 held-out episodes)
    data = generate_demonstrations(seed=args.seed, max_steps=args.max_steps)
    train = make_demonstrations(data["train"], n_actions=2)
    heldout = make_demonstrations(data["heldout"], n_actions=2)
    starts = data["initial_state"]
    n_demo = int(train["demonstrator"].max()) + 1
    print(f"data: {len(train)} train / {len(heldout)} held-out transitions, {n_demo} demonstrators "
          f"({time.perf_counter() - t0:.1f} s)")

    # 2. every method on the same data, networks, iterations and learning rate
    results = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "methods": {}}
    logger = make_logger(args.logger, log_dir=args.out / "logs", exp_name="cartpole")
    training = TrainingConfig(iterations=args.iterations, batch_size=args.batch_size,
                              seed=args.seed)
    for name in args.methods:
        torch.manual_seed(args.seed)
        # sizes and input standardisation from the training data (droid_rl.methods.network_inputs)
        loss = get_method(name).create(train, n_actions=2)
        t = time.perf_counter()
        history = train_offline(loss, train, training=training, logger=logger,
                                progress=not args.no_progress, desc=name)
        train_s = time.perf_counter() - t
        save_method(args.out / f"{name}.pt", loss, domain="cartpole", seed=args.seed)

        # 3. evaluation on training and held-out demonstrations
        model = LearnedModel(loss)
        res = {"train_seconds": train_s, "final_loss": history[-1]["loss"]}
        for split_name, split in (("train", train), ("heldout", heldout)):
            rows = episode_metrics(model.act, model.log_probs, split, starts,
                                   max_steps=args.max_steps, seed=args.seed)
            res[split_name] = {"episodes": rows, "summary": summarise(rows)}
        # the anchors have no reward posterior to correlate (docs/method.md#anchors)
        res["reward_recovery"] = reward_recovery(model, heldout, n_demo) if model.has_reward else None
        results["methods"][name] = res
        s = res["heldout"]["summary"]
        print(f"{name:>13}: {train_s:5.1f} s  held-out loglik {s['log_likelihood']:.3f}  "
              f"return {s['true_return']:.1f} (expert {s['expert_true_return']:.1f})")

        # behavioural cloning has no reward; IQ-Learn's reads each transition's next state
        if not args.no_downstream and (model.has_reward or model.has_transition_reward):
            t = time.perf_counter()
            reward = learned_reward_fn if model.has_reward else LearnedRewardTransform
            res["downstream"] = downstream(lambda i, m=model, f=reward: f(m, i), train, heldout,
                                           starts, n_demo, args)
            print(f"{'':>13}  downstream CQL on its learned reward: "
                  f"{time.perf_counter() - t:.1f} s")

    if not args.no_downstream:
        # the reference: CQL on the true rewards (what a perfect reward would give)
        t = time.perf_counter()
        def truth(i):
            return lambda obs, who, feats: true_reward(obs, i)

        results["downstream_true_reward"] = downstream(truth, train, heldout, starts, n_demo, args)
        print(f"{'true reward':>13}  downstream CQL: {time.perf_counter() - t:.1f} s")

    results["seconds"] = time.perf_counter() - t0
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    report = render_report(results)
    (args.out / "report.md").write_text(report)
    print(report)
    return results


def render_report(results: dict) -> str:
    """report.md: the metric tables of both splits, reward recovery and downstream CQL."""
    lines = ["# Heterogeneous CartPole", "",
             f"Config: `{json.dumps(results['config'])}`; total {results['seconds']:.0f} s.", ""]
    for split in ("train", "heldout"):
        lines += [f"## {'Training' if split == 'train' else 'Held-out'} demonstrations", "",
                  ("| method | log-likelihood | KL | Fréchet | Hausdorff | true return "
                   "| expert true return | episode length |"), "|---|---|---|---|---|---|---|---|"]
        for name, res in results["methods"].items():
            s = res[split]["summary"]
            lines.append(f"| {name} | {s['log_likelihood']:.3f} | {s['kl']:.2f} | "
                         f"{s['frechet']:.3f} | {s['hausdorff']:.3f} | {s['true_return']:.1f} | "
                         f"{s['expert_true_return']:.1f} | {s['length']:.0f} |")
        lines.append("")
    lines += ["## Reward recovery (Pearson r, every action at the held-out states)", "",
              "| method | mean over demonstrators | task part |", "|---|---|---|"]
    for name, res in results["methods"].items():
        rr = res["reward_recovery"]
        if rr is None:
            lines.append(f"| {name} | n/a (no reward posterior) | n/a |")
            continue
        task = f"{rr['task']:.3f}" if "task" in rr else "n/a"
        lines.append(f"| {name} | {rr['mean']:.3f} | {task} |")
    if "downstream_true_reward" in results:
        n_demo = len(results["downstream_true_reward"])
        lines += ["", ("## Downstream CQL (held-out episodes; ratio to the expert, per "
                       "demonstrator)"), "",
                  ("Episode-length ratio / true-return ratio of the CQL policy trained on all "
                   "training data relabelled with demonstrator i's reward."), "",
                  "| reward | " + " | ".join(f"demonstrator {i}" for i in range(n_demo)) + " |",
                  "|---|" + "---|" * n_demo]
        rows = [("true reward", results["downstream_true_reward"])]
        rows += [(name, res["downstream"]) for name, res in results["methods"].items()
                 if "downstream" in res]
        for label, d in rows:
            cells = [f"{d[i]['length_ratio']:.2f} / {d[i]['return_ratio']:.2f}" for i in sorted(d)]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"

