"""The protocol's two domains behind one interface (docs/protocol.md): how a domain generates its
demonstrations, prepares a unit's data, rolls a policy out and scores it, relabels with its true
reward, measures reward recovery and draws its own figures.

A new domain is a :class:`Domain` subclass registered in :data:`DOMAIN_OF` (and its names in
:mod:`droid_rl.protocol.experiments`); nothing else in the package branches on the domain.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path

import numpy as np

import envs  # noqa: F401  (registers the two environments)
from droid_rl.data import make_demonstrations
from droid_rl.evaluation import cartpole as cartpole_eval
from droid_rl.evaluation import mars as mars_eval
from droid_rl.evaluation.reference import CartPoleCeiling, MarsCeiling, UniformPolicy
from droid_rl.evaluation.validity import experiment3_validity
from droid_rl.methods import network_inputs
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.experiments import DOMAIN_LABEL, EXTRA, HIGHER_IS_BETTER, METRICS

__all__ = ["DOMAIN_OF", "CartPole", "Domain", "Mars", "get_domain"]

#: ``(act, log_probs)`` of a policy in a domain's own calling convention (see each domain)
Policy = tuple[Callable, Callable]


class Domain(ABC):
    """One domain of the protocol. Subclasses set the class attributes and the methods below."""

    name: str
    #: the record field of a demonstration's id in the domain's metric rows ("episode", "sol")
    demonstration_key: str
    #: who demonstrated it ("demonstrator", "planner"); also the word the report uses
    demonstrator_key: str
    #: what the heterogeneity test's features are, in the report's words
    feature_description: str
    #: Experiment 3's absolute validity criterion: the keyword of
    #: :func:`droid_rl.evaluation.validity.experiment3_validity` and the metric (of the true
    #: reward's CQL rows) that feeds it
    validity_criterion: tuple[str, str]
    #: whether Experiment 3's CQL runs take vector observations, so that a unit's runs can train
    #: stacked (:func:`droid_rl.downstream.train_cql_stacked`); per-action features cannot
    cql_stackable: bool = False

    @property
    def label(self) -> str:
        return DOMAIN_LABEL[self.name]

    @property
    def metrics(self) -> tuple[str, ...]:
        """The tested metrics, in the order of the report's tables."""
        return METRICS[self.name]

    @property
    def extra_metrics(self) -> tuple[str, ...]:
        """Recorded besides the tested metrics (context, not tested)."""
        return EXTRA[self.name]

    @property
    def higher_is_better(self) -> dict[str, bool]:
        return HIGHER_IS_BETTER[self.name]

    @abstractmethod
    def n_demonstrators(self, config: ProtocolConfig) -> int: ...

    @abstractmethod
    def training_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        """(iterations, batch size) of every method."""

    @abstractmethod
    def cql_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        """(iterations, batch size) of experiment 3's downstream CQL."""

    @abstractmethod
    def prepare(self, seed: int, config: ProtocolConfig) -> dict:
        """A unit's data: ``train`` / ``heldout`` demonstrations, ``net`` (the network sizes and
        input standardisation every method shares, keyword arguments of
        :func:`droid_rl.methods.build_loss`), ``features`` (``[n, d]`` heterogeneity features and
        ``[n]`` demonstrator ids), ``downstream`` (experiment 3's CQL data, the same for every
        reward: the training demonstrations, with CartPole's perturbed rollouts added) and
        whatever :meth:`score` needs besides (initial states, sols)."""

    @abstractmethod
    def score(
        self,
        policy: Policy,
        split,
        data: dict,
        *,
        seed: int,
        config: ProtocolConfig,
        demonstrators: list[int] | None = None,
    ) -> list[dict]:
        """Roll ``policy`` out against every demonstration of ``split`` (of ``demonstrators``
        only, when given) and score it: one row per demonstration, with
        :attr:`demonstration_key`, :attr:`demonstrator_key` and every metric."""

    @abstractmethod
    def cql_policy(self, policy) -> Policy:
        """A downstream CQL policy (:func:`droid_rl.downstream.train_cql`) in :meth:`score`'s
        calling convention."""

    @abstractmethod
    def true_reward(self, i: int) -> Callable:
        """Demonstrator ``i``'s ground-truth reward as a relabelling function
        ``(observation, demonstrator, action_features) -> [T, n_actions]`` for
        :func:`droid_rl.data.relabel_rewards`."""

    @abstractmethod
    def reward_recovery(self, model, heldout, config: ProtocolConfig) -> dict:
        """Correlation of the learned and true rewards (``droid_rl.evaluation.<domain>``)."""

    def kept_paths(self, rows: list[dict]) -> dict[int, list]:
        """From a method's experiment-2 rows, what the unit keeps for the domain's figures."""
        return {}

    def figure_summary(self, data: dict, paths: dict[str, dict]) -> dict | None:
        """Plain data a unit keeps for :meth:`unit_figures` (``paths``: method -> its
        :meth:`kept_paths`), or ``None``."""
        return None

    def unit_figures(
        self, unit: dict, seed: int, folder: Path, config: ProtocolConfig
    ) -> list[Path]:
        """The domain's own figures of one unit's output, written into ``folder``."""
        return []

    @abstractmethod
    def reference_policies(self, data: dict, seed: int) -> dict[str, Policy]:
        """The reference rows' policies (:data:`~droid_rl.protocol.experiments.REFERENCE_ROWS`):
        ``"ceiling"``, the demonstrators' own soft-optimal policies, and ``"floor"``, a
        uniform-random one (:mod:`droid_rl.evaluation.reference`), scored like every method."""

    def validity(self, true_rows: dict, negated_rows: dict, criterion: dict) -> dict:
        """Experiment 3's validity check of one seed from ``demonstration -> value`` maps: the
        true return under the true reward's and the negated reward's CQL policies, and the
        :attr:`validity_criterion` metric (demonstrations that lack a value are left out)."""
        ids = sorted(set(true_rows) & set(negated_rows) & set(criterion))
        keyword, _ = self.validity_criterion
        return experiment3_validity(
            [true_rows[k] for k in ids],
            [negated_rows[k] for k in ids],
            **{keyword: [criterion[k] for k in ids]},
        )


