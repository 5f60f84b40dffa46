"""CartPole evaluation (docs/protocol.md): rollouts paired with expert episodes, and their metrics.

Every learned policy — a method's per-demonstrator policy or a downstream CQL policy — is rolled
out from the initial state of each expert episode it is compared with, through
``droid/HeteroCartPole-v0``; the metrics per episode are:

- ``frechet``: discrete Fréchet distance between the rollout's and the expert's state sequences;
- ``kl``: KL(expert || rollout) between their state distributions (Gaussian KDEs);
- ``hausdorff``: undirected Hausdorff distance between the two state sets;
- ``log_likelihood``: average log-likelihood of the expert's actions under the policy (nats);
- ``true_return`` / ``expert_true_return``: return under the demonstrator's true reward;
- ``length``: rollout length (steps).

The domain is reached through the env and :func:`envs.cartpole.true_reward`, its documented
ground-truth function.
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

__all__ = ["ENV_ID", "HIGHER_IS_BETTER", "METRICS", "RECOVERY_GAMMA", "episode_metrics", "reward_recovery",
           "shaping_recovery"]

ENV_ID = "droid/HeteroCartPole-v0"
METRICS = ("kl", "frechet", "hausdorff", "log_likelihood", "true_return")
HIGHER_IS_BETTER = {"kl": False, "frechet": False, "hausdorff": False, "log_likelihood": True, "true_return": True}

#: the discount EPIC compares CartPole's rewards under: the one experiment 3's CQL optimises them
#: with (droid_rl.downstream.train_cql's default)
RECOVERY_GAMMA = 0.99

# act(observations [k, 4], demonstrators [k]) -> actions [k]; log_probs(...) -> [k, 2]
ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def episode_metrics(
    act: ActFn,
    log_probs: ActFn,
    demos: TensorDictBase,
    initial_states: dict[int, np.ndarray],
    *,
    max_steps: int = 500,
    seed: int = 0,
    demonstrators: list[int] | None = None,
) -> list[dict]:
    """Roll ``act`` out from every expert episode's initial state and score it per episode.

    Args:
        act: the policy (greedy actions per demonstrator).
        log_probs: its action log-probabilities, for the expert-action likelihood.
        demos: validated CartPole demonstrations (batch ``[T]``).
        initial_states: ``episode id -> [4]`` initial state.
        max_steps: rollout length cap (the expert episodes' length).
        seed: reset seed offset.
        demonstrators: only episodes of these demonstrators (default: all).

    Returns:
        One dict per episode: ``episode``, ``demonstrator`` and the metrics of the module docstring.
    """
    from envs.cartpole import true_reward

    episode = demos["episode"].numpy()
    who = demos["demonstrator"].numpy()
    ids = [int(e) for e in np.unique(episode)
           if demonstrators is None or int(who[episode == e][0]) in demonstrators]
    demo_of = {e: int(who[episode == e][0]) for e in ids}
    rollouts = rollout_lockstep(
        ENV_ID, act, [{"initial_state": initial_states[e]} for e in ids], [demo_of[e] for e in ids],
        max_steps=max_steps, env_kwargs={"max_episode_steps": max_steps}, seed=seed,
    )
    obs, action = demos["observation"].numpy(), demos["action"].numpy()
    next_obs = demos[("next", "observation")].numpy()
    logp = log_probs(obs, who)
    chosen = logp[np.arange(len(logp)), action]
    rows = []
    for e, r in zip(ids, rollouts):
        sel = episode == e
        expert_states = np.concatenate([obs[sel], next_obs[sel][-1:]])
        d = demo_of[e]
        expert_return = float(true_reward(obs[sel], d)[np.arange(int(sel.sum())), action[sel]].sum())
        rows.append({
            "episode": e,
            "demonstrator": d,
            "frechet": frechet_distance(r.observations, expert_states),
            "kl": kde_kl_divergence(expert_states, r.observations),
            "hausdorff": hausdorff_distance(r.observations, expert_states),
            "log_likelihood": float(chosen[sel].mean()),
            "true_return": r.total_reward,
            "expert_true_return": expert_return,
            "length": r.length,
        })
    return rows


def reward_recovery(model, demos: TensorDictBase, n_demonstrators: int) -> dict:
    """Pearson r of learned (posterior mean) and true reward at every action of ``demos``' states.

    Returns ``{"per_demonstrator": {i: r}, "mean": ..., "task": r}`` (``task`` where the method has a
    demonstrator-agnostic reward: a task part, or the pooled reward of AVRIL Batch).
    """
    from envs.cartpole import true_reward

    states = demos["observation"].numpy()
    per = {i: reward_correlation(model.reward(states, i)[0].ravel(), true_reward(states, i).ravel())
           for i in range(n_demonstrators)}
    out = {"per_demonstrator": per, "mean": float(np.nanmean(list(per.values())))}
    if model.has_task_reward or model.n_members == 1:
        learned = model.task_reward(states)[0] if model.has_task_reward else model.reward(states, 0)[0]
        out["task"] = reward_correlation(learned.ravel(), true_reward(states, 0, part="task").ravel())
    return out


def shaping_recovery(model, episodes: TensorDictBase, episode_ids: np.ndarray,
                     n_demonstrators: int, *, seed: int) -> list[dict]:
    """Shaping-invariant reward recovery of every reward of ``model``: per source and demonstrator
    ``i``, the EPIC distance and the episode-return r of the learned ``R_i`` against the true
    ``R_i`` over every episode of ``episodes``
    (:func:`~droid_rl.evaluation.episodic_shaping.model_recovery`): one row per (source,
    demonstrator, metric)."""
    from droid_rl.evaluation.episodic_shaping import model_recovery
    from envs.cartpole import true_reward

    def true(i: int):
        return lambda s, a, s2, d: true_reward(s, i)[np.arange(len(s)), a]

    return model_recovery(model, true, episodes, episode_ids, n_demonstrators,
                          gamma=RECOVERY_GAMMA, seed=seed)
