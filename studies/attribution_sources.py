"""Which learned quantity names what a Mars planner weighs? The ground-truth check, per source.

For every synthetic planner the feature groups are ranked by mean |Shapley value| (the game of
:mod:`droid_rl.explain.shapley`: same held-out states, candidates and candidate-mean baseline) of
six learned quantities of one trained DROID model, and compared with the ranking of the planner's
true strategy reward:

- ``reward_strategy``, ``reward_total``: the reward network's posterior mean (strategy part, total);
- ``reward_total_minus_mean``: the total minus its mean over the planners;
- ``q_strategy``, ``q_total``, ``q_total_minus_mean``: the same for the action values ``Q_i``.

It prints, per quantity, how many planners' true top group ranks first, and the ranks, for all
evaluation states and for the two decisions apart (docs/explain.md, "What the attributions
explain").

    python studies/attribution_sources.py --out out/attribution_sources.json
    python studies/attribution_sources.py --model out/attribution_check/droid_check.pt \\
        --heldout default

Without ``--model`` it trains DROID as ``droid-rl check-attributions`` did before it moved to the
dataset's default split: ``--heldout planners`` (one held-out sol per planner), 163 sols of
256 x 256 cells, 1000 steps of batch 16 at ``--lr`` (1e-3).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from droid_rl.explain import (
    as_model,
    check_states,
    group_importance,
    q_value_part,
    ranking,
    reward_part,
    true_value_fn,
)
from droid_rl.explain.quick import train_mars_model
from droid_rl.methods import load_method
from envs.mars import PLANNERS, TerrainParams, generate_sols


def quantities(m, i: int, n_planners: int) -> dict:
    """The six learned value functions of planner ``i`` (``(obs, feats) -> [B, M]``)."""
    def total_reward(j):
        return lambda o, f: reward_part(m, j, "total", o, f)[0]

    def total_q(j):
        return lambda o, f: q_value_part(m, j, "total", o, f)

    def minus_mean(make):
        return lambda o, f: make(i)(o, f) - torch.stack([make(j)(o, f)
                                                         for j in range(n_planners)]).mean(0)

    return {
        "reward_strategy": lambda o, f: reward_part(m, i, "strategy", o, f)[0],
        "reward_total": total_reward(i),
        "reward_total_minus_mean": minus_mean(total_reward),
        "q_strategy": lambda o, f: q_value_part(m, i, "strategy", o, f),
        "q_total": total_q(i),
        "q_total_minus_mean": minus_mean(total_q),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=None, help="a trained Mars DROID model")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (0)")
    p.add_argument("--n-sols", type=int, default=163)
    p.add_argument("--terrain-cells", type=int, default=256)
    p.add_argument("--heldout", choices=("planners", "default"), default="planners",
                   help="the split: one held-out sol per planner, or the dataset's default")
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-sols", type=int, default=16)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    params = TerrainParams(shape=(a.terrain_cells, a.terrain_cells), cell_size=0.5)
    n_planners = len(PLANNERS)
    heldout = n_planners if a.heldout == "planners" else None
    if a.model is None:
        loss, data = train_mars_model(n_sols=a.n_sols, n_planners=n_planners, seed=a.seed,
                                      terrain_params=params, iterations=a.iterations,
                                      batch_size=16, lr=a.lr, n_heldout=heldout)
        sols = data["sols"]
    else:
        loss = load_method(a.model)
        sols = generate_sols(a.n_sols, n_planners, a.seed, n_heldout=heldout, terrain_params=params)
    m = as_model(loss)
    ids = sols.split_ids("heldout")[: a.eval_sols]
    obs, feats = check_states(sols, ids)
    print(f"evaluation: {len(obs)} states from {len(ids)} sols")
    step = np.tile([0, 1], len(ids))  # check_states gives each sol's step-0 then step-1 state
    res: dict = {}
    for states, sel in (("all", slice(None)), ("step0", step == 0), ("step1", step == 1)):
        o, f = obs[sel], feats[sel]
        for i in range(n_planners):
            truth = ranking(group_importance(true_value_fn(i, "strategy"), o, f))
            if not truth:  # no strategy ("direct")
                continue
            for name, fn in quantities(m, i, n_planners).items():
                imp = group_importance(fn, o, f)
                learned = ranking(imp)
                res.setdefault(states, {}).setdefault(name, {})[PLANNERS[i].name] = {
                    "true_top": truth[0], "learned_top": learned[0],
                    "rank": learned.index(truth[0]) + 1, "learned": imp}
    for states, per in res.items():
        print(f"states: {states}")
        for name, rows in per.items():
            ranks = [r["rank"] for r in rows.values()]
            print(f"  {name:>24}: ranked first for {ranks.count(1)} of {len(ranks)}, ranks {ranks}")
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
