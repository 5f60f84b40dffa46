"""The Mars path-planning domain (``envs.mars``): per sol, a planner picks a midpoint and an end
waypoint. Its settings and its binding to the env and to :mod:`droid_rl.evaluation.mars`. A policy
is ``act(states [k, 9], planners [k], action_features [k, 4096, F]) -> [k]`` and ``log_probs``
likewise ``-> [k, 4096]``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

import envs  # noqa: F401  (registers the environments)
from droid_rl.data import make_demonstrations
from droid_rl.errors import ConfigError
from droid_rl.evaluation import mars as mars_eval
from droid_rl.evaluation.reference import MarsCeiling, UniformPolicy
from droid_rl.methods import network_inputs
from droid_rl.protocol.domains.base import Domain, Policy
from droid_rl.protocol.domains.settings import DomainSettings, setting

if TYPE_CHECKING:
    from pathlib import Path

    from droid_rl.protocol.config import ProtocolConfig
    from droid_rl.protocol.results import UnitOutput

__all__ = ["Mars", "MarsSettings"]


@dataclass(frozen=True)
class MarsSettings(DomainSettings):
    """Mars's sizes (sols, planners, optimiser steps, transitions per step) and experiment 3's CQL
    settings (the calibration's choice, docs/protocol.md "Calibration")."""

    domain = "mars"

    sols: int = setting(163, "sols", quick=32)
    planners: int = setting(8, "rover planners", quick=4)
    iterations: int = setting(1000, "training iterations", quick=100, minimum=1)
    batch_size: int = setting(16, "transitions per step", quick=8, minimum=1)
    cql_iterations: int = setting(1000, "downstream CQL iterations", quick=10, minimum=1,
                                  experiment3=True)
    cql_batch_size: int = setting(16, "downstream CQL batch", quick=8, minimum=1,
                                  experiment3=True)
    cql_lr: float = setting(1e-3, "experiment 3's CQL Adam learning rate", section="cql",
                            experiment3=True)
    cql_weight: float = setting(0.01, "experiment 3's CQL conservative weight", section="cql",
                                experiment3=True)
    cql_reward_scale: str = setting("none", "experiment 3's reward rescaling", section="cql",
                                    experiment3=True, choices=("none", "max"))

    def check(self) -> None:
        if self.planners < 2 or self.sols < 2 * self.planners:
            raise ConfigError(
                f"--mars-planners >= 2 and --mars-sols >= 2 * planners, got "
                f"{self.planners} planners, {self.sols} sols"
            )


class Mars(Domain):
    """Mars path planning (``envs.mars``): per sol, a planner picks a midpoint and an end waypoint.
    A policy is ``act(states [k, 9], planners [k], action_features [k, 4096, F]) -> [k]`` and
    ``log_probs`` likewise ``-> [k, 4096]``."""

    name = "mars"
    label = "Mars Path Planning"
    settings_type = MarsSettings
    metrics = mars_eval.METRICS
    extra_metrics = ("expert_true_return",)
    higher_is_better = mars_eval.HIGHER_IS_BETTER
    metric_labels = {
        "hausdorff": "Undirected Hausdorff",
        "midpoint_distance": "Distance from Waypoint",
        "final_distance": "Final Distance",
        "log_likelihood": "Log Likelihood",
        "true_return": "True Return",
    }
    demonstration_key = "sol"
    demonstrator_key = "planner"
    feature_description = (
        "path features (the 13 features of the chosen midpoint and of the chosen end waypoint)"
    )
    validity_criterion = ("final_distance", "final_distance")
    validity_goal = "reaches the goal on 90 % of the held-out sols (Mars)"
    shaping_metrics = ("return_r", "demo_rank")
    shaping_higher_is_better = {"return_r": True, "demo_rank": True}
    shaping_labels = {"return_r": "Path-return r", "demo_rank": "Demonstrated path's rank"}
    shaping_block = "held-out sol"

    def runs_ablations(self, config: ProtocolConfig) -> bool:
        return not config.no_ablations  # the paper has Ablations 1-6 on Mars

    def n_demonstrators(self, config: ProtocolConfig) -> int:
        return self.settings(config).planners

    def cql_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        s = self.settings(config)
        return s.cql_iterations, s.cql_batch_size

    @property
    def n_actions(self) -> int:
        from envs.mars.grid import N_ACTIONS

        return N_ACTIONS

    def sols(self, seed: int, config: ProtocolConfig):
        from envs.mars import generate_sols

        s = self.settings(config)
        return generate_sols(s.sols, s.planners, seed)

    def prepare(self, seed: int, config: ProtocolConfig) -> dict:
        from envs.mars import generate_demonstrations

        sols = self.sols(seed, config)
        raw = generate_demonstrations(sols)
        n = self.n_demonstrators(config)
        train = make_demonstrations(raw["train"], n_actions=self.n_actions, n_demonstrators=n)
        heldout = make_demonstrations(raw["heldout"], n_actions=self.n_actions, n_demonstrators=n)
        net = network_inputs(train, n_actions=self.n_actions, n_demonstrators=n)
        x_train, g_train = mars_eval.path_features(train)
        x_held, g_held = mars_eval.path_features(heldout)
        return {
            "sols": sols,
            "train": train,
            "heldout": heldout,
            "downstream": train,
            "net": net,
            "features": (np.concatenate([x_train, x_held]), np.concatenate([g_train, g_held])),
        }

    def score(self, policy, split, data, *, seed, config, demonstrators=None):
        act, log_probs = policy
        return mars_eval.sol_metrics(
            act, log_probs, split, data["sols"], seed=seed, planners=demonstrators
        )

    def cql_policy(self, policy) -> Policy:
        return (lambda s, p, f: policy.act(s, f)), (lambda s, p, f: policy.log_probs(s, f))

    def reference_policies(self, data, seed):
        ceiling, floor = MarsCeiling(data["sols"]), UniformPolicy(self.n_actions, seed=seed)
        return {"ceiling": (ceiling.act, ceiling.log_probs), "floor": (floor.act, floor.log_probs)}

    def true_reward(self, i: int) -> Callable:
        from envs.mars.planners import true_reward

        return lambda obs, who, f: true_reward(f, obs, i)

    def reward_recovery(self, model, heldout, config):
        return mars_eval.reward_recovery(model, heldout, self.n_demonstrators(config))

    def exp4_folds(self, seed, config):
        """One fold of two planners, drawn by the seed: a Mars method takes minutes to train, so
        eight folds of one would cost eight trainings of every method."""
        n = self.n_demonstrators(config)
        if n < 4:
            return super().exp4_folds(seed, config) if n >= 3 else []
        held = np.random.default_rng([seed, 4]).choice(n, size=2, replace=False)
        return [tuple(sorted(int(i) for i in held))]

    def shaping_recovery(self, model, data, *, seed, config):
        from droid_rl.evaluation.shaping import shaping_recovery

        rows = shaping_recovery(model, data["heldout"], data["sols"], seed=seed)
        return [{"source": r["source"], "demonstration": r["sol"], "demonstrator": r["planner"],
                 "metric": r["metric"], "value": r["value"]} for r in rows]

    def kept_paths(self, rows):
        return {int(r["sol"]): r["path"] for r in rows}

    def figure_summary(self, data, paths):
        """The first held-out sol: its planner's waypoints and every method's path, as plain
        data."""
        sol_id, demo = min(mars_eval.demonstrated_paths(data["heldout"]).items())
        return {
            "sol": sol_id,
            "planner": demo["planner"],
            "waypoints": demo["waypoints"].tolist(),
            "paths": {name: kept[sol_id] for name, kept in paths.items()},
        }

    def unit_figures(self, unit: UnitOutput, seed: int, folder: Path,
                     config: ProtocolConfig) -> list[Path]:
        """The first held-out sol with the planner's path and every method's (experiment 2) path:
        the paper methods in one figure, DROID and the ablations in another. The terrain is
        regenerated from the seed."""
        from droid_rl.methods import ABLATIONS, PAPER_METHODS
        from droid_rl.protocol.experiments import LABEL, REFERENCE
        from envs.mars.grid import build_grid
        from envs.mars.render import render_paths

        summary = unit.figure_summary
        sol_id = summary["sol"]
        terrain = self.sols(seed, config).terrain(sol_id)
        grid = build_grid(terrain)
        have = summary["paths"]
        groups = {
            "mars_sol.png": [m for m in PAPER_METHODS if m in have],
            "mars_sol_ablations.png": [m for m in (REFERENCE, *ABLATIONS[:4]) if m in have],
            "mars_sol_ablations_5_6.png": [m for m in (REFERENCE, *ABLATIONS[4:]) if m in have],
        }
        written = []
        for filename, names in groups.items():
            if filename != "mars_sol.png" and len(names) < 2:
                continue  # no ablations were run
            # render_paths has six distinct colours: the expert plus at most five methods per figure
            paths = {"planner (expert)": summary["waypoints"], **{LABEL[m]: have[m] for m in names}}
            written.append(
                render_paths(
                    terrain,
                    grid,
                    paths,
                    folder / filename,
                    title=f"seed {seed}, held-out sol {sol_id} (planner {summary['planner']})",
                )
            )
        return written
