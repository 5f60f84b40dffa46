"""Exact Shapley attributions of a (learned or true) Mars reward to groups of path features.

**Players.** The 13 action features (:data:`envs.mars.FEATURE_NAMES`) are partitioned into
:data:`FEATURE_GROUPS`, the concerns a rover planner talks about; both segments of a feature go in
one group (segment 2 is the same concern, still ahead)::

    distance      added_distance_pct, goal_distance_pct
    turning       turn_deg
    unknown_data  seg1_unknown_pct, seg2_unknown_pct
    roughness     seg1/seg2_roughness_max_deg, seg1/seg2_roughness_mean_deg
    pitch         seg1_pitch_max_deg, seg2_pitch_max_deg
    roll          seg1_roll_max_deg, seg2_roll_max_deg

Pitch and roll are separate players because the synthetic planners (``pitch-averse``,
``roll-averse``) differ exactly there.

**Game.** For a state ``s`` and a candidate waypoint with features ``x``, the value of a coalition
``S`` of groups is the explained quantity with the features of ``S`` at their actual values and all
others at a *baseline* ``b``: ``v(S) = r(s, [x_S, b_-S])``. ``r`` is, by default
(``source="policy"``), the planner's learned action value ``Q_i(s, a)``: the quantity its choices
maximise. Its Shapley values are those of the reward the policy implies,
``Q_i(s, a) - gamma V_i(s')``, because the next state ``s'`` is the candidate's own in every
coalition, so ``V_i(s')`` cancels from each marginal contribution. ``source="reward"`` explains
the reward network's posterior mean instead
(docs/explain.md#what-the-attributions-explain-the-policys-action-values says why that is not
the default). The Shapley value of group ``g`` is

    phi_g = sum_{S not containing g} |S|! (G - |S| - 1)! / G! * (v(S + g) - v(S)),

so ``sum_g phi_g = r(s, x) - r(s, b)`` (efficiency) and a group the reward ignores gets exactly 0.

**Baseline** (default, ``"candidates"``): ``b`` = the mean feature vector over the 4096 candidate
waypoints of the same state, i.e. "an average option from here". An attribution then reads: "this
waypoint scores ``phi_g`` nats above/below an average option because of its ``g`` features". A fixed
vector (e.g. the training-set mean) can be passed instead.

**Computation.** All ``2^G`` coalitions (64 for the six groups) are evaluated exactly, in one
batched call of the network per chunk of states: the masked inputs ``[B, 2^G * M, 13]`` go through
the per-action MLP together (it shares weights across actions, so any number of candidates is a
valid input); ``phi_g`` is then the weighted sum of the ``2^(G-1)`` marginal contributions of
``g`` (equal to ``W v`` with the ``[G, 2^G]`` matrix of :func:`shapley_matrix`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from math import factorial

import numpy as np
import torch

from droid_rl.errors import DroidInputError
from droid_rl.explain._common import (
    PlannerSpec,
    Query,
    as_model,
    check_planner,
    check_source,
    make_query,
    q_value_part,
    resolve_part,
    reward_part,
    tensor,
)
from envs.mars import FEATURE_NAMES, PLANNERS, Planner, Terrain, true_reward
from envs.mars.features import pair_features

__all__ = [
    "FEATURE_GROUPS",
    "Attribution",
    "attribute_actions",
    "attribute_path",
    "candidate_baseline",
    "check_states",
    "coalitions",
    "ground_truth_check",
    "group_importance",
    "group_masks",
    "learned_value_fn",
    "planner_summaries",
    "ranking",
    "shapley_matrix",
    "shapley_values",
    "true_value_fn",
]

#: Feature groups (the Shapley players), in report order; a partition of FEATURE_NAMES.
FEATURE_GROUPS: dict[str, tuple[str, ...]] = {
    "distance": ("added_distance_pct", "goal_distance_pct"),
    "turning": ("turn_deg",),
    "unknown_data": ("seg1_unknown_pct", "seg2_unknown_pct"),
    "roughness": ("seg1_roughness_max_deg", "seg2_roughness_max_deg",
                  "seg1_roughness_mean_deg", "seg2_roughness_mean_deg"),
    "pitch": ("seg1_pitch_max_deg", "seg2_pitch_max_deg"),
    "roll": ("seg1_roll_max_deg", "seg2_roll_max_deg"),
}

#: ``value_fn(observation [B, 9], features [B, M, 13]) -> reward [B, M]`` (torch, nats).
ValueFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

# Up to this many network rows (coalitions x candidates x states) per batched call: ~20 MB inputs.
_MAX_ROWS = 400_000


def group_masks(groups: Mapping[str, Sequence[str]] = FEATURE_GROUPS,
                feature_names: Sequence[str] = FEATURE_NAMES) -> np.ndarray:
    """``[G, F]`` bool: feature ``f`` belongs to group ``g``.

    Raises:
        DroidInputError: unknown feature names, or groups that do not partition the features.
    """
    names = list(feature_names)
    if not groups:
        raise DroidInputError("groups: expected at least one feature group")
    mask = np.zeros((len(groups), len(names)), dtype=bool)
    for i, (g, members) in enumerate(groups.items()):
        for n in members:
            if n not in names:
                raise DroidInputError(f"groups[{g!r}]: unknown feature {n!r} (known: {names})")
            mask[i, names.index(n)] = True
    count = mask.sum(0)
    if (count != 1).any():
        bad = [n for n, c in zip(names, count) if c != 1]
        raise DroidInputError(f"groups: every feature must be in exactly one group; not so for {bad}")
    return mask


def coalitions(n_groups: int) -> np.ndarray:
    """``[2^G, G]`` bool: coalition ``c`` contains group ``g`` iff bit ``g`` of ``c`` is set."""
    c = np.arange(2 ** n_groups)[:, None]
    return ((c >> np.arange(n_groups)[None, :]) & 1).astype(bool)


def shapley_matrix(n_groups: int) -> np.ndarray:
    """``[G, 2^G]`` float64 ``W`` with ``phi = W @ v`` for coalition values ``v [2^G]``.

    ``W[g, S] = w(|S| - 1)`` if ``g in S`` else ``-w(|S|)``, ``w(k) = k! (G - k - 1)! / G!``.
    """
    G = int(n_groups)
    coal = coalitions(G)
    size = coal.sum(1)
    w = np.array([factorial(k) * factorial(G - k - 1) / factorial(G) for k in range(G)])
    W = np.where(coal.T, w[np.clip(size - 1, 0, G - 1)][None, :], -w[np.clip(size, 0, G - 1)][None, :])
    # The grand coalition never appears without g; the empty one never with g: both branches
    # above are well defined only where they apply, and np.where picks exactly those.
    return W


@dataclass
class Attribution:
    """Shapley values of ``M`` candidates at each of ``B`` states.

    Attributes:
        groups: group names (players), length ``G``.
        values: ``[B, M, G]`` Shapley values (nats of reward).
        score: ``[B, M]`` ``r(s, x)``; baseline_score: ``[B, M]`` ``r(s, b)`` (nats).
        baseline: ``[B, F]`` the baseline features.
    """

    groups: tuple[str, ...]
    values: np.ndarray
    score: np.ndarray
    baseline_score: np.ndarray
    baseline: np.ndarray

    def as_dicts(self) -> list[list[dict[str, float]]]:
        """``[B][M]`` dicts group -> value."""
        return [[{g: float(v) for g, v in zip(self.groups, row)} for row in state]
                for state in self.values]


def candidate_baseline(all_features: np.ndarray) -> np.ndarray:
    """The default baseline: ``[B, F]`` mean features over the candidates of each state.

    Args:
        all_features: ``[B, A, F]`` features of all ``A`` (4096) candidates of each state.
    """
    f = np.asarray(all_features, dtype=np.float64)
    if f.ndim != 3:
        raise DroidInputError(f"all_features: expected [B, A, F], got shape {list(f.shape)}")
    return f.mean(axis=1)


def shapley_values(value_fn: ValueFn, observation, features, baseline, *,
                   groups: Mapping[str, Sequence[str]] = FEATURE_GROUPS) -> Attribution:
    """Exact Shapley values over feature groups, all ``2^G`` coalitions per batched call.

    Args:
        value_fn: ``(observation [B, 9], features [B, M', F]) -> [B, M']`` reward (torch).
        observation: ``[B, 9]`` states.
        features: ``[B, M, F]`` features of the ``M`` candidates to explain.
        baseline: ``[F]`` or ``[B, F]`` baseline features (see :func:`candidate_baseline`).
        groups: the players (default :data:`FEATURE_GROUPS`).

    Returns:
        :class:`Attribution`; ``values.sum(-1) == score - baseline_score`` up to float32 rounding.
    """
    obs = tensor(observation)
    x = tensor(features)
    if obs.ndim != 2 or x.ndim != 3 or x.shape[0] != obs.shape[0]:
        raise DroidInputError(f"observation/features: expected [B, 9] and [B, M, F], got "
                              f"{list(obs.shape)} and {list(x.shape)}")
    B, M, F = x.shape
    gm = group_masks(groups)
    if gm.shape[1] != F:
        raise DroidInputError(f"features: expected {gm.shape[1]} features, got {F}")
    b = tensor(baseline)
    if b.ndim == 1:
        b = b.expand(B, F)
    if tuple(b.shape) != (B, F):
        raise DroidInputError(f"baseline: expected [{F}] or [{B}, {F}], got {list(b.shape)}")
    G = gm.shape[0]
    coal = coalitions(G)
    keep = torch.as_tensor(coal @ gm)  # [C, F] bool: feature present in coalition c
    C = len(coal)
    # Pairwise form phi_g = sum_{S without g} w(|S|) (v(S + g) - v(S)) (same numbers as
    # shapley_matrix(G) @ v): a group the reward ignores gives identical pairs, hence exactly 0.
    pair_lo = np.stack([np.flatnonzero(~coal[:, g]) for g in range(G)])  # [G, 2^(G-1)]
    pair_hi = pair_lo | (1 << np.arange(G))[:, None]
    size = coal.sum(1)[pair_lo]
    w = torch.as_tensor([[factorial(k) * factorial(G - k - 1) / factorial(G) for k in row]
                         for row in size], dtype=torch.float64)  # [G, 2^(G-1)]
    per_call = max(1, _MAX_ROWS // (C * M))
    values, v_full, v_empty = [], [], []
    with torch.no_grad():
        for lo in range(0, B, per_call):
            xs, bs, os = x[lo:lo + per_call], b[lo:lo + per_call], obs[lo:lo + per_call]
            n = xs.shape[0]
            # [n, C, M, F]: coalition c keeps x on its features, the baseline elsewhere.
            masked = torch.where(keep[None, :, None, :], xs[:, None], bs[:, None, None, :])
            v = value_fn(os, masked.reshape(n, C * M, F)).reshape(n, C, M).double()
            diff = v[:, pair_hi] - v[:, pair_lo]  # [n, G, 2^(G-1), M]
            values.append(torch.einsum("gk,ngkm->nmg", w, diff))
            v_full.append(v[:, -1])  # the last coalition has every bit set
            v_empty.append(v[:, 0])
    return Attribution(tuple(groups), torch.cat(values).numpy(), torch.cat(v_full).numpy(),
                       torch.cat(v_empty).numpy(), b.double().numpy())


def learned_value_fn(model, planner: PlannerSpec, part: str = "auto",
                     source: str = "policy") -> ValueFn:
    """A learned quantity of ``planner``: its action values (``source="policy"``, default) or its
    posterior-mean reward (``"reward"``); ``part``: auto/total/strategy/task."""
    m = as_model(model)
    planner = check_planner(m, planner)
    part = resolve_part(m, planner, part, check_source(source))

    def fn(obs: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        if source == "policy":
            return q_value_part(m, planner, part, obs, feats)
        return reward_part(m, planner, part, obs, feats)[0]

    fn.part = part  # type: ignore[attr-defined]
    fn.planner = planner  # type: ignore[attr-defined]
    fn.source = source  # type: ignore[attr-defined]
    return fn


def true_value_fn(planner: int | Planner, part: str = "strategy",
                  planners: tuple[Planner, ...] = PLANNERS) -> ValueFn:
    """The ground-truth reward of a synthetic planner (:func:`envs.mars.true_reward`)."""
    def fn(obs: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        return true_reward(feats, obs, planner, part=part, planners=planners)

    fn.part = part  # type: ignore[attr-defined]
    return fn


def attribute_actions(model, query: Query, actions: Sequence[int], planner: PlannerSpec,
                      part: str = "auto", baseline=None, source: str = "policy") -> Attribution:
    """Shapley values of the learned action value (or reward) of some candidates of one decision.

    Args:
        query: the decision (:func:`droid_rl.explain._common.make_query`).
        actions: candidate action indices to explain (e.g. the chosen one and the top-k).
        baseline: ``[F]`` features; default the mean over this state's 4096 candidates.
        source: ``"policy"`` (``Q_i``) or ``"reward"`` (posterior mean), see :func:`learned_value_fn`.

    Returns:
        :class:`Attribution` with ``B = 1``, ``M = len(actions)``.
    """
    a = np.asarray(actions, dtype=np.int64).reshape(-1)
    if len(a) == 0 or (a < 0).any() or (a >= len(query.features)).any():
        raise DroidInputError(f"actions: expected indices in 0..{len(query.features) - 1}, got {a}")
    b = query.features.astype(np.float64).mean(0) if baseline is None else baseline
    return shapley_values(learned_value_fn(model, planner, part, source), query.state[None],
                          query.features[a][None], b)


@dataclass
class PathAttribution:
    """Attribution of a three-waypoint path's score (the sum over its two decisions).

    Attributes:
        groups: players; part: the part explained; source: ``"policy"`` (action values) or
            ``"reward"``.
        waypoints: ``[3, 2]`` start, midpoint, end (metres); goal: ``[2]``.
        steps: per decision ``{"step", "score", "baseline_score", "values": {group: nats}}``.
        total: ``{group: nats}`` summed over the two decisions (Shapley values are additive over
            the sum of games, so this is the Shapley value of the path score).
        score, baseline_score: summed over the decisions (nats).
    """

    groups: tuple[str, ...]
    part: str
    waypoints: np.ndarray
    goal: np.ndarray
    steps: list[dict]
    total: dict[str, float]
    score: float
    baseline_score: float
    source: str = "policy"

    def to_dict(self) -> dict:
        return {"groups": {g: list(FEATURE_GROUPS.get(g, ())) for g in self.groups},
                "part": self.part, "source": self.source, "baseline": "mean features over the 4096 candidates of each state",
                "waypoints_m": self.waypoints.tolist(), "goal_m": self.goal.tolist(),
                "steps": self.steps, "total": self.total, "score": self.score,
                "baseline_score": self.baseline_score}


def attribute_path(model, terrain: Terrain, waypoints: Sequence, planner: PlannerSpec, *,
                   goal: object | None = None, part: str = "auto",
                   source: str = "policy") -> PathAttribution:
    """Explain the learned score of any three-waypoint path (a model's, a human planner's, ...).

    The path ``start -> midpoint -> end`` is scored as ``r(s_0, midpoint) + r(s_1, end)``, ``r``
    being the planner's learned action value (``source="policy"``) or posterior-mean reward
    (``"reward"``); waypoints need not lie on the grid (their features are computed exactly with
    :func:`envs.mars.pair_features`). Each step's baseline is the mean over the 4096 grid
    candidates of that state. With action values, the score's difference to the baseline score
    is that of the policy's implied reward ``Q - gamma V(s')`` summed over the path, since each
    decision's ``V(s')`` is the same for the waypoint and its baseline.

    Args:
        waypoints: ``[3, 2]`` metres. goal: the episode's goal (default the end waypoint).
    """
    w = np.asarray(waypoints, dtype=np.float64)
    if w.shape != (3, 2) or not np.isfinite(w).all():
        raise DroidInputError(f"waypoints: expected [3, 2] finite metres (start, midpoint, end), "
                              f"got shape {list(w.shape)}")
    g = w[2] if goal is None else np.asarray(goal, dtype=np.float64)
    fn = learned_value_fn(model, planner, part, source)
    steps, total = [], None
    for k in (0, 1):
        q = make_query(terrain, w[k], g, step=k, start=w[0])
        x = pair_features(terrain, w[k], w[k + 1][None], q.goal, ref_distance=q.ref_distance)
        att = shapley_values(fn, q.state[None], x[None], q.features.astype(np.float64).mean(0))
        vals = att.values[0, 0]
        total = vals if total is None else total + vals
        steps.append({"step": k, "score": float(att.score[0, 0]),
                      "baseline_score": float(att.baseline_score[0, 0]),
                      "values": {n: float(v) for n, v in zip(att.groups, vals)}})
    return PathAttribution(tuple(FEATURE_GROUPS), fn.part, w, g, steps,  # type: ignore[attr-defined]
                           {n: float(v) for n, v in zip(FEATURE_GROUPS, total)},
                           sum(s["score"] for s in steps), sum(s["baseline_score"] for s in steps),
                           source)


def group_importance(value_fn: ValueFn, observation, all_features, *, n_candidates: int = 256,
                     seed: int = 0) -> dict[str, float]:
    """Mean ``|phi_g|`` over states and candidates: how much each group moves the reward.

    Args:
        observation: ``[B, 9]``; all_features: ``[B, A, F]`` every candidate of each state (the
            baseline is their mean).
        n_candidates: candidates per state to explain, drawn without replacement (seeded; the same
            ones for every value function with the same seed, so learned and true importances are
            compared on identical inputs). ``A`` or more: all.
    """
    f = np.asarray(all_features, dtype=np.float32)
    B, A, _ = f.shape
    rng = np.random.default_rng(seed)
    if n_candidates >= A:
        idx = np.broadcast_to(np.arange(A), (B, A))
    else:
        idx = np.stack([rng.choice(A, n_candidates, replace=False) for _ in range(B)])
    x = np.take_along_axis(f, idx[..., None], axis=1)
    att = shapley_values(value_fn, observation, x, candidate_baseline(f))
    imp = np.abs(att.values).mean(axis=(0, 1))
    return {g: float(v) for g, v in zip(att.groups, imp)}


def ranking(imp: Mapping[str, float], tol: float = 1e-9) -> list[str]:
    """The feature groups of ``imp`` (``{group: mean |phi_g|}``, as :func:`group_importance`
    gives) from most to least important; empty when even the largest is at most ``tol`` (a
    quantity that is zero everywhere ranks nothing first)."""
    order = sorted(imp, key=lambda g: -imp[g])
    return order if imp[order[0]] > tol else []


def planner_summaries(model, observation, all_features, planners: Sequence[PlannerSpec], *,
                      part: str = "auto", n_candidates: int = 256, seed: int = 0,
                      source: str = "policy") -> dict:
    """What each planner weighs most: the groups ranked by mean ``|phi_g|`` of its learned
    action values (``source="policy"``) or posterior-mean reward (``"reward"``).

    Returns:
        ``{planner: {"importance": {group: mean |phi|}, "ranking": [groups, most first]}}``.
    """
    out = {}
    for p in planners:
        imp = group_importance(learned_value_fn(model, p, part, source), observation,
                               all_features, n_candidates=n_candidates, seed=seed)
        out[p] = {"importance": imp, "ranking": ranking(imp)}
    return out


def check_states(sols, ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """The states :func:`ground_truth_check` is run on by ``droid-rl check-attributions``: for each
    sol id, its step-0 state at the sol's start, then its step-1 state halfway to the goal.

    Args:
        sols: a :class:`~envs.mars.SolDataset`; ids: the sols' ids.

    Returns:
        ``(observation [2 * len(ids), 9], all_features [2 * len(ids), 4096, 13])``, numpy.
    """
    obs, feats = [], []
    for i in ids:
        s = sols.sol(int(i))
        terrain = sols.terrain(s.sol)
        start, goal = np.array(s.start), np.array(s.goal)
        for step, cur in ((0, start), (1, 0.5 * (start + goal))):
            q = make_query(terrain, cur, goal, step=step, start=start)
            obs.append(q.state)
            feats.append(q.features)
    return np.stack(obs), np.stack(feats)


def ground_truth_check(model, observation, all_features, *,
                       planners: Sequence[int] | None = None,
                       true_planners: tuple[Planner, ...] = PLANNERS, part: str = "auto",
                       n_candidates: int = 256, seed: int = 0, source: str = "policy") -> dict:
    """Does the group a synthetic planner truly weighs most rank first in what was learned?

    For each planner ``i`` the same Shapley importances (mean ``|phi_g|``, same states, candidates
    and baseline) are computed for the learned quantity (``source``: the action values, default,
    or the posterior-mean reward) and for the true reward of the same part (``strategy`` for a
    model that distils the source, else ``total``). Planners whose true part is zero
    everywhere (``direct`` has no strategy) have no most-weighted group and are left out of the
    rate.

    Returns:
        ``{"part", "source", "planners": {i: {"name", "true_top", "learned_top", "true_top_rank" (1 = first
        in the learned ranking), "learned", "true"}}, "hits", "n_scored", "hit_rate"}``.
    """
    m = as_model(model)
    if planners is None:
        planners = list(range(min(m.n_members, len(true_planners)))) if m.n_members > 1 else [0]
    resolved = resolve_part(m, int(planners[0]), part, check_source(source))
    true_part = "strategy" if resolved == "strategy" else "total"
    rows, hits, scored = {}, 0, 0
    for p in planners:
        learned = group_importance(learned_value_fn(m, int(p), resolved, source), observation,
                                   all_features, n_candidates=n_candidates, seed=seed)
        truth = group_importance(true_value_fn(int(p), true_part, true_planners), observation,
                                 all_features, n_candidates=n_candidates, seed=seed)
        t_rank, l_rank = ranking(truth), ranking(learned)
        row = {"name": true_planners[int(p)].name, "true_top": t_rank[0] if t_rank else None,
               "learned_top": l_rank[0] if l_rank else None,
               "true_top_rank": (l_rank.index(t_rank[0]) + 1) if t_rank and l_rank else None,
               "learned": learned, "true": truth}
        if t_rank:
            scored += 1
            hits += int(row["learned_top"] == row["true_top"])
        rows[int(p)] = row
    return {"part": resolved, "source": source, "true_part": true_part, "planners": rows, "hits": hits,
            "n_scored": scored, "hit_rate": hits / scored if scored else float("nan")}
