"""Measure the pilots: who scores best on whose reward, how often each lands and crashes.

``python -m envs.lunarlander.measure [--episodes 30] [--seed 0] [--max-steps 1000]`` flies every
pilot from the same reset seeds (common random numbers: the pilots meet the same terrains and
initial pushes) and prints, as markdown,

- the rationality matrix: row ``i``, column ``j`` is the mean +- s.e.m. over pilot ``j``'s episodes
  of the undiscounted return under pilot ``i``'s reward ``R_i``; a pilot is rational for its own
  reward when the diagonal is the largest entry of its row;
- per pilot: the landing rate (at rest on the pad), rest off the pad, crash and out-of-bounds rate,
  truncation rate, and the mean episode length.

:func:`episode_features` gives the per-episode features (mean and standard deviation of every
observation dimension) that docs/lunarlander.md's PERMANOVA reads.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs.lunarlander import pilots
from envs.lunarlander.dataset import _concat, _episode_arrays, rollout_pilots
from envs.lunarlander.env import MAX_EPISODE_STEPS

OUTCOMES = ("landed", "rest_off_pad", "crashed", "out_of_bounds", "truncated")


def fly(n_per_pilot: int, seed: int = 0, max_steps: int = MAX_EPISODE_STEPS,
        beta: float = pilots.DEFAULT_BETA) -> tuple[dict[str, np.ndarray], list[str]]:
    """``n_per_pilot`` episodes of every pilot from the same reset seeds.

    Returns ``(arrays, outcomes)``: schema arrays (:data:`envs.lunarlander.dataset.SCHEMA_KEYS`) of
    all episodes, pilot ``j``'s ``k``-th episode having id ``j * n_per_pilot + k``, and each
    episode's outcome.
    """
    init_rng, action_rng = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, 7]).spawn(2))
    seeds = init_rng.integers(0, 2**31 - 1, size=n_per_pilot)
    ids = np.repeat(np.arange(pilots.N_PILOTS), n_per_pilot)
    episodes = rollout_pilots(np.tile(seeds, pilots.N_PILOTS), ids, action_rng, max_steps, beta)
    arrays = _concat([_episode_arrays(ep, k, int(d)) for k, (ep, d) in enumerate(zip(episodes, ids))])
    return arrays, [ep["outcome"] for ep in episodes]


def episode_returns(arrays: dict[str, np.ndarray], reward_pilot: int, part: str = "total") -> np.ndarray:
    """``[E]`` undiscounted return of every episode (in id order) under ``R_reward_pilot``."""
    r = pilots.true_reward(arrays["observation"], arrays["action"], arrays["next/observation"],
                           arrays["next/terminated"], reward_pilot, part=part)
    episodes, inverse = np.unique(arrays["episode"], return_inverse=True)
    return np.bincount(inverse, weights=r, minlength=episodes.size)


def episode_pilots(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """``[E]`` pilot of every episode, in id order."""
    _, first = np.unique(arrays["episode"], return_index=True)
    return np.asarray(arrays["demonstrator"])[first]


def reward_matrix(arrays: dict[str, np.ndarray], part: str = "total") -> tuple[np.ndarray, np.ndarray]:
    """``(mean, sem)``, each ``[N, N]``: row ``i`` = reward of pilot ``i``, column ``j`` = pilot
    ``j``'s episodes; the mean and standard error of the mean of the episode returns."""
    who = episode_pilots(arrays)
    mean = np.zeros((pilots.N_PILOTS, pilots.N_PILOTS))
    sem = np.zeros_like(mean)
    for i in range(pilots.N_PILOTS):
        ret = episode_returns(arrays, i, part)
        for j in range(pilots.N_PILOTS):
            x = ret[who == j]
            mean[i, j] = x.mean()
            sem[i, j] = x.std(ddof=1) / np.sqrt(x.size) if x.size > 1 else np.nan
    return mean, sem


def episode_features(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """``[E, 16]`` per-episode features, in id order: the mean of each of the 8 observation
    dimensions over the episode's steps, then their standard deviations."""
    _, inverse, counts = np.unique(arrays["episode"], return_inverse=True, return_counts=True)
    obs = np.asarray(arrays["observation"], dtype=np.float64)
    e = counts.size
    mean = np.stack([np.bincount(inverse, obs[:, d], e) for d in range(obs.shape[1])], 1) / counts[:, None]
    sq = np.stack([np.bincount(inverse, obs[:, d] ** 2, e) for d in range(obs.shape[1])], 1) / counts[:, None]
    return np.concatenate([mean, np.sqrt(np.maximum(sq - mean**2, 0.0))], axis=1)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=30, help="episodes per pilot")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=MAX_EPISODE_STEPS)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    arrays, outcomes = fly(args.episodes, args.seed, args.max_steps)
    elapsed = time.perf_counter() - start
    names = [p.name for p in pilots.DEFAULT_PILOTS]
    mean, sem = reward_matrix(arrays)
    print(f"{args.episodes} episodes per pilot, seed {args.seed}, max_steps {args.max_steps}, "
          f"{arrays['step'].size} steps flown in {elapsed:.1f} s\n")
    print("| reward \\ pilot | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for i, name in enumerate(names):
        cells = [(f"**{mean[i, j]:.1f} ± {sem[i, j]:.1f}**" if j == i else
                  f"{mean[i, j]:.1f} ± {sem[i, j]:.1f}") for j in range(len(names))]
        print(f"| R_{name} | " + " | ".join(cells) + " |")
    task, task_sem = reward_matrix(arrays, "task")
    print("\n| pilot | task return | " + " | ".join(OUTCOMES) + " | mean length |")
    print("|---" * (len(OUTCOMES) + 3) + "|")
    who = episode_pilots(arrays)
    _, lengths = np.unique(arrays["episode"], return_counts=True)
    outcomes_arr = np.array(outcomes)
    for j, name in enumerate(names):
        rates = [np.mean(outcomes_arr[who == j] == o) for o in OUTCOMES]
        print(f"| {name} | {task[0, j]:.1f} ± {task_sem[0, j]:.1f} | "
              + " | ".join(f"{r:.2f}" for r in rates) + f" | {lengths[who == j].mean():.0f} |")


if __name__ == "__main__":
    main()


__all__ = ["OUTCOMES", "episode_features", "episode_pilots", "episode_returns", "fly",
           "main", "reward_matrix"]
