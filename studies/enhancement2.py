"""Which part of Enhancement 2 moves DROID's CartPole results: the discount or the expected next value.

Enhancement 2 (droid-rl's interpretation, docs/method.md#avril) has three parts: the discount gamma = 0.99, the
terminal mask and the policy-expected next value ``V(s') = sum_b pi(b|s') Q(s', b)`` instead of the
demonstrated next action's ``Q(s', a')``. CartPole's experts never fail, so the mask does nothing
there; this recipe trains DROID with each combination of the other two (and AVRIL Single as the
reference baseline), all alike, and prints the training- and held-out-episode means of the
benchmark's CartPole metrics.

    python studies/enhancement2.py [--seeds 0 1 2] [--lr 1e-3] [--iterations 3000] [--out DIR]

Writes ``DIR/enhancement2.json`` (every row) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

import envs  # noqa: F401  (registers the environments)
from droid_rl.data import make_demonstrations
from droid_rl.evaluation import LearnedModel
from droid_rl.evaluation import cartpole as cartpole_eval
from droid_rl.methods import get_method, network_inputs
from droid_rl.training import TrainingConfig, train_offline
from envs.cartpole import generate_demonstrations

METRICS = ("kl", "frechet", "hausdorff", "log_likelihood", "true_return")
#: label -> (preset, gamma, next_action); None keeps the preset's own value
VARIANTS = {
    "AVRIL Single": ("avril_single", None, None),
    "DROID (gamma 0.99, expected next value)": ("droid", None, None),
    "DROID, gamma 0.99, demonstrated next action": ("droid", 0.99, "demonstrated"),
    "DROID, gamma 1, expected next value": ("droid", 1.0, "expected"),
    "DROID, gamma 1, demonstrated next action": ("droid", 1.0, "demonstrated"),
}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, every variant alike")
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--train", type=int, default=40, help="training episodes")
    p.add_argument("--heldout", type=int, default=20, help="held-out episodes")
    p.add_argument("--max-steps", type=int, default=500, help="episode length cap")
    p.add_argument("--out", type=Path, default=Path("out/enhancement2"))
    a = p.parse_args(argv)
    if a.iterations < 1 or not a.lr > 0 or min(a.train, a.heldout) < 8 or a.max_steps < 2:
        p.error("expected --iterations >= 1, --lr > 0, --train/--heldout >= 8, --max-steps >= 2")
    return a


def build(label: str, net: dict):
    preset, gamma, next_action = VARIANTS[label]
    changes = {k: v for k, v in (("gamma", gamma), ("next_action", next_action)) if v is not None}
    return dataclasses.replace(get_method(preset), **changes).create(**net)


def main(argv=None) -> list[dict]:
    args = parse_args(argv)
    torch.set_num_threads(1)  # tiny networks: one thread is faster and keeps runs reproducible
    rows = []
    for seed in args.seeds:
        raw = generate_demonstrations(n_train=args.train, n_heldout=args.heldout, seed=seed,
                                      max_steps=args.max_steps)
        train, heldout = (make_demonstrations(raw[k], n_actions=2) for k in ("train", "heldout"))
        net = network_inputs(train, n_actions=2, n_demonstrators=4)
        for label in VARIANTS:
            torch.manual_seed(seed)
            loss = build(label, net)
            training = TrainingConfig(iterations=args.iterations, lr=args.lr, batch_size=256,
                                      seed=seed)
            train_offline(loss, train, training=training, progress=False)
            model = LearnedModel(loss)
            row = {"seed": seed, "variant": label, "gamma": loss.gamma, "next_action": loss.next_action}
            for split_name, split in (("train", train), ("heldout", heldout)):
                metrics = cartpole_eval.episode_metrics(model.act, model.log_probs, split, raw["initial_state"],
                                                        max_steps=args.max_steps, seed=seed)
                for m in METRICS:
                    row[f"{split_name}_{m}"] = float(np.mean([r[m] for r in metrics]))
            rows.append(row)
            print(f"seed {seed}: {label}: " + ", ".join(f"{m} {row['train_' + m]:.3f}" for m in METRICS), flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "enhancement2.json").write_text(json.dumps({"config": {k: str(v) for k, v in vars(args).items()},
                                                             "rows": rows}, indent=1))
    print(f"\nMeans over seeds {args.seeds} (lr {args.lr}, {args.iterations} iterations):\n")
    print("| variant | split | " + " | ".join(METRICS) + " |")
    print("|---|---|" + "---:|" * len(METRICS))
    for label in VARIANTS:
        for split_name in ("train", "heldout"):
            means = [np.mean([r[f"{split_name}_{m}"] for r in rows if r["variant"] == label]) for m in METRICS]
            print(f"| {label} | {split_name} | " + " | ".join(f"{v:.3f}" for v in means) + " |")
    return rows


if __name__ == "__main__":
    main()