class CartPole(Domain):
    """``droid/HeteroCartPole-v0`` with four demonstrators (``envs.cartpole``). A policy is
    ``act(observations [k, 4], demonstrators [k]) -> actions [k]`` and ``log_probs`` likewise
    ``-> [k, 2]``."""

    name = "cartpole"
    cql_stackable = True
    demonstration_key = "episode"
    demonstrator_key = "demonstrator"
    feature_description = "per-episode mean and standard deviation of each state dimension"
    validity_criterion = ("demonstrator_return", "expert_true_return")
    n_actions = 2

    def n_demonstrators(self, config: ProtocolConfig) -> int:
        return 4  # envs.cartpole's 4 demonstrators

    def training_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        return config.cartpole_iterations, config.cartpole_batch_size

    def cql_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        return config.cartpole_cql_iterations, config.cartpole_batch_size

    def generate(self, seed: int, config: ProtocolConfig) -> dict:
        from envs.cartpole import generate_demonstrations

        raw = generate_demonstrations(
            n_train=config.cartpole_train,
            n_heldout=config.cartpole_heldout,
            seed=seed,
            max_steps=config.cartpole_max_steps,
        )
        out = {
            "train": make_demonstrations(raw["train"], n_actions=2),
            "heldout": make_demonstrations(raw["heldout"], n_actions=2),
            "initial_state": raw["initial_state"],
        }
        out["downstream"] = out["train"]
        if config.cartpole_cql_coverage_episodes:
            from envs.cartpole import coverage_dataset

            # the experts never fail, so CQL on their episodes alone never sees what failing
            # costs; the perturbed rollouts (their own seed stream) are the same for every method
            arrays = coverage_dataset(
                raw["train"],
                config.cartpole_cql_coverage_episodes,
                self.n_demonstrators(config),
                seed,
                config.cartpole_max_steps,
                random_action_share=config.cartpole_cql_random_action_share,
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
            max_steps=config.cartpole_max_steps,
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


class Mars(Domain):
    """Mars path planning (``envs.mars``): per sol, a planner picks a midpoint and an end waypoint.
    A policy is ``act(states [k, 9], planners [k], action_features [k, 4096, F]) -> [k]`` and
    ``log_probs`` likewise ``-> [k, 4096]``."""

    name = "mars"
    demonstration_key = "sol"
    demonstrator_key = "planner"
    feature_description = (
        "path features (the 13 features of the chosen midpoint and of the chosen end waypoint)"
    )
    validity_criterion = ("final_distance", "final_distance")

    def n_demonstrators(self, config: ProtocolConfig) -> int:
        return config.mars_planners

    def training_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        return config.mars_iterations, config.mars_batch_size

    def cql_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        return config.mars_cql_iterations, config.mars_cql_batch_size

    @property
    def n_actions(self) -> int:
        from envs.mars.grid import N_ACTIONS

        return N_ACTIONS

    def sols(self, seed: int, config: ProtocolConfig):
        from envs.mars import generate_sols

        return generate_sols(config.mars_sols, config.mars_planners, seed)

    def prepare(self, seed: int, config: ProtocolConfig) -> dict:
        from envs.mars import generate_demonstrations

        sols = self.sols(seed, config)
        raw = generate_demonstrations(sols)
        n = config.mars_planners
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

    def unit_figures(self, unit, seed, folder, config):
        """The first held-out sol with the planner's path and every method's (experiment 2) path:
        the paper methods in one figure, DROID and the ablations in another. The terrain is
        regenerated from the seed."""
        from droid_rl.methods import ABLATIONS, PAPER_METHODS
        from droid_rl.protocol.experiments import LABEL, REFERENCE
        from envs.mars.grid import build_grid
        from envs.mars.render import render_paths

        summary = unit["sol_figure"]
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


DOMAIN_OF: dict[str, Domain] = {"cartpole": CartPole(), "mars": Mars()}


def get_domain(name: str) -> Domain:
    return DOMAIN_OF[name]
