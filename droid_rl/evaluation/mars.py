"""Mars path-planning evaluation (docs/protocol.md): rollouts from each sol's start, and their metrics.

A policy is rolled out through ``droid/MarsPathPlanning-v0`` from the sol's start towards its goal
(start -> midpoint -> end) and compared with the planner's demonstrated path; per sol:

- ``midpoint_distance``: predicted to demonstrated midpoint (m);
- ``final_distance``: final chosen waypoint to the goal (m);
- ``hausdorff``: undirected Hausdorff distance between the two waypoint sets (m);
- ``log_likelihood``: average log-likelihood of the planner's two waypoints (nats);
- ``true_return`` / ``expert_true_return``: return under the planner's true reward.

The domain is reached through the env and the documented :func:`envs.mars.planners.true_reward`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tensordict import TensorDictBase

from droid_rl.evaluation.metrics import (
    final_distance,
    hausdorff_distance,
    midpoint_distance,
    reward_correlation,
)
from droid_rl.evaluation.rollout import rollout_lockstep

__all__ = [
    "ENV_ID",
    "HIGHER_IS_BETTER",
    "METRICS",
    "demonstrated_paths",
    "path_features",
    "reward_recovery",
    "sol_metrics",
]

ENV_ID = "droid/MarsPathPlanning-v0"
METRICS = ("hausdorff", "midpoint_distance", "final_distance", "log_likelihood", "true_return")
HIGHER_IS_BETTER = {"hausdorff": False, "midpoint_distance": False, "final_distance": False,
                    "log_likelihood": True, "true_return": True}

# act(state [k, 9], demonstrators [k], action_features [k, 4096, F]) -> actions [k]
ActFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def demonstrated_paths(demos: TensorDictBase) -> dict[int, dict]:
    """Per sol: ``planner``, the two transition ``rows``, ``waypoints [3, 2]`` (m) and ``goal [2]``."""
    obs, nxt = demos["observation"].numpy(), demos[("next", "observation")].numpy()
    sol, step = demos["sol"].numpy(), demos["step"].numpy()
    out = {}
    for s in np.unique(sol):
        rows = np.flatnonzero(sol == s)
        first, second = rows[step[rows] == 0][0], rows[step[rows] == 1][0]
        out[int(s)] = {
            "planner": int(demos["demonstrator"][first]),
            "rows": [int(first), int(second)],
            "waypoints": np.stack([obs[first, :2], obs[second, :2], nxt[second, :2]]),
            "goal": obs[first, 3:5],
        }
    return out


def path_features(demos: TensorDictBase) -> tuple[np.ndarray, np.ndarray]:
    """Features of each demonstrated path, for heterogeneity tests: ``([n_sols, 2F], planners [n])``.

    The features of the chosen midpoint and of the chosen end waypoint, concatenated.
    """
    feats, action = demos["action_features"], demos["action"]
    chosen = feats[np.arange(len(action)), action].numpy()
    paths = demonstrated_paths(demos)
    ids = sorted(paths)
    x = np.stack([np.concatenate([chosen[paths[s]["rows"][0]], chosen[paths[s]["rows"][1]]]) for s in ids])
    return x, np.array([paths[s]["planner"] for s in ids])


def sol_metrics(
    act: ActFn,
    log_probs: ActFn,
    demos: TensorDictBase,
    sols,
    *,
    seed: int = 0,
    planners: list[int] | None = None,
) -> list[dict]:
    """Roll ``act`` out on every sol of ``demos`` and score it against the planner's path.

    Args:
        act: the policy; ``log_probs``: its log-probabilities ``[k, 4096]``.
        demos: validated Mars demonstrations (with ``sol``, ``action_features``).
        sols: the :class:`envs.mars.SolDataset` the sols come from.
        seed: reset seed offset.
        planners: only sols of these planners (default: all).

    Returns:
        One dict per sol: ``sol``, ``planner``, ``path`` (``[3, 2]`` list) and the metrics.
    """
    from envs.mars.planners import true_reward

    paths = demonstrated_paths(demos)
    ids = [s for s in sorted(paths) if planners is None or paths[s]["planner"] in planners]
    who = np.array([paths[s]["planner"] for s in ids])
    rollouts = rollout_lockstep(
        ENV_ID, lambda obs, p: act(obs["observation"], p, obs["action_features"]),
        [{"sol": s} for s in ids], who, max_steps=2, seed=seed,
        env_kwargs={"dataset": sols}, demonstrator_kwarg="reward_planner",
    )
    state, feats, action = demos["observation"].numpy(), demos["action_features"].numpy(), demos["action"].numpy()
    rows = []
    for s, planner, r in zip(ids, who, rollouts):
        demo, idx = paths[s], paths[s]["rows"]
        pred = r.observations["observation"][:, :2]
        logp = log_probs(state[idx], np.full(2, planner), feats[idx])
        expert_r = true_reward(feats[idx], state[idx], int(planner))
        rows.append({
            "sol": s,
            "planner": int(planner),
            "midpoint_distance": midpoint_distance(pred[1:2], demo["waypoints"][1:2]),
            "final_distance": final_distance(pred[-1], demo["goal"]),
            "hausdorff": hausdorff_distance(pred, demo["waypoints"]),
            "log_likelihood": float(logp[np.arange(2), action[idx]].mean()),
            "true_return": r.total_reward,
            "expert_true_return": float(expert_r[np.arange(2), action[idx]].sum()),
            "path": pred.tolist(),
        })
    return rows


def reward_recovery(model, demos: TensorDictBase, n_planners: int) -> dict:
    """Pearson r of learned (posterior mean) vs true reward over every action of ``demos``' states."""
    from envs.mars.planners import true_reward

    state, feats = demos["observation"].numpy(), demos["action_features"].numpy()
    per = {i: reward_correlation(model.reward(state, i, feats)[0].ravel(), true_reward(feats, state, i).ravel())
           for i in range(n_planners)}
    out = {"per_demonstrator": per, "mean": float(np.nanmean(list(per.values())))}
    if model.has_task_reward or model.n_members == 1:
        learned = model.task_reward(state, feats)[0] if model.has_task_reward else model.reward(state, 0, feats)[0]
        out["task"] = reward_correlation(learned.ravel(), true_reward(feats, state, 0, part="task").ravel())
    return out

