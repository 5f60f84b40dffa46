"""Reward recovery that potential shaping cannot move, on a domain made of episodes (CartPole, or
any domain with a true reward): the EPIC distance and the correlation of episode returns
(docs/protocol.md "Reward recovery").

An AVRIL-type reward is identified only up to potential shaping,
``R'(s, a, s') = R(s, a, s') + γ Φ(s') − Φ(s)``, so a step correlation with the true reward cannot
tell a wrong reward from a shaped right one. Two figures that can:

- the EPIC distance (Gleave et al., 2021; :func:`~droid_rl.evaluation.reward_metrics.epic_distance`):
  both rewards canonicalised, which removes any potential shaping exactly, then
  ``sqrt((1 − ρ) / 2)``; 0 for a shaped and positively rescaled copy of the truth, 1 for its
  negation;
- the Pearson r of learned and true *episode returns* over whole episodes: over an episode shaping
  telescopes to ``γ^T Φ(s_T) − Φ(s_0)``, so only the end states' potentials remain (exactly
  invariant for a potential that is the same at every start and end state), and the figure reads
  what a user optimises: which whole behaviours the reward prefers.

A reward here is a :data:`TransitionReward`, read at a transition ``(s, a, s', terminated)``: the
reward head's posterior mean at the action, or the Q-implied reward ``r_Q`` (docs/method.md, "The
Q-implied reward").
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tensordict import TensorDictBase

from droid_rl.evaluation.reward_metrics import (
    epic_distance,
    independent_coverage,
    reward_correlation,
)

__all__ = ["TransitionReward", "episode_returns", "episodic_recovery", "model_recovery", "recovery_episodes"]

#: reward(observation [B, d], action [B], next_observation [B, d], terminated [B]) -> [B]
TransitionReward = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _transitions(episodes: TensorDictBase) -> tuple[np.ndarray, ...]:
    return (episodes["observation"].numpy(), episodes["action"].numpy().reshape(-1),
            episodes[("next", "observation")].numpy(),
            episodes[("next", "terminated")].numpy().reshape(-1).astype(bool))


def episode_returns(reward: TransitionReward, episodes: TensorDictBase,
                    episode_ids: np.ndarray) -> np.ndarray:
    """Undiscounted return of each episode under ``reward``, ``[n_episodes]`` in the order of
    ``np.unique(episode_ids)`` (``episode_ids [T]``: one id per transition of ``episodes``)."""
    _, index = np.unique(episode_ids, return_inverse=True)
    r = np.asarray(reward(*_transitions(episodes)), dtype=float)
    return np.bincount(index, weights=r)


def episodic_recovery(
    reward: TransitionReward,
    true: TransitionReward,
    episodes: TensorDictBase,
    episode_ids: np.ndarray,
    *,
    gamma: float,
    n_batch: int = 1024,
    n_coverage: int = 256,
    seed: int = 0,
) -> dict[str, float]:
    """``{"epic": ..., "return_r": ...}`` of one learned reward against the true one.

    Args:
        reward, true: the learned and the true reward, :data:`TransitionReward`.
        episodes: the transitions the figures are read on, batch ``[T]`` (observation, action,
            next/observation, next/terminated).
        episode_ids: ``[T]`` the episode of each transition (the returns' grouping).
        gamma: EPIC's discount, the one the reward is to be optimised under.
        n_batch: EPIC's batch: that many non-terminal transitions drawn without replacement
            (seeded). Terminal ones are left out because a coverage triple has no ``terminated``
            of its own: every reward is read with ``terminated = False`` there, the same for the
            batch.
        n_coverage: EPIC's coverage triples (:func:`~droid_rl.evaluation.reward_metrics.independent_coverage`).
        seed: the draws' seed.

    Returns:
        ``epic`` in [0, 1] (lower is better; NaN for a constant canonical reward) and ``return_r``
        in [-1, 1] (NaN where either side's returns are constant).
    """
    g_learned = episode_returns(reward, episodes, episode_ids)
    g_true = episode_returns(true, episodes, episode_ids)
    obs, action, nxt, terminated = _transitions(episodes)
    live = np.flatnonzero(~terminated)
    rng = np.random.default_rng(seed)
    batch = rng.choice(live, size=min(n_batch, len(live)), replace=False)
    coverage = independent_coverage(obs[live], action[live], nxt[live], n_samples=n_coverage,
                                    seed=seed)

    def at_live(fn: TransitionReward) -> Callable:
        return lambda s, a, s2: fn(s, a, s2, np.zeros(len(s), dtype=bool))

    epic = epic_distance(at_live(reward), at_live(true), gamma=gamma,
                         transitions=(obs[batch], action[batch], nxt[batch]), coverage=coverage)
    return {"epic": float(epic), "return_r": reward_correlation(g_learned, g_true)}


def model_recovery(model, true: Callable[[int], TransitionReward], episodes: TensorDictBase,
                   episode_ids: np.ndarray, n_demonstrators: int, *, gamma: float,
                   seed: int) -> list[dict]:
    """Every reward of ``model`` (each of its
    :attr:`~droid_rl.evaluation.model.LearnedModel.reward_sources`) against every
    demonstrator's true reward (``true(i)``, a :data:`TransitionReward`) by
    :func:`episodic_recovery` over ``episodes``, whoever demonstrated them (``R_i`` is scored on
    the others' behaviour too).

    Returns:
        One row per (source, demonstrator, metric): ``source``, ``demonstrator``, ``metric``
        (``"epic"``, ``"return_r"``) and ``value``.
    """
    rows = []
    for source in model.reward_sources:
        for i in range(n_demonstrators):
            def learned(s, a, s2, d, i=i, source=source):
                return model.transition_reward(s, a, s2, d, i, source=source)

            figures = episodic_recovery(learned, true(i), episodes, episode_ids, gamma=gamma,
                                        seed=seed)
            rows += [{"source": source, "demonstrator": i, "metric": m, "value": v}
                     for m, v in figures.items()]
    return rows


def recovery_episodes(data: dict):
    """The episodes a unit's shaping-invariant recovery reads: its held-out demonstrations and its
    perturbed expert rollouts (the downstream data's episodes after the training ones: Experiment
    3's coverage episodes, which fail and so spread the returns), with one episode id per
    transition ``[T]`` (the rollouts' ids after the held-out ones: the splits number theirs
    apart)."""
    import torch

    keys = ["observation", "action", "episode", ("next", "observation"), ("next", "terminated")]
    heldout, train = data["heldout"], data["train"]
    parts, ids = [heldout.select(*keys)], [heldout["episode"].numpy()]
    downstream = data["downstream"]
    rollout = downstream["episode"] > train["episode"].max()
    if bool(rollout.any()):
        extra = downstream[rollout].select(*keys)
        parts.append(extra)
        ids.append(extra["episode"].numpy() + int(ids[0].max()) + 1)
    return torch.cat(parts), np.concatenate(ids)
