"""Shared plumbing of the explain tools: a Mars query state, planner selection, reward/Q access.

A *query* is one decision of the three-waypoint problem: the rover is at ``current`` (the start at
step 0, the midpoint at step 1), heading for ``goal``; every one of the 4096 grid waypoints is a
candidate next waypoint. Features are relative to the *episode's* direct start-goal distance
(``d_ref = |start - goal|``, :mod:`envs.mars.features`), so a midpoint query needs the start too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from droid_rl.errors import DroidInputError
from droid_rl.evaluation.model import LearnedModel
from envs.mars import (
    FEATURE_NAMES,
    N_ACTIONS,
    Terrain,
    WaypointGrid,
    action_features,
    build_grid,
    make_state,
)
from envs.mars.terrain import check_inside

#: A planner id (demonstrator index of the model) or ``"task"`` for the shared task part alone.
PlannerSpec = int | str
#: Reward parts the tools can look at.
PARTS = ("auto", "total", "strategy", "task")
#: What an attribution explains
#: (docs/explain.md#what-the-attributions-explain-the-policys-action-values): ``"policy"``, the
#: planner's learned action values ``Q_i(s, a)`` (what its choices maximise; their Shapley values
#: equal those of the reward the policy implies, ``Q_i(s, a) - gamma V_i(s')``), or ``"reward"``,
#: the posterior-mean reward of the reward network.
SOURCES = ("policy", "reward")


def check_source(source: str) -> str:
    """Validate an attribution source (:data:`SOURCES`)."""
    if source not in SOURCES:
        raise DroidInputError(f"source: expected one of {list(SOURCES)}, got {source!r}")
    return source


def explained(part: str, source: str) -> str:
    """Words for what is explained, e.g. ``"strategy action value"`` or ``"total reward"``."""
    return f"{part} {'action value' if source == 'policy' else 'reward'}"


@dataclass(frozen=True)
class Query:
    """One decision: state and the features of every candidate waypoint.

    Attributes:
        terrain, grid: the (occluded) terrain and its 64x64 waypoint grid.
        start, current, goal: ``[2]`` metres; ``current == start`` at step 0.
        step: 0 (choose the midpoint) or 1 (choose the end).
        state: ``[9]`` float32 state (:mod:`envs.mars.state`).
        features: ``[4096, 13]`` float32 action features (:data:`envs.mars.FEATURE_NAMES`).
        ref_distance: ``d_ref`` metres (the episode's direct start-goal distance).
    """

    terrain: Terrain
    grid: WaypointGrid
    start: np.ndarray
    current: np.ndarray
    goal: np.ndarray
    step: int
    state: np.ndarray
    features: np.ndarray
    ref_distance: float


def make_query(terrain: Terrain, current: object, goal: object, *, step: int = 0,
               start: object | None = None, grid: WaypointGrid | None = None) -> Query:
    """Build the state and the per-candidate features of one decision.

    Args:
        terrain: height map (NaN = unknown), positions in metres.
        current: ``(x, y)`` where the rover is.
        goal: ``(x, y)`` the episode's goal.
        step: 0 at the start, 1 at the midpoint.
        start: the episode's start (sets ``d_ref``); default ``current`` (right for step 0).
        grid: the terrain's waypoint grid (default :func:`envs.mars.build_grid`).

    Raises:
        EnvInputError: a point outside the terrain; DroidInputError: a bad step.
    """
    if isinstance(step, bool) or step not in (0, 1):
        raise DroidInputError(f"step: expected 0 (at the start) or 1 (at the midpoint), got {step!r}")
    grid = build_grid(terrain) if grid is None else grid
    c = np.array(check_inside(terrain, current, "current"))
    g = np.array(check_inside(terrain, goal, "goal"))
    s = c if start is None else np.array(check_inside(terrain, start, "start"))
    ref = max(float(np.hypot(*(g - s))), terrain.cell_size)
    feats = action_features(terrain, c, g, grid=grid, ref_distance=ref)
    state = make_state(terrain, grid, c, g, step)
    return Query(terrain, grid, s, c, g, int(step), state, feats, ref)


def as_model(model) -> LearnedModel:
    """A :class:`LearnedModel` for a Mars method (a loss from ``build_loss`` is wrapped).

    Raises:
        DroidInputError: the model is not a Mars model (per-action features, 4096 actions).
    """
    m = model if isinstance(model, LearnedModel) else LearnedModel(model)
    members = m.q_head.members
    if getattr(members, "feature_dim", None) != len(FEATURE_NAMES) or members.n_actions != N_ACTIONS:
        raise DroidInputError(
            f"model: expected a Mars model (state + {len(FEATURE_NAMES)} action features, "
            f"{N_ACTIONS} actions), got feature_dim={getattr(members, 'feature_dim', None)}, "
            f"n_actions={members.n_actions}")
    return m


def check_planner(model: LearnedModel, planner: PlannerSpec) -> PlannerSpec:
    """Validate a planner spec: an id in ``0..N-1`` or ``"task"`` (needs a distilled model)."""
    if isinstance(planner, str):
        if planner.strip().lower() == "task":
            if not (model.has_task_policy or model.has_task_reward):
                raise DroidInputError(
                    "planner: 'task' needs a method with a shared task part (e.g. droid, msrd); "
                    "this model has none")
            return "task"
        try:
            planner = int(planner)
        except ValueError:
            raise DroidInputError(f"planner: expected an id or 'task', got {planner!r}") from None
    if isinstance(planner, (bool, np.bool_)) or not isinstance(planner, (int, np.integer)):
        raise DroidInputError(f"planner: expected an id or 'task', got {planner!r}")
    n = model.n_members
    method = getattr(model.loss, "method", None)
    pooled = method is not None and not method.per_demonstrator  # AVRIL Batch: same for everyone
    if pooled and int(planner) < 0:
        raise DroidInputError(f"planner: expected an id >= 0 or 'task', got {planner}")
    if not pooled and not 0 <= int(planner) < n:
        raise DroidInputError(f"planner: expected an id in 0..{n - 1} or 'task', got {planner}")
    return int(planner)


def resolve_part(model: LearnedModel, planner: PlannerSpec, part: str, source: str = "reward") -> str:
    """Turn ``"auto"`` into a concrete part and check the model has it.

    ``"auto"``: ``"task"`` for the task planner, ``"strategy"`` when the model distils the
    ``source`` (rewards for ``"reward"``, Q values for ``"policy"``: the planner's own style, what
    the supplement's Figure 4 shows), else ``"total"``.
    """
    if part not in PARTS:
        raise DroidInputError(f"part: expected one of {list(PARTS)}, got {part!r}")
    check_source(source)
    if source == "reward" and not model.has_reward:
        raise DroidInputError(f"source: {model.method_name} has no reward posterior to explain "
                              "(docs/method.md#anchors); use source='policy'")
    distilled = model.has_task_policy if source == "policy" else model.has_task_reward
    what = "Q values (policy distillation)" if source == "policy" else "reward (reward distillation)"
    if planner == "task":
        if part not in ("auto", "task", "total"):
            raise DroidInputError(f"part: the task planner has only the 'task' part, got {part!r}")
        if not distilled:
            raise DroidInputError(f"part: this model has no task part of its {what}")
        return "task"
    if part == "auto":
        return "strategy" if distilled else "total"
    if part in ("strategy", "task") and not distilled:
        raise DroidInputError(f"part: {part!r} needs a method that distils its {what} "
                              "(droid, ...); use 'total'")
    return part


def _members(model: LearnedModel, planner: PlannerSpec, observation: torch.Tensor) -> torch.Tensor:
    """``[B]`` int64 member index of ``planner`` for each state (0 for ``"task"`` and for a pooled
    one-member model, which answers the same for everyone)."""
    who = 0 if planner == "task" or model.n_members == 1 else int(planner)
    return torch.full((observation.shape[0],), who, dtype=torch.int64)


@torch.no_grad()
def reward_part(model: LearnedModel, planner: PlannerSpec, part: str, observation: torch.Tensor,
                features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior ``(mean, log_std)`` of a reward part, each ``[B, M]`` (torch, no gradient).

    Args:
        planner: checked planner spec; part: a resolved part (not ``"auto"``).
        observation: ``[B, 9]``; features: ``[B, M, 13]`` for any number ``M`` of candidates
            (the per-action networks share weights across actions, so ``M`` need not be 4096).
    """
    head = model.reward_head
    if head is None:
        raise DroidInputError(f"source: {model.method_name} has no reward posterior to explain "
                              "(docs/method.md#anchors); use source='policy'")
    if part == "task":
        return head.task_part(observation, features)
    demo = _members(model, planner, observation)
    if part == "strategy":
        # The per-demonstrator member of a distilled head *is* the strategy part.
        return head._gaussian(head.members(observation, demo, features))
    out = head(observation, demo, features)
    return out[0], out[1]


def q_part(model: LearnedModel, planner: PlannerSpec, observation: torch.Tensor,
           features: torch.Tensor) -> torch.Tensor:
    """``Q_i(s, .)`` (or ``Q_task`` for ``"task"``), ``[B, M]``."""
    if planner == "task" and not model.has_task_policy:
        raise DroidInputError("planner: 'task' needs a policy-distilling method (droid, ...)")
    return q_value_part(model, planner, "task" if planner == "task" else "total", observation,
                        features)


@torch.no_grad()
def q_value_part(model: LearnedModel, planner: PlannerSpec, part: str, observation: torch.Tensor,
                 features: torch.Tensor) -> torch.Tensor:
    """A part of the planner's learned action values, ``[B, M]`` (torch, no gradient, nats).

    ``"total"``: ``Q_i``; ``"strategy"``: the per-demonstrator member ``Q_strat_i`` of a
    policy-distilling head; ``"task"``: ``Q_task``. ``part`` is resolved with ``source="policy"``.
    """
    head = model.q_head
    if part == "task":
        return head.task_part(observation, features)
    demo = _members(model, planner, observation)
    if part == "strategy":
        return head.members(observation, demo, features)[..., 0]
    return head(observation, demo, features)[0]


def tensor(x) -> torch.Tensor:
    """float32 tensor view of an array."""
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def save_figure(fig, path_png, dpi: int = 90):
    """Write a matplotlib figure to a PNG, always closing it; returns the path."""
    from pathlib import Path

    import matplotlib.pyplot as plt

    path_png = Path(path_png)
    try:
        fig.savefig(path_png, dpi=dpi)
    finally:
        plt.close(fig)
    return path_png
