"""Enhancement 2's three readings of the next value, side by side (a study, not a preset change).

Both domains' data generators are soft-optimal (maximum-entropy), so their exact identity is
``R(s, a) = Q(s, a) - gamma V(s')`` with the *soft* value ``V(s') = (1/beta) logsumexp_b beta
Q(s', b)``. DROID's preset reads the next value as the policy's expectation ``sum_b pi(b|s')
Q(s', b)``, which is the soft value minus the policy's entropy (with 4096 Mars actions, that gap can
be nats wide). This study trains DROID with each reading, everything else equal (the protocol's
data, networks, iterations, learning rate and seed):

- ``demonstrated``: ``Q(s', a')`` at the demonstrated next action;
- ``expected``: ``sum_b pi(b|s') Q(s', b)`` (the preset);
- ``soft``: ``(1/beta) logsumexp_b beta Q(s', b)``;

and reports Experiments 1-2's metric means and the reward recovery. It is not part of any Friedman
test. The presets stay as docs/method.md defines them.

    python studies/next_value.py --out out/next_value                      # paper sizes, both domains
    python studies/next_value.py --domains cartpole --seeds 0 --out /tmp/nv

``OUT/next_value.json`` is rewritten after every run, with the sizes it was made at. A study
started again with the same ``--out`` and sizes skips the (domain, seed, reading) runs already in
it, so a long Mars study can be stopped and resumed; other sizes are refused rather than mixed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from droid_rl.evaluation import LearnedModel
from droid_rl.methods import get_method
from droid_rl.protocol import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import EXP1, EXP2
from droid_rl.training import TrainingConfig, train_offline

READINGS = ("demonstrated", "expected", "soft")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domains", nargs="+", choices=("cartpole", "mars"), default=["cartpole", "mars"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--quick", action="store_true", help="the protocol's quick sizes instead of the paper's")
    p.add_argument("--out", type=Path, default=Path("out/next_value"))
    return p.parse_args(argv)


def run(domain_name: str, seed: int, reading: str, data: dict, config: ProtocolConfig) -> dict:
    """Train DROID with one next-value reading and score it like the protocol scores a method."""
    domain = get_domain(domain_name)
    iterations, batch = domain.training_sizes(config)
    torch.manual_seed(seed)
    method = dataclasses.replace(get_method("droid"), next_action=reading)
    net = {k: v for k, v in data["net"].items()}
    loss = method.create(**net)
    train_offline(loss, data["train"], training=TrainingConfig(iterations=iterations, lr=config.lr,
                                                               batch_size=batch, seed=seed), progress=False)
    model = LearnedModel(loss)
    out = {"domain": domain_name, "seed": seed, "reading": reading}
    for experiment, split in ((EXP1, "train"), (EXP2, "heldout")):
        rows = domain.score((model.act, model.log_probs), data[split], data, seed=seed, config=config)
        for m in domain.metrics:
            out[f"{experiment}/{m}"] = float(np.mean([r[m] for r in rows]))
    recovery = domain.reward_recovery(model, data["heldout"], config)
    out["reward_r_mean"] = float(recovery["mean"])
    out["reward_r_task"] = float(recovery.get("task", float("nan")))
    return out


def sizes(config: ProtocolConfig) -> dict:
    """The settings a run depends on (the config without the seeds)."""
    return {k: v for k, v in config.as_dict().items() if k != "seeds"}


def main(argv=None) -> list[dict]:
    args = parse_args(argv)
    torch.set_num_threads(1)
    config = (ProtocolConfig.quick if args.quick else ProtocolConfig.paper)(seeds=tuple(args.seeds))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "next_value.json"
    rows, seconds = [], 0.0
    if path.exists():  # resume: keep the runs already made at these sizes
        kept = json.loads(path.read_text())
        if kept.get("sizes") != sizes(config):
            raise SystemExit(f"error: --out: {path} holds runs at other sizes; use another folder")
        rows, seconds = kept["rows"], kept["seconds"]
    done = {(r["domain"], r["seed"], r["reading"]) for r in rows}
    for domain_name in args.domains:
        for seed in args.seeds:
            todo = [r for r in READINGS if (domain_name, seed, r) not in done]
            if not todo:
                continue
            data = get_domain(domain_name).prepare(seed, config)
            for reading in todo:
                start = time.time()
                rows.append(run(domain_name, seed, reading, data, config))
                seconds += time.time() - start
                print(json.dumps(rows[-1]), flush=True)
                path.write_text(json.dumps({"sizes": sizes(config), "rows": rows, "seconds": seconds}, indent=1))
    print(table(rows))
    return rows


def table(rows: list[dict]) -> str:
    """Means over seeds per domain and reading, one column per metric."""
    lines = []
    for domain_name in dict.fromkeys(r["domain"] for r in rows):
        keys = [k for k in next(r for r in rows if r["domain"] == domain_name) if "/" in k or k.startswith("reward_r")]
        lines += [f"**{domain_name}**", "", "| reading | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
        for reading in READINGS:
            sel = [r for r in rows if r["domain"] == domain_name and r["reading"] == reading]
            lines.append(f"| {reading} | " + " | ".join(f"{np.nanmean([r[k] for r in sel]):.3f}" for k in keys) + " |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
