"""Time ``K`` CartPole CQL runs trained one at a time (``train_cql``) against the same runs
trained stacked (``train_cql_stacked``), and check that both give the same policies bit for bit.

The runs are what Experiment 3 trains on one CartPole unit: the same transitions relabelled with
``K`` different rewards, the same seed, batch 256, two hidden layers of 64, 51 atoms. The data are
random CartPole-shaped transitions (4 observations, 2 actions, episodes of ``--episode-steps``
steps ending in a terminal state); a step's cost does not depend on their values.

The two ways alternate ``--repeats`` times (alone, stacked, alone, ...) so that load from other
processes hits both alike; ``speedup_stacked`` is the median over the repeats of the ratio of the
two timed in the same repeat.

    OMP_NUM_THREADS=1 python benchmarks/cql_stack.py [--runs 12] [--iterations 300] [--repeats 3]

The last line printed is one JSON object: ``runs``, ``iterations``, ``alone_ms_per_run_step``
and ``stacked_ms_per_run_step`` (medians), ``speedup_stacked`` and ``bitwise`` (every run's
parameters equal between the two ways, in every repeat).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from droid_rl.data import make_demonstrations, relabel_rewards
from droid_rl.downstream import train_cql, train_cql_stacked


def cartpole_shaped(episodes: int, steps: int, seed: int = 0):
    """Random demonstrations of CartPole's shape: 4 demonstrators, ``episodes x steps`` transitions."""
    rng = np.random.default_rng(seed)
    t = episodes * steps
    step = np.tile(np.arange(steps), episodes)
    last = step == steps - 1
    raw = {
        "observation": rng.normal(size=(t, 4)).astype(np.float32),
        "action": rng.integers(0, 2, t),
        "next/observation": rng.normal(size=(t, 4)).astype(np.float32),
        "next/action": rng.integers(0, 2, t),
        "next/terminated": last.copy(),
        "next/done": last.copy(),
        "demonstrator": np.repeat(np.arange(episodes) % 4, steps),
        "episode": np.repeat(np.arange(episodes), steps),
        "step": step,
    }
    return make_demonstrations(raw, n_actions=2)


def relabelled(demos, k: int) -> list:
    """``k`` relabellings, each reward a different linear function of the state (per action)."""
    weights = torch.randn(k, 4, 2, generator=torch.Generator().manual_seed(1))
    return [relabel_rewards(demos, lambda obs, who, feats, w=w: obs @ w.numpy()) for w in weights]


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=12)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--episodes", type=int, default=80)
    p.add_argument("--episode-steps", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    runs = relabelled(cartpole_shaped(args.episodes, args.episode_steps), args.runs)
    settings = dict(n_actions=2, iterations=args.iterations, batch_size=256, seed=0, lr=1e-3,
                    cql_weight=0.001)
    alone_s, stacked_s, ratios, bitwise = [], [], [], True
    for _ in range(args.repeats):
        t = time.perf_counter()
        alone = [train_cql(run, **settings) for run in runs]
        alone_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        stacked = train_cql_stacked(runs, **settings)
        stacked_s.append(time.perf_counter() - t)
        ratios.append(alone_s[-1] / stacked_s[-1])
        for a, b in zip(alone, stacked):
            sa, sb = a.actor.state_dict(), b.actor.state_dict()
            bitwise &= all(torch.equal(sa[n], sb[n]) for n in sa)
        print(f"alone {alone_s[-1]:.2f} s, stacked {stacked_s[-1]:.2f} s, ratio {ratios[-1]:.2f}",
              flush=True)
    run_steps = args.runs * args.iterations
    result = {
        "runs": args.runs,
        "iterations": args.iterations,
        "alone_ms_per_run_step": round(statistics.median(alone_s) / run_steps * 1e3, 3),
        "stacked_ms_per_run_step": round(statistics.median(stacked_s) / run_steps * 1e3, 3),
        "speedup_stacked": round(statistics.median(ratios), 3),
        "bitwise": bool(bitwise),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
