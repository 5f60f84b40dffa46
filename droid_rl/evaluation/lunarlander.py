"""Lunar Lander evaluation (docs/protocol.md, docs/lunarlander.md): rollouts paired with the pilots'
episodes, and their metrics.

Every learned policy is rolled out from the start of each pilot episode it is compared with
(``env.reset(seed=reset_seed)`` of ``droid/HeteroLunarLander-v0`` gives the episode's terrain,
initial push and engine noise again), and scored per episode as on CartPole:

- ``frechet``, ``kl``, ``hausdorff``: the rollout's states against the pilot's (8 dimensions);
- ``log_likelihood``: average log-likelihood of the pilot's actions under the policy (nats);
- ``true_return`` / ``expert_true_return``: return under the pilot's true reward
  ``R_i(s, a, s')`` (:func:`envs.lunarlander.true_reward`);
- ``landed``, ``crashed``: 1 where the rollout ends at rest on the pad, or crashes (their means
  over episodes are the landing and crash rates); ``length`` (steps).

A pilot's reward reads the next state and whether the step ended the episode, so the learned and
true rewards are compared at transitions: :func:`reward_recovery` at the demonstrated ones,
:func:`shaping_recovery` by figures that potential shaping cannot move
(:mod:`droid_rl.evaluation.episodic_shaping`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tensordict import TensorDictBase

from droid_rl.evaluation.metrics import (
    frechet_distance,
    hausdorff_distance,
    kde_kl_divergence,
    reward_correlation,
)
from droid_rl.evaluation.rollout import rollout_lockstep

__all__ = ["ENV_ID", "HIGHER_IS_BETTER", "METRICS", "RECOVERY_GAMMA", "episode_metrics",
           "reward_recovery", "shaping_recovery", "transitions"]

ENV_ID = "droid/HeteroLunarLander-v0"
METRICS = ("kl", "frechet", "hausdorff", "log_likelihood", "true_return", "landed", "crashed")
HIGHER_IS_BETTER = {"kl": False, "frechet": False, "hausdorff": False, "log_likelihood": True,
                    "true_return": True, "landed": True, "crashed": False}
#: EPIC's discount: the one experiment 3's CQL optimises the rewards with
RECOVERY_GAMMA = 0.99

# act(observations [k, 8], pilots [k]) -> actions [k]; log_probs(...) -> [k, 4]
ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def transitions(demos: TensorDictBase) -> tuple[np.ndarray, ...]:
    """``(observation [T, 8], action [T], next_observation [T, 8], terminated [T])`` of
    demonstrations, the arguments of :func:`envs.lunarlander.true_reward`."""
    return (demos["observation"].numpy(), demos["action"].numpy().reshape(-1),
            demos[("next", "observation")].numpy(),
            demos[("next", "terminated")].numpy().reshape(-1).astype(bool))


def episode_metrics(
    act: ActFn,
    log_probs: ActFn,
    demos: TensorDictBase,
    reset_seeds: dict[int, int],
    *,
    max_steps: int = 1000,
    demonstrators: list[int] | None = None,
) -> list[dict]:
    """Roll ``act`` out from the start of every pilot episode and score it per episode.

    Args:
        act, log_probs: the policy and its action log-probabilities.
        demos: validated Lunar Lander demonstrations (batch ``[T]``).
        reset_seeds: ``episode id -> reset seed`` (the data generator's ``reset_seed``).
        max_steps: rollout length cap.
        demonstrators: only episodes of these pilots (default: all).

    Returns:
        One dict per episode: ``episode``, ``demonstrator`` and the metrics of the module
        docstring.
    """
    from envs.lunarlander import true_reward

    episode, who = demos["episode"].numpy(), demos["demonstrator"].numpy()
    ids = [int(e) for e in np.unique(episode)
           if demonstrators is None or int(who[episode == e][0]) in demonstrators]
    demo_of = {e: int(who[episode == e][0]) for e in ids}
    rollouts = rollout_lockstep(
        ENV_ID, act, [{} for _ in ids], [demo_of[e] for e in ids], max_steps=max_steps,
        env_kwargs={"max_episode_steps": max_steps}, demonstrator_kwarg="reward_pilot",
        seeds=[reset_seeds[e] for e in ids],
    )
    obs, action, nxt, done = transitions(demos)
    chosen = log_probs(obs, who)[np.arange(len(action)), action]
    rows = []
    for e, r in zip(ids, rollouts):
        sel = episode == e
        d = demo_of[e]
        expert_states = np.concatenate([obs[sel], nxt[sel][-1:]])
        outcome = r.info.get("outcome", "truncated")
        rows.append({
            "episode": e,
            "demonstrator": d,
            "frechet": frechet_distance(r.observations, expert_states),
            "kl": kde_kl_divergence(expert_states, r.observations),
            "hausdorff": hausdorff_distance(r.observations, expert_states),
            "log_likelihood": float(chosen[sel].mean()),
            "true_return": r.total_reward,
            "expert_true_return": float(true_reward(obs[sel], action[sel], nxt[sel], done[sel], d).sum()),
            "landed": float(outcome == "landed"),
            "crashed": float(outcome == "crashed"),
            "length": r.length,
        })
    return rows


def reward_recovery(model, demos: TensorDictBase, n_demonstrators: int) -> dict:
    """Pearson r of the learned (posterior mean) and true reward at the demonstrated transitions of
    ``demos`` (a pilot's reward needs the next state, so only those are known), per pilot, and for
    the task part where the method has one (or pools its reward).

    Returns ``{"per_demonstrator": {i: r}, "mean": ..., "task": r}``.
    """
    from envs.lunarlander import true_reward

    obs, action, nxt, done = transitions(demos)
    at = np.arange(len(action))
    per = {i: reward_correlation(model.reward(obs, i)[0][at, action], true_reward(obs, action, nxt, done, i))
           for i in range(n_demonstrators)}
    out = {"per_demonstrator": per, "mean": float(np.nanmean(list(per.values())))}
    if model.has_task_reward or model.n_members == 1:
        learned = model.task_reward(obs)[0] if model.has_task_reward else model.reward(obs, 0)[0]
        out["task"] = reward_correlation(learned[at, action],
                                         true_reward(obs, action, nxt, done, 0, part="task"))
    return out


def shaping_recovery(model, episodes: TensorDictBase, episode_ids: np.ndarray,
                     n_demonstrators: int, *, seed: int) -> list[dict]:
    """Every reward of ``model`` against every pilot's true reward by the EPIC distance and the
    episode-return r (:func:`~droid_rl.evaluation.episodic_shaping.model_recovery`): one row per
    (source, pilot, metric)."""
    from droid_rl.evaluation.episodic_shaping import model_recovery
    from envs.lunarlander import true_reward

    def true(i: int):
        return lambda s, a, s2, d: true_reward(s, a, s2, d, i)

    return model_recovery(model, true, episodes, episode_ids, n_demonstrators,
                          gamma=RECOVERY_GAMMA, seed=seed)
