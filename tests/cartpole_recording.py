"""One recorded CartPole-v1 episode in the schema's arrays (docs/schema.md), for the tests that
build a user's data set from a controller: tests/test_benchmark_own_data.py and
tests/test_env_rollouts.py."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def record_episode(env, reset_seed: int, choose: Callable[[np.ndarray], int], *,
                   demonstrator: int, episode: int) -> dict[str, np.ndarray]:
    """Reset ``env`` with ``reset_seed`` and act by ``choose(observation) -> action`` until the env
    ends the episode: ``[T]``-long schema arrays, the env's rewards as ``next/reward`` ``[T]``."""
    obs, _ = env.reset(seed=reset_seed)
    states, actions, rewards = [obs], [], []
    while True:
        action = choose(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        states.append(obs)
        actions.append(action)
        rewards.append(reward)
        if terminated or truncated:
            break
    s, a, t = np.array(states), np.array(actions), len(actions)
    last = np.arange(t) == t - 1
    return {"observation": s[:-1], "action": a, "next/observation": s[1:],
            "next/action": np.append(a[1:], a[-1]), "next/terminated": last & terminated,
            "next/done": last, "next/reward": np.array(rewards, np.float32),
            "demonstrator": np.full(t, demonstrator, np.int64), "episode": np.full(t, episode),
            "step": np.arange(t)}
