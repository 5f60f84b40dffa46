"""Is a learned Mars reward wrong, or only shaped? Step-reward vs path-return correlation.

The benchmark's reward recovery (``droid_rl.evaluation.mars.reward_recovery``) is the Pearson r of
learned and true rewards at every action of the held-out states. An AVRIL-type reward is identified
only up to potential shaping, ``R'(s, a) = R(s, a) + Φ(s') − Φ(s)``
(docs/findings/reward_shaping.md), and on Mars the next state ``s'`` is the chosen waypoint, so
``Φ(s')`` differs from action to action: a perfectly shaped reward can have a low, even negative,
step r. Over a whole episode shaping telescopes. A Mars
episode is ``start → midpoint m → end w`` with the terminal state's potential 0, so the return of
the path ``(m, w)`` is (the metrics live in ``droid_rl.evaluation.shaping``)

    G'(m, w) = R'(s0, m) + R'(s1(m), w) = G(m, w) − Φ(s0),

the same for every path of a sol up to one constant. The *return r* below is the Pearson r, pooled
over the held-out sols, of learned and true path returns centred per sol. It is exactly invariant
to shaping (and to positive scaling), so a method with a low step r and a high return r learned the
right preferences over paths, only shaped; a low return r means it did not.

The reward head is not the only reward a method implies. Its policy ``π = softmax(β Q)`` implies one
through the Bellman identity, ``r_Q(s, a) = Q(s, a) − E_{a'~π} Q(s', a')`` (0 after the terminal
step); on Mars the next state of every sampled midpoint is known, so ``r_Q`` can be scored on the
same paths (``q_return_r``, ``q_demo_rank``). If the Q-implied reward ranks paths well while the
reward head does not, the preferences were learned, but into the policy and not into the reward.

Paths: for each held-out sol, ``--midpoints`` midpoints drawn uniformly from the 4096 waypoints,
and for each of them every one of the 4096 end waypoints (undiscounted returns, like the benchmark's
``true_return``). Both correlations use the learned reward's posterior mean of the sol's own planner.

    python studies/reward_shaping.py [--sols 48] [--planners 8] [--iterations 300] [--midpoints 32]
                                     [--methods avril_batch avril_single msrd droid] [--seed 0] [--out DIR]

Also, per planner, where a reward ranks the planner's own demonstrated path among the sampled
paths of its sol (``demo_rank``: the fraction of sampled paths with a lower return; ``true_demo_rank``
for the true reward, for comparison).

Prints one row per method (means over the planners) and writes ``DIR/reward_shaping.json`` with the
per-planner values.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

import envs  # noqa: F401  (registers droid/MarsPathPlanning-v0)
from droid_rl.data import make_demonstrations
from droid_rl.evaluation import LearnedModel
from droid_rl.evaluation import mars as mars_eval
from droid_rl.evaluation.shaping import (
    demonstrated_rank,
    q_returns,
    return_correlation,
    reward_returns,
    sol_paths,
)
from droid_rl.methods import METHODS, PAPER_METHODS, get_method, network_inputs
from droid_rl.training import TrainingConfig, train_offline
from envs.mars import generate_demonstrations, generate_sols
from envs.mars.grid import N_ACTIONS
from envs.mars.planners import true_reward

KEYS = ("step_r", "return_r", "demo_rank", "q_return_r", "q_demo_rank", "true_demo_rank")


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sols", type=int, default=48)
    p.add_argument("--planners", type=int, default=8)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--midpoints", type=int, default=32, help="midpoints sampled per held-out sol")
    p.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=list(PAPER_METHODS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("out/reward_shaping"))
    args = p.parse_args(argv)
    if args.planners < 2 or args.sols < 2 * args.planners or min(args.iterations, args.batch_size) < 1:
        p.error("expected --planners >= 2, --sols >= 2 * planners, --iterations and --batch-size >= 1")
    if not 2 <= args.midpoints <= N_ACTIONS:
        p.error(f"expected 2 <= --midpoints <= {N_ACTIONS}")
    torch.set_num_threads(1)

    # 1. data, split and the network sizes every method shares (as the benchmark, droid_rl.protocol, does)
    sols = generate_sols(args.sols, args.planners, args.seed)
    raw = generate_demonstrations(sols)
    train, heldout = (make_demonstrations(raw[k], n_actions=N_ACTIONS, n_demonstrators=args.planners)
                      for k in ("train", "heldout"))
    net = network_inputs(train, n_actions=N_ACTIONS, n_demonstrators=args.planners)
    # 2. the held-out sols' sampled paths, shared by every method
    paths = sol_paths(heldout, sols, args.midpoints, args.seed)

    rows = []
    for name in args.methods:
        # 3. train the method exactly as the benchmark does
        torch.manual_seed(args.seed)
        loss = get_method(name).create(**net)
        training = TrainingConfig(iterations=args.iterations, batch_size=args.batch_size,
                                  seed=args.seed)
        train_offline(loss, train, training=training, progress=False)
        model = LearnedModel(loss)
        # 4. step r (the benchmark's reward recovery) and return r, per planner
        step_r = mars_eval.reward_recovery(model, heldout, args.planners)["per_demonstrator"]
        row = {"method": name, "per_planner": {}}
        for i in range(args.planners):
            def learned(s, f, i=i, model=model):
                return model.reward(s, np.full(len(s), i), f)[0]

            def q(s, f, i=i, model=model):
                return model.q_values(s, np.full(len(s), i), f)

            def true(s, f, i=i):
                return true_reward(f, s, i)

            truth, implied = reward_returns(true), q_returns(q, float(model.inverse_temperature))
            own = [p for p in paths if p["planner"] == i]  # the planner's own demonstrations
            row["per_planner"][i] = {
                "step_r": step_r[i],
                "return_r": return_correlation(reward_returns(learned), truth, paths),
                "demo_rank": demonstrated_rank(reward_returns(learned), own),
                "q_return_r": return_correlation(implied, truth, paths),
                "q_demo_rank": demonstrated_rank(implied, own),
                "true_demo_rank": demonstrated_rank(truth, own),
            }
        for key in KEYS:
            row[key] = float(np.nanmean([v[key] for v in row["per_planner"].values()]))
        print(f"{name:14s} " + "  ".join(f"{k} {row[k]:+.3f}" for k in KEYS), flush=True)
        rows.append(row)

    args.out.mkdir(parents=True, exist_ok=True)
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    (args.out / "reward_shaping.json").write_text(json.dumps({"config": config, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
