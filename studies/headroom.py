"""How much room each metric leaves: the ceiling and floor reference rows alone, no learned method.

For each domain and seed, on the protocol's demonstrations (training demonstrations for
Experiment 1, held-out ones for Experiments 2 and 3), this scores

- the ceiling: the demonstrators' own soft-optimal policies (greedy, with their generating
  log-probabilities), and
- the floor: a uniform-random policy,

with the protocol's own metric code, and says per metric whether the ceiling is significantly
better than the floor (:func:`droid_rl.stats.headroom.separates`). A metric on which they cannot be
told apart is too close to separate any methods, which all lie between them. Nothing here trains
or looks at a learned model, so its findings may justify a change of the domain.

    python studies/headroom.py --out docs/runs/headroom
    python studies/headroom.py --domains mars --mars-sols 64 --mars-planners 8 --out /tmp/headroom
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from droid_rl.protocol import ProtocolConfig
from droid_rl.protocol.domains import get_domain
from droid_rl.protocol.experiments import REFERENCE_ROWS
from droid_rl.stats.headroom import separates


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domains", nargs="+", choices=("cartpole", "mars"), default=["cartpole", "mars"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--cartpole-train", type=int, default=40)
    p.add_argument("--cartpole-heldout", type=int, default=20)
    p.add_argument("--cartpole-max-steps", type=int, default=500)
    p.add_argument("--mars-sols", type=int, default=163)
    p.add_argument("--mars-planners", type=int, default=8)
    p.add_argument("--out", type=Path, default=Path("out/headroom"))
    return p.parse_args(argv)


def score(domain_name: str, seed: int, args) -> dict:
    """``{split: {"ceiling": rows, "floor": rows}}`` for the two splits of one seed: the protocol's
    data job, reference policies and scoring (:mod:`droid_rl.protocol`) at the study's sizes."""
    config = ProtocolConfig.paper(
        cartpole_train=args.cartpole_train, cartpole_heldout=args.cartpole_heldout,
        cartpole_max_steps=args.cartpole_max_steps, cartpole_cql_coverage_episodes=0,
        mars_sols=args.mars_sols, mars_planners=args.mars_planners)
    domain = get_domain(domain_name)
    data = domain.prepare(seed, config)
    policies = domain.reference_policies(data, seed)
    return {split: {name: domain.score(policies[name], data[split], data, seed=seed, config=config)
                    for name in REFERENCE_ROWS}
            for split in ("train", "heldout")}


def main(argv=None) -> dict:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    lines = []
    for domain in args.domains:
        d = get_domain(domain)
        for seed in args.seeds:
            start = time.time()
            scored = score(domain, seed, args)
            for split, rows in scored.items():
                for m in d.metrics:
                    s = separates([r[m] for r in rows["ceiling"]], [r[m] for r in rows["floor"]],
                                  higher_is_better=d.higher_is_better[m])
                    spread = float(np.std([r[m] for r in rows["ceiling"]]))
                    out.setdefault(domain, {}).setdefault(str(seed), {}).setdefault(split, {})[m] = {**s, "ceiling_sd": spread}
                    lines.append(f"| {domain} | {seed} | {split} | {m} | {s['ceiling']:.3f} | {s['floor']:.3f} "
                                 f"| {s['p_value']:.2g} | {'yes' if s['separates'] else '**no**'} |")
            out[domain][str(seed)]["seconds"] = round(time.time() - start, 1)
    table = ["| domain | seed | demonstrations | metric | ceiling | floor | p (Wilcoxon) | separates |",
             "|---|---|---|---|---|---|---|---|", *lines]
    (args.out / "headroom.json").write_text(json.dumps(out, indent=1) + "\n")
    (args.out / "headroom.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))
    return out


if __name__ == "__main__":
    main()
