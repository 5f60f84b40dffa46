"""Enhancement 2's next value, four readings side by side (a study, not a preset change).

Both domains' data generators are soft-optimal (maximum-entropy), so their exact identity is
``R(s, a) = Q(s, a) - gamma V(s')`` with the *soft* value ``V(s') = (1/beta) logsumexp_b beta
Q(s', b)``. DROID's preset reads the next value as the policy's expectation ``sum_b pi(b|s')
Q(s', b)``, which is the soft value minus the policy's entropy (with 4096 Mars actions, that gap can
be nats wide), and lets the Bellman term's gradient flow through it, as the reference AVRIL does.
This study crosses the two values with the two gradient conventions and trains DROID with each,
everything else equal (the protocol's data, networks, iterations, learning rate and seed):

- ``expected/through``: ``sum_b pi(b|s') Q(s', b)``, differentiated (the preset);
- ``expected/detached``: the same value as a constant target (the semi-gradient of TD learning);
- ``soft/through``: ``(1/beta) logsumexp_b beta Q(s', b)``, differentiated;
- ``soft/detached``: the soft value as a constant target;

beside Ablation 3 (DROID without Enhancement 2: no discount, no terminal mask, ``Q(s', a')`` at the
demonstrated next action). For each it reports Experiments 1-2's metric means, the reward recovery
and the reward posterior's diagnostic at the last training step (docs/method.md, "The posterior
diagnostic"). It is not part of any Friedman test. The presets stay as docs/method.md defines them.

    python studies/next_value.py --out out/next_value                      # paper sizes, both domains
    python studies/next_value.py --domains cartpole --seeds 0 --out /tmp/nv

``OUT/next_value.json`` is rewritten after every run, with the sizes it was made at. A study
started again with the same ``--out`` and sizes skips the (domain, seed, reading) runs already in
it, so a long Mars study can be stopped and resumed; other sizes, and files of the earlier
three-reading study, are refused rather than mixed.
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

#: The readings: ``next_action/next_value_gradient`` of DROID, and Ablation 3 beside them.
READINGS = ("expected/through", "expected/detached", "soft/through", "soft/detached", "ablation_3")
#: The study's file format: 1 held the three next-action readings of revision 2's code.
STUDY_VERSION = 2


def method_of(reading: str):
    """The method config a reading trains."""
    if reading == "ablation_3":
        return get_method("ablation_3")
    next_action, gradient = reading.split("/")
    return dataclasses.replace(get_method("droid"), next_action=next_action,
                               next_value_gradient=gradient)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domains", nargs="+", choices=("cartpole", "mars"), default=["cartpole", "mars"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--quick", action="store_true", help="the protocol's quick sizes instead of the paper's")
    p.add_argument("--out", type=Path, default=Path("out/next_value"))
    return p.parse_args(argv)


def run(domain_name: str, seed: int, reading: str, data: dict, config: ProtocolConfig) -> dict:
    """Train one reading and score it like the protocol scores a method."""
    domain = get_domain(domain_name)
    iterations, batch = domain.training_sizes(config)
    torch.manual_seed(seed)
    net = {k: v for k, v in data["net"].items()}
    loss = method_of(reading).create(**net)
    history = train_offline(loss, data["train"], training=TrainingConfig(
        iterations=iterations, lr=config.lr, batch_size=batch, seed=seed), progress=False)
    model = LearnedModel(loss)
    out = {"domain": domain_name, "seed": seed, "reading": reading}
    for key in ("reward_log_std", "reward_log_std_at_bound"):  # at the last training step
        out[key] = history[-1][key]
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
        if kept.get("version") != STUDY_VERSION:
            raise SystemExit(f"error: --out: {path} holds the earlier next-value study's runs; "
                             "use another folder")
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
                path.write_text(json.dumps({"version": STUDY_VERSION, "sizes": sizes(config),
                                            "rows": rows, "seconds": seconds}, indent=1))
    print(table(rows))
    return rows


def table(rows: list[dict]) -> str:
    """Means over seeds per domain and reading, one column per metric."""
    lines = []
    for domain_name in dict.fromkeys(r["domain"] for r in rows):
        keys = [k for k in next(r for r in rows if r["domain"] == domain_name)
                if "/" in k or k.startswith("reward_")]
        lines += [f"**{domain_name}**", "", "| reading | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
        for reading in READINGS:
            sel = [r for r in rows if r["domain"] == domain_name and r["reading"] == reading]
            if not sel:
                continue
            lines.append(f"| {reading} | " + " | ".join(f"{np.nanmean([r[k] for r in sel]):.3f}" for k in keys) + " |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
