"""The CartPole domain (``droid/HeteroCartPole-v0``, four demonstrators, ``envs.cartpole``): its
settings and its binding to the env and to :mod:`droid_rl.evaluation.cartpole`. A policy is
``act(observations [k, 4], demonstrators [k]) -> actions [k]`` and ``log_probs`` likewise
``-> [k, 2]``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

import envs  # noqa: F401  (registers the environments)
from droid_rl.data import make_demonstrations
from droid_rl.errors import ConfigError
from droid_rl.evaluation import cartpole as cartpole_eval
from droid_rl.evaluation.reference import CartPoleCeiling, UniformPolicy
from droid_rl.methods import network_inputs
from droid_rl.protocol.domains.base import Domain, Policy
from droid_rl.protocol.domains.settings import DomainSettings, setting

if TYPE_CHECKING:
    from droid_rl.protocol.config import ProtocolConfig

__all__ = ["CartPole", "CartPoleSettings"]


@dataclass(frozen=True)
class CartPoleSettings(DomainSettings):
    """CartPole's sizes (episodes, steps, optimiser steps, transitions per step) and experiment
    3's CQL settings. The CQL defaults are the calibration's choice (docs/protocol.md
    "Calibration"): the one setting tried that passes the validity check on both calibration
    seeds, which also needs 50 000 CQL iterations."""

    domain = "cartpole"

    ablations: bool = setting(
        False, "run Ablations 1-6 as well (experiments 1-2; beyond the paper, which has them on "
        "Mars)", section="extent")
    train: int = setting(40, "training episodes")
    heldout: int = setting(20, "held-out episodes")
    max_steps: int = setting(500, "episode length cap", quick=200)
    iterations: int = setting(1000, "training iterations", quick=500, minimum=1)
    batch_size: int = setting(256, "transitions per step", minimum=1)
    cql_iterations: int = setting(50_000, "downstream CQL iterations", quick=300, minimum=1,
                                  experiment3=True)
    cql_lr: float = setting(1e-3, "experiment 3's CQL Adam learning rate", section="cql",
                            experiment3=True)
    cql_weight: float = setting(0.001, "experiment 3's CQL conservative weight", section="cql",
                                experiment3=True)
    cql_reward_scale: str = setting("none", "experiment 3's reward rescaling", section="cql",
                                    experiment3=True, choices=("none", "max"))
    # the experts never fail, so CQL on their episodes alone never sees what failing costs: the
    # demonstrations plus this many perturbed expert rollouts (each action random with the given
    # probability)
    cql_coverage_episodes: int = setting(
        40, "experiment 3: perturbed expert episodes added to the CQL data (0: none)",
        section="cql_data", experiment3=True)
    cql_random_action_share: float = setting(
        0.3, "experiment 3: per-step probability of a random action in those episodes",
        section="cql_data", experiment3=True)

    def check(self) -> None:
        if self.cql_coverage_episodes != 0 and self.cql_coverage_episodes < 4:
            raise ConfigError(
                "--cartpole-cql-coverage-episodes: expected 0 (none) or an integer >= 4 (one per "
                f"demonstrator), got {self.cql_coverage_episodes}"
            )
        if not 0 <= self.cql_random_action_share <= 1:
            raise ConfigError("--cartpole-cql-random-action-share: expected a number in [0, 1], "
                              f"got {self.cql_random_action_share}")
        if self.max_steps < 2:
            raise ConfigError("--cartpole-max-steps: expected >= 2")
        if min(self.train, self.heldout) < 8:
            raise ConfigError(
                "--cartpole-train/--cartpole-heldout: expected >= 8 (2 per demonstrator)"
            )


class CartPole(Domain):
    """``droid/HeteroCartPole-v0`` with four demonstrators (``envs.cartpole``)."""

    name = "cartpole"
    label = "CartPole"
    settings_type = CartPoleSettings
    metrics = cartpole_eval.METRICS
    extra_metrics = ("expert_true_return", "length")
    higher_is_better = cartpole_eval.HIGHER_IS_BETTER
    metric_labels = {
        "kl": "KL Divergence",
        "frechet": "Fréchet Distance",
        "hausdorff": "Undirected Hausdorff",
        "log_likelihood": "Log Likelihood",
        "true_return": "True Return",
    }
    n_actions = 2
    cql_stackable = True
    demonstration_key = "episode"
    demonstrator_key = "demonstrator"
    feature_description = "per-episode mean and standard deviation of each state dimension"
    validity_criterion = ("demonstrator_return", "expert_true_return")
    validity_goal = "reaches 90 % of the demonstrators' own true return (CartPole)"
    shaping_metrics = ("epic", "return_r")
    shaping_higher_is_better = {"epic": False, "return_r": True}
    shaping_labels = {"epic": "EPIC distance", "return_r": "Episode-return r"}

    def runs_ablations(self, config: ProtocolConfig) -> bool:
        return self.settings(config).ablations

    def n_demonstrators(self, config: ProtocolConfig) -> int:
        return 4  # envs.cartpole's 4 demonstrators

    def generate(self, seed: int, config: ProtocolConfig) -> dict:
        from envs.cartpole import generate_demonstrations

        s = self.settings(config)
        raw = generate_demonstrations(
            n_train=s.train, n_heldout=s.heldout, seed=seed, max_steps=s.max_steps
        )
        out = {
            "train": make_demonstrations(raw["train"], n_actions=2),
            "heldout": make_demonstrations(raw["heldout"], n_actions=2),
            "initial_state": raw["initial_state"],
        }
        out["downstream"] = out["train"]
        if s.cql_coverage_episodes:
            from envs.cartpole import coverage_dataset

            # the perturbed rollouts (their own seed stream) are the same for every method
            arrays = coverage_dataset(
                raw["train"],
                s.cql_coverage_episodes,
                self.n_demonstrators(config),
                seed,
                s.max_steps,
                random_action_share=s.cql_random_action_share,
            )
            out["downstream"] = make_demonstrations(arrays, n_actions=2)
        return out

    @staticmethod
    def features(*splits) -> tuple[np.ndarray, np.ndarray]:
        """Per episode: mean and standard deviation of each state dimension (8 features), and its
        demonstrator. CartPole has no "path features"; these summarise where and how much the
        expert moves (cart position, velocity, pole angle, angular velocity), which is what tells
        the demonstrators' strategies apart."""
        x, groups = [], []
        for demos in splits:
            obs = demos["observation"].numpy()
            episode, who = demos["episode"].numpy(), demos["demonstrator"].numpy()
            for e in np.unique(episode):
                sel = episode == e
                x.append(np.concatenate([obs[sel].mean(0), obs[sel].std(0)]))
                groups.append(int(who[sel][0]))
        return np.stack(x), np.array(groups)

    def prepare(self, seed: int, config: ProtocolConfig) -> dict:
        data = self.generate(seed, config)
        train, heldout = data["train"], data["heldout"]
        data["net"] = network_inputs(
            train, n_actions=self.n_actions, n_demonstrators=self.n_demonstrators(config)
        )
        data["features"] = self.features(train, heldout)
        return data

    def score(self, policy, split, data, *, seed, config, demonstrators=None):
        act, log_probs = policy
        return cartpole_eval.episode_metrics(
            act,
            log_probs,
            split,
            data["initial_state"],
            demonstrators=demonstrators,
            max_steps=self.settings(config).max_steps,
            seed=seed,
        )

    def cql_policy(self, policy) -> Policy:
        return (lambda o, w: policy.act(o)), (lambda o, w: policy.log_probs(o))

    def reference_policies(self, data, seed):
        ceiling, floor = CartPoleCeiling(), UniformPolicy(self.n_actions, seed=seed)
        return {"ceiling": (ceiling.act, ceiling.log_probs), "floor": (floor.act, floor.log_probs)}

    def true_reward(self, i: int) -> Callable:
        from envs.cartpole import true_reward

        return lambda obs, who, feats: true_reward(obs, i)

    def reward_recovery(self, model, heldout, config):
        return cartpole_eval.reward_recovery(model, heldout, self.n_demonstrators(config))

    def shaping_recovery(self, model, data, *, seed, config):
        from droid_rl.evaluation.episodic_shaping import recovery_episodes

        episodes, ids = recovery_episodes(data)
        rows = cartpole_eval.shaping_recovery(model, episodes, ids, self.n_demonstrators(config),
                                              seed=seed)
        return [{**r, "demonstration": r["demonstrator"]} for r in rows]
