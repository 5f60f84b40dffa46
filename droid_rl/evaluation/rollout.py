"""Rollouts of learned policies through the Gymnasium interface, paired with expert episodes.

A rollout starts from the same initial state as the expert demonstration it is compared with
(docs/protocol.md). Several episodes run in lockstep, so the policy is evaluated once per time step for all
live episodes.

TorchRL's ``env.rollout`` with :meth:`droid_rl.evaluation.LearnedModel.policy` gives the same
trajectories (``tests/test_own_data.py`` checks the actor against :meth:`LearnedModel.act`), one
episode at a time, and is the route for users. The evaluation keeps this loop for speed: 16
CartPole episodes of 500 steps took 1.4 s here against 14.7 s through per-episode ``GymEnv``
rollouts (2 shared cores, load about 9).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from droid_rl.errors import DroidInputError

__all__ = ["Rollout", "rollout_lockstep"]

# policy(observations, demonstrators [k]) -> actions [k]; observations are [k, obs_dim], or a dict of
# such stacks for Dict observation spaces (e.g. Mars: "observation" [k, 9], "action_features" [k, 4096, F])
Policy = Callable[[np.ndarray | dict, np.ndarray], np.ndarray]


@dataclass
class Rollout:
    """One episode of a learned policy.

    Attributes:
        observations: ``[T + 1, obs_dim]`` visited states, the initial one first (for a Dict
            observation space, a dict of such stacks).
        actions: ``[T]`` actions taken.
        rewards: ``[T]`` rewards returned by the env (the demonstrator's ground truth when the env
            is made with ``demonstrator=i``).
        terminated: the episode ended in a terminal state (not by truncation).
        info: the env's ``info`` of the last step (e.g. Lunar Lander's ``outcome``).
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    info: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())


def _stack(observations: list) -> np.ndarray | dict:
    if isinstance(observations[0], dict):
        return {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    return np.stack([np.asarray(o) for o in observations])


def rollout_lockstep(
    env_id: str,
    policy: Policy,
    reset_options: Sequence[dict],
    demonstrators: Sequence[int],
    *,
    max_steps: int = 500,
    env_kwargs: dict | None = None,
    demonstrator_kwarg: str = "demonstrator",
    seed: int = 0,
    seeds: Sequence[int] | None = None,
) -> list[Rollout]:
    """Run one episode per entry of ``reset_options`` with ``policy``, all episodes in lockstep.

    Args:
        env_id: a registered Gymnasium id (e.g. ``"droid/HeteroCartPole-v0"``); the env is made
            with ``demonstrator=i`` so that it reports demonstrator ``i``'s true reward.
        policy: maps a batch of observations and demonstrator ids to actions.
        reset_options: per episode, the ``options`` of ``env.reset`` (e.g. the initial state).
        demonstrators: per episode, whose policy acts (and whose reward is reported).
        max_steps: cut episodes after this many steps.
        env_kwargs: extra arguments of ``gym.make``.
        demonstrator_kwarg: the env's constructor argument that selects whose true reward it
            reports (``"demonstrator"`` for CartPole, ``"reward_planner"`` for Mars).
        seed: reset seed of episode ``k`` is ``seed + k``.
        seeds: per episode, its own reset seed instead (a domain whose start is the reset seed's
            draw, Lunar Lander, replays a demonstration's start with it).
    """
    if len(reset_options) != len(demonstrators):
        raise DroidInputError(
            f"demonstrators: expected one per episode ({len(reset_options)}), got {len(demonstrators)}"
        )
    envs = [gym.make(env_id, **{demonstrator_kwarg: int(d)}, **(env_kwargs or {})) for d in demonstrators]
    if seeds is not None and len(seeds) != len(envs):
        raise DroidInputError(f"seeds: expected one per episode ({len(envs)}), got {len(seeds)}")
    obs, acts, rews, infos = [], [], [], [{} for _ in envs]
    for k, (env, options) in enumerate(zip(envs, reset_options)):
        o, _ = env.reset(seed=seed + k if seeds is None else int(seeds[k]), options=options)
        obs.append([o])
        acts.append([])
        rews.append([])
    live = list(range(len(envs)))
    terminated = [False] * len(envs)
    demo = np.asarray(demonstrators, dtype=np.int64)
    for _ in range(max_steps):
        if not live:
            break
        batch = _stack([obs[k][-1] for k in live])
        actions = np.asarray(policy(batch, demo[live])).reshape(-1)
        still = []
        for k, a in zip(live, actions):
            o, r, term, trunc, infos[k] = envs[k].step(int(a))
            obs[k].append(o)
            acts[k].append(int(a))
            rews[k].append(float(r))
            if term:
                terminated[k] = True
            if not (term or trunc):
                still.append(k)
        live = still
    for env in envs:
        env.close()
    return [
        Rollout(_stack(o), np.asarray(a, dtype=np.int64), np.asarray(r, dtype=np.float64), t, i)
        for o, a, r, t, i in zip(obs, acts, rews, terminated, infos)
    ]
