"""The Lunar Lander domain (``droid/HeteroLunarLander-v0``, four pilots, ``envs.lunarlander``;
docs/lunarlander.md): its settings and its binding to the env and to
:mod:`droid_rl.evaluation.lunarlander`. A policy is ``act(observations [k, 8], pilots [k]) ->
actions [k]`` and ``log_probs`` likewise ``-> [k, 4]``.

A pilot's true reward ``R_i(s, a, s')`` reads the next state and whether the step ended the
episode, so Experiment 3 relabels through :class:`~droid_rl.data.TransitionRewardRelabel`
(CartPole's and Mars's rewards are functions of the state and action alone).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

import envs  # noqa: F401  (registers the environments)
from droid_rl.data import TransitionRewardRelabel, make_demonstrations
from droid_rl.downstream import SUPPORTS
from droid_rl.errors import ConfigError
from droid_rl.evaluation import lunarlander as lunar_eval
from droid_rl.evaluation.reference import LunarLanderCeiling, UniformPolicy
from droid_rl.methods import network_inputs
from droid_rl.protocol.domains.base import Domain, Policy
from droid_rl.protocol.domains.settings import DomainSettings, setting

if TYPE_CHECKING:
    from droid_rl.protocol.config import ProtocolConfig

__all__ = ["LunarLander", "LunarLanderSettings"]


@dataclass(frozen=True)
class LunarLanderSettings(DomainSettings):
    """Lunar Lander's sizes and Experiment 3's CQL settings. The CQL settings are the ones its
    calibration on the true reward picks by its rule (docs/findings/calibration.md, "Lunar
    Lander"): weight 0.1, rewards rescaled into [-1, 1], 200 perturbed episodes and a C51 support
    spanning the data's own returns. They separate the true reward from its negation on both
    calibration seeds, but no setting tried reaches 90 % of the pilots' return: where a unit's
    validity check fails, its Experiment 3 is reported as descriptive, as on any domain."""

    domain = "lunarlander"

    train: int = setting(40, "training episodes", quick=24)
    heldout: int = setting(20, "held-out episodes", quick=12)
    max_steps: int = setting(1000, "episode length cap (Gymnasium's time limit)", quick=400)
    iterations: int = setting(1000, "training iterations", quick=500, minimum=1)
    batch_size: int = setting(256, "transitions per step", minimum=1)
    cql_iterations: int = setting(50_000, "downstream CQL iterations", quick=300, minimum=1,
                                  experiment3=True)
    cql_lr: float = setting(1e-3, "experiment 3's CQL Adam learning rate", section="cql",
                            experiment3=True)
    cql_weight: float = setting(0.1, "experiment 3's CQL conservative weight", section="cql",
                                experiment3=True)
    cql_reward_scale: str = setting("max", "experiment 3's reward rescaling", section="cql",
                                    experiment3=True, choices=("none", "max"))
    cql_support: str = setting(
        "data_returns", "experiment 3's C51 support: the data's own returns-to-go or the rewards' "
        "bound (docs/findings/calibration.md, \"Lunar Lander\")", section="cql", experiment3=True,
        choices=SUPPORTS)
    cql_coverage_episodes: int = setting(
        200, "experiment 3: perturbed pilot episodes added to the CQL data (0: none)", quick=40,
        section="cql_data", experiment3=True)
    cql_random_action_share: float = setting(
        0.3, "experiment 3: per-step probability of a random action in those episodes",
        section="cql_data", experiment3=True)

    def check(self) -> None:
        if self.cql_coverage_episodes != 0 and self.cql_coverage_episodes < 4:
            raise ConfigError("--lunarlander-cql-coverage-episodes: expected 0 (none) or an "
                              f"integer >= 4 (one per pilot), got {self.cql_coverage_episodes}")
        if not 0 <= self.cql_random_action_share <= 1:
            raise ConfigError("--lunarlander-cql-random-action-share: expected a number in [0, 1], "
                              f"got {self.cql_random_action_share}")
        if not 2 <= self.max_steps <= 1000:
            raise ConfigError(f"--lunarlander-max-steps: expected 2..1000, got {self.max_steps}")
        if min(self.train, self.heldout) < 8:
            raise ConfigError("--lunarlander-train/--lunarlander-heldout: expected >= 8 (2 per pilot)")


class LunarLander(Domain):
    """``droid/HeteroLunarLander-v0`` with four pilots (``envs.lunarlander``)."""

    name = "lunarlander"
    label = "Lunar Lander"
    settings_type = LunarLanderSettings
    metrics = lunar_eval.METRICS
    extra_metrics = ("expert_true_return", "length")
    higher_is_better = lunar_eval.HIGHER_IS_BETTER
    metric_labels = {
        "kl": "KL Divergence",
        "frechet": "Fréchet Distance",
        "hausdorff": "Undirected Hausdorff",
        "log_likelihood": "Log Likelihood",
        "true_return": "True Return",
        "landed": "Landing Rate",
        "crashed": "Crash Rate",
    }
    n_actions = 4
    cql_stackable = True
    demonstration_key = "episode"
    demonstrator_key = "demonstrator"  # the rows' field, and the report's word
    feature_description = "per-episode mean and standard deviation of each observation dimension"
    validity_criterion = ("demonstrator_return", "expert_true_return")
    validity_goal = "reaches 90 % of the pilots' own true return (Lunar Lander)"
    shaping_metrics = ("epic", "return_r")
    shaping_higher_is_better = {"epic": False, "return_r": True}
    shaping_labels = {"epic": "EPIC distance", "return_r": "Episode-return r"}
    shaping_block = "demonstrator"

    def n_demonstrators(self, config: ProtocolConfig) -> int:
        return 4  # envs.lunarlander's 4 pilots

    def generate(self, seed: int, config: ProtocolConfig) -> dict:
        from envs.lunarlander import coverage_dataset, generate_demonstrations

        s = self.settings(config)
        raw = generate_demonstrations(n_train=s.train, n_heldout=s.heldout, seed=seed,
                                      max_steps=s.max_steps)
        out = {"train": make_demonstrations(raw["train"], n_actions=self.n_actions),
               "heldout": make_demonstrations(raw["heldout"], n_actions=self.n_actions),
               "reset_seed": raw["reset_seed"]}
        out["downstream"] = out["train"]
        if s.cql_coverage_episodes:
            # the perturbed rollouts (their own seed stream) are the same for every method
            arrays = coverage_dataset(raw["train"], s.cql_coverage_episodes,
                                      self.n_demonstrators(config), seed, s.max_steps,
                                      random_action_share=s.cql_random_action_share)
            out["downstream"] = make_demonstrations(arrays, n_actions=self.n_actions)
        return out

    @staticmethod
    def features(*splits) -> tuple[np.ndarray, np.ndarray]:
        """Per episode: mean and standard deviation of each observation dimension (16 features:
        where and how fast the lander flies, its tilt, its legs' contact), and its pilot
        (:func:`droid_rl.stats.heterogeneity.episode_features`)."""
        from droid_rl.stats.heterogeneity import episode_features

        parts = [episode_features(demos) for demos in splits]
        return (np.concatenate([p.values for p in parts]),
                np.concatenate([p.demonstrators for p in parts]))

    def prepare(self, seed: int, config: ProtocolConfig) -> dict:
        data = self.generate(seed, config)
        data["net"] = network_inputs(data["train"], n_actions=self.n_actions,
                                     n_demonstrators=self.n_demonstrators(config))
        data["features"] = self.features(data["train"], data["heldout"])
        return data

    def score(self, policy, split, data, *, seed, config, demonstrators=None):
        act, log_probs = policy
        return lunar_eval.episode_metrics(act, log_probs, split, data["reset_seed"],
                                          max_steps=self.settings(config).max_steps,
                                          demonstrators=demonstrators)

    def cql_support(self, config: ProtocolConfig) -> str:
        return self.settings(config).cql_support

    def cql_policy(self, policy) -> Policy:
        return (lambda o, w: policy.act(o)), (lambda o, w: policy.log_probs(o))

    def reference_policies(self, data, seed):
        ceiling, floor = LunarLanderCeiling(), UniformPolicy(self.n_actions, seed=seed)
        return {"ceiling": (ceiling.act, ceiling.log_probs), "floor": (floor.act, floor.log_probs)}

    def true_reward(self, i: int) -> TransitionRewardRelabel:
        from envs.lunarlander import true_reward

        return TransitionRewardRelabel(lambda s, a, s2, d: true_reward(s, a, s2, d, i))

    def negated_true_reward(self, i: int) -> TransitionRewardRelabel:
        from envs.lunarlander import true_reward

        return TransitionRewardRelabel(lambda s, a, s2, d: -true_reward(s, a, s2, d, i))

    def reward_recovery(self, model, heldout, config):
        return lunar_eval.reward_recovery(model, heldout, self.n_demonstrators(config))

    def shaping_recovery(self, model, data, *, seed, config):
        from droid_rl.evaluation.episodic_shaping import recovery_episodes

        episodes, ids = recovery_episodes(data)
        rows = lunar_eval.shaping_recovery(model, episodes, ids, self.n_demonstrators(config),
                                           seed=seed)
        return [{**r, "demonstration": r["demonstrator"]} for r in rows]
