"""Is a learned Mars reward wrong, or only shaped? Path-return metrics that potential shaping
cannot move (docs/findings/reward_shaping.md).

An AVRIL-type reward is identified only up to potential shaping,
``R'(s, a) = R(s, a) + Φ(s') − Φ(s)``; on Mars the next state ``s'`` is the chosen waypoint, so a
perfectly shaped reward can have a low, even negative, step correlation with the truth. Over a
whole episode shaping telescopes: a Mars episode is ``start → midpoint m → end w`` with the
terminal state's potential 0, so the return of the path ``(m, w)`` is
``G'(m, w) = G(m, w) − Φ(s0)``, the same for every path of a sol up to one constant.

- :func:`sol_paths`: per held-out sol, sampled midpoints and every end waypoint after each;
- :func:`reward_returns`: a reward's path returns; :func:`q_returns`: those of the reward a policy's
  Q implies through the Bellman identity;
- :func:`return_correlation`: Pearson r of learned and true path returns, centred per sol (exactly
  invariant to shaping and to positive scaling);
- :func:`demonstrated_rank`: where the demonstrated path ranks among its sol's sampled paths;
- :func:`sol_recovery`: both of one sol alone, the blocks of the benchmark's shaping-invariant
  reward recovery (docs/protocol.md "Reward recovery"), which :func:`shaping_recovery` reads for
  every reward of a model.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import gymnasium as gym
import numpy as np
from scipy.special import softmax
from tensordict import TensorDictBase

from droid_rl.evaluation import mars as mars_eval
from droid_rl.evaluation.metrics import reward_correlation

__all__ = [
    "ReturnsFn",
    "RewardFn",
    "demonstrated_rank",
    "iter_sol_paths",
    "q_returns",
    "return_correlation",
    "reward_returns",
    "shaping_recovery",
    "sol_paths",
    "sol_recovery",
]

#: midpoints sampled per held-out sol for the benchmark's shaping-invariant recovery (as
#: studies/reward_shaping.py); every one of the 4096 end waypoints follows each
RECOVERY_MIDPOINTS = 32

# reward(state [k, 9], action_features [k, A, F]) -> rewards [k, A] (also Q values, same shape)
RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
# returns(path) -> (returns of the sampled paths [K, A], the demonstrated path's return)
ReturnsFn = Callable[[dict], tuple[np.ndarray, float]]


def sol_paths(heldout, sols, n_midpoints: int, seed: int) -> list[dict]:
    """Per held-out sol: its planner, the start state and features ``s0 [9]``, ``f0 [A, F]``, the
    sampled midpoints ``m [K]`` (``K = n_midpoints``, drawn uniformly without replacement) and the
    states and features they lead to, ``s1 [K, 9]``, ``f1 [K, A, F]`` (through the env, so ``s1`` is
    what a rollout would see), and the demonstrated path's two states, features and actions
    (``demo_states [2, 9]``, ``demo_features [2, A, F]``, ``demo_actions [2]``)."""
    return list(iter_sol_paths(heldout, sols, n_midpoints, seed))


def iter_sol_paths(heldout, sols, n_midpoints: int, seed: int) -> Iterator[dict]:
    """:func:`sol_paths` one sol at a time (in sol order, the same draws), so that only one sol's
    ``[K, A, F]`` features are held at once (about 7 MB for ``K = 32``)."""
    import envs  # noqa: F401  (registers droid/MarsPathPlanning-v0)
    from envs.mars.grid import N_ACTIONS

    env = gym.make(mars_eval.ENV_ID, dataset=sols).unwrapped
    rng = np.random.default_rng(seed)
    keys = ("observation", "action_features", "action")
    state, feats, action = (heldout[k].numpy() for k in keys)
    for sol, demo in sorted(mars_eval.demonstrated_paths(heldout).items()):
        m = rng.choice(N_ACTIONS, size=n_midpoints, replace=False)
        obs0, _ = env.reset(options={"sol": sol})
        s1, f1 = [], []
        for a in m:
            env.reset(options={"sol": sol})
            obs1, *_ = env.step(int(a))
            s1.append(obs1["observation"])
            f1.append(obs1["action_features"])
        rows = demo["rows"]
        yield {"sol": sol, "planner": demo["planner"], "s0": obs0["observation"],
               "f0": obs0["action_features"], "m": m, "s1": np.stack(s1), "f1": np.stack(f1),
               "demo_states": state[rows], "demo_features": feats[rows],
               "demo_actions": action[rows]}


def reward_returns(reward: RewardFn) -> ReturnsFn:
    """Path returns under a reward: ``R(s0, m) + R(s1(m), w)`` for the sampled paths ``[K, A]``,
    and the demonstrated path's return (undiscounted, like the benchmark's ``true_return``)."""

    def returns(path: dict) -> tuple[np.ndarray, float]:
        r0 = reward(path["s0"][None], path["f0"][None])[0]  # [A]
        r1 = reward(path["s1"], path["f1"])  # [K, A]
        demo = reward(path["demo_states"], path["demo_features"])[[0, 1], path["demo_actions"]]
        return r0[path["m"]][:, None] + r1, float(demo.sum())

    return returns


def q_returns(q_values: RewardFn, beta: float = 1.0, *,
              next_value: Callable[[np.ndarray], np.ndarray] | None = None,
              gamma: float = 1.0) -> ReturnsFn:
    """Path returns under the reward the policy's Q implies through the Bellman identity,
    ``r_Q(s, a, s') = Q(s, a) − γ (1 − d) V(s')`` (docs/method.md, "The Q-implied reward"; 0
    next value after the terminal step): ``Q(s0, m) − γ V(s1(m)) + Q(s1(m), w)``. The next state of
    every sampled midpoint is known here, so this reward exists at every action, not only the
    demonstrated ones.

    Args:
        q_values: ``Q(s, .)`` in :data:`RewardFn` form.
        beta: the policy's inverse temperature; with ``next_value=None``, ``V(s') =
            E_{a'~softmax(β Q)} Q(s', a')``.
        next_value: the method's own reading of ``V(s')`` from ``Q(s', .)`` (``[K, A] -> [K]``,
            e.g. :meth:`~droid_rl.evaluation.model.LearnedModel.next_values`); overrides ``beta``.
        gamma: the discount of the Bellman identity (the method's own).
    """

    def expected(q: np.ndarray) -> np.ndarray:
        return (softmax(beta * q, axis=-1) * q).sum(-1)

    value = expected if next_value is None else next_value

    def returns(path: dict) -> tuple[np.ndarray, float]:
        q0 = q_values(path["s0"][None], path["f0"][None])[0]  # [A]
        q1 = q_values(path["s1"], path["f1"])  # [K, A]
        sampled = (q0[path["m"]] - gamma * np.asarray(value(q1)))[:, None] + q1
        qd = q_values(path["demo_states"], path["demo_features"])  # [2, A]: start, midpoint
        a = path["demo_actions"]
        v1 = float(np.asarray(value(qd[1:2]))[0])
        return sampled, float(qd[0, a[0]] - gamma * v1 + qd[1, a[1]])

    return returns


def demonstrated_rank(returns: ReturnsFn, paths: list[dict]) -> float:
    """Where the demonstrated path ranks among its sol's sampled paths: the fraction of sampled
    paths with a lower return, averaged over the sols (1 = above every sampled path; 0.5 = no
    better than a random path; NaN for no paths). Invariant to shaping too: ``Φ(s0)`` is common to
    all paths of a sol."""
    ranks = []
    for path in paths:
        sampled, demo = returns(path)
        ranks.append(float((sampled < demo).mean()))
    return float(np.mean(ranks)) if ranks else float("nan")


def return_correlation(learned: ReturnsFn, true: ReturnsFn, paths: list[dict]) -> float:
    """Pearson r of learned and true path returns, each centred per sol, pooled over the sols.

    Invariant to potential shaping with a zero terminal potential (each sol's ``Φ(s0)`` is removed
    by the centring) and to positive scaling; NaN when either side is constant.
    """
    lhs, rhs = [], []
    for path in paths:
        g_learned, g_true = learned(path)[0], true(path)[0]
        lhs.append((g_learned - g_learned.mean()).ravel())
        rhs.append((g_true - g_true.mean()).ravel())
    return reward_correlation(np.concatenate(lhs), np.concatenate(rhs))


def sol_recovery(learned: ReturnsFn, true: ReturnsFn, path: dict) -> dict[str, float]:
    """One sol's shaping-invariant recovery of a learned reward: ``return_r``, the Pearson r of
    learned and true returns over the sol's sampled paths (a constant per sol, such as
    ``−Φ(s0)``, cannot move it), and ``demo_rank``, :func:`demonstrated_rank` of that sol alone."""
    g_learned, demo = learned(path)
    g_true = true(path)[0]
    return {"return_r": reward_correlation(g_learned.ravel(), g_true.ravel()),
            "demo_rank": float((g_learned < demo).mean())}


def shaping_recovery(model, demos: TensorDictBase, sols, *, seed: int,
                     midpoints: int = RECOVERY_MIDPOINTS) -> list[dict]:
    """Shaping-invariant reward recovery of every reward of ``model`` on each held-out sol of
    ``demos``: per source (the reward head's mean, ``"posterior"``, and the Q-implied reward,
    ``"q"``, read with the method's own next value and discount; see
    :attr:`~droid_rl.evaluation.model.LearnedModel.reward_sources`), the sol's planner's learned reward
    against its true one over the sol's sampled paths (:func:`droid_rl.evaluation.sol_recovery`:
    ``return_r`` and ``demo_rank``).

    Returns:
        One row per (source, sol, metric): ``source``, ``sol``, ``planner``, ``metric`` and
        ``value``.
    """
    from envs.mars.planners import true_reward

    sources = model.reward_sources
    rows = []
    for path in iter_sol_paths(demos, sols, midpoints, seed):
        i = path["planner"]
        truth = reward_returns(lambda s, f, i=i: true_reward(f, s, i))
        learned = {}
        if "posterior" in sources:
            learned["posterior"] = reward_returns(
                lambda s, f, i=i: model.reward(s, np.full(len(s), i), f)[0])
        if "q" in sources:
            learned["q"] = q_returns(
                lambda s, f, i=i: model.q_values(s, np.full(len(s), i), f),
                next_value=model.next_values, gamma=model.discount)
        for source in sources:
            for metric, value in sol_recovery(learned[source], truth, path).items():
                rows.append({"source": source, "sol": path["sol"], "planner": i,
                             "metric": metric, "value": value})
    return rows
