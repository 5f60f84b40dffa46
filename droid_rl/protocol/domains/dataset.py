"""A user's demonstrations as a protocol domain (docs/own_data.md#benchmark-your-data): the
domain behind ``droid-rl benchmark --data``, made from a validated
:class:`~droid_rl.data.DemonstrationSet`.

Each seed splits the same episodes anew, per demonstrator
(:func:`droid_rl.data.split_demonstration_set`: 0.8 of each one's episodes to train on, at least
one held out), and trains every chosen method on the training part with the same iterations,
batch size, learning rate and networks. Without a true reward or the demonstrators' own policies,
what can always be measured is how well each method predicts each demonstrator's recorded
actions: Experiments 1 and 2 score the log-likelihood of the training and of the held-out
episodes' actions. With an environment the policies are rolled out too
(:func:`droid_rl.evaluation.score_rollouts`), and with recorded rewards as well Experiment 3 runs
on them. Everything the built-in domains report and this one cannot (reward recovery, the ceiling
row and its headroom, and as the case may be the rollout metrics and Experiment 3) is named with
its reason (:class:`~droid_rl.protocol.domains.Capabilities`).

A policy is ``act(observations [k, d], demonstrators [k][, action_features [k, A, F]]) ->
actions [k]`` and ``log_probs`` likewise ``-> [k, A]``.

The domain is registered only for the sweep over its data
(:func:`~droid_rl.protocol.domains.only_registered`), never on import: a config made elsewhere
holds no settings of it. Its settings hold what rebuilds it (the sources, the demonstrator field,
the content fingerprint), so that a Ray worker rebuilds it (:meth:`DataSetSettings.build_domain`)
and the cache keys its jobs on the data's content.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from droid_rl.data.sources import (
    DemonstrationSet,
    load_demonstration_set,
    split_demonstration_set,
)
from droid_rl.errors import ConfigError, DemonstrationError
from droid_rl.evaluation.env_rollouts import TRAJECTORY_METRICS, score_rollouts
from droid_rl.evaluation.reference import UniformPolicy
from droid_rl.methods import ANCHORS, PAPER_METHODS, check_methods, network_inputs
from droid_rl.protocol.domains.base import Capabilities, Domain, NotComputable, Policy
from droid_rl.protocol.domains.settings import DomainSettings, setting
from droid_rl.protocol.experiments import FLOOR

if TYPE_CHECKING:
    from droid_rl.protocol.config import ProtocolConfig

__all__ = ["DEFAULT_METHODS", "DataSet", "DataSetSettings", "RecordedReward"]

#: What ``--methods`` defaults to: the paper's four methods, then the anchors.
DEFAULT_METHODS = (*PAPER_METHODS, *ANCHORS)


@dataclass(frozen=True)
class DataSetSettings(DomainSettings):
    """A user's data set: what it is (its sources, demonstrator field, content fingerprint, the
    environment, the methods and the heterogeneity test's fields) and its sizes. The sizes default
    to the paper's budget of CartPole (supplement Table 1: 1000 iterations of 256 transitions);
    the CQL settings are CartPole's calibrated ones (docs/protocol.md "Calibration"), which were
    not calibrated on this data."""

    domain = "dataset"

    sources: str = setting("[]", "the data's sources, a JSON list of Minari ids and folders",
                           section="extent", identity=True)
    demonstrator_field: str = setting("", "the field naming each episode's demonstrator ('': one "
                                      "source per demonstrator)", section="extent", identity=True)
    n_actions: int = setting(0, "the action count where the data cannot tell (0: from the data)",
                             section="extent", minimum=0, identity=True)
    methods: str = setting(" ".join(DEFAULT_METHODS), "the methods trained, space-separated",
                           section="extent", identity=True)
    feature_keys: str = setting("observation", "the fields the heterogeneity test summarises per "
                                "episode, space-separated", section="extent", identity=True)
    # in the cache keys: a job's result depends on the data's content and the environment
    fingerprint: str = setting("", "SHA-256 of the data's content (DemonstrationSet.fingerprint)",
                               identity=True)
    env: str = setting("", "the Gymnasium env id the policies are scored in ('': none)",
                       identity=True)
    train_fraction: float = setting(0.8, "share of each demonstrator's episodes trained on")
    max_steps: int = setting(0, "rollout length cap, with an environment (0: the data's longest "
                             "episode; a rollout also ends where the env ends it)", minimum=0)
    iterations: int = setting(1000, "training iterations", minimum=1)
    batch_size: int = setting(256, "transitions per step", minimum=1)
    cql_iterations: int = setting(50_000, "downstream CQL iterations", minimum=1,
                                  experiment3=True)
    cql_lr: float = setting(1e-3, "experiment 3's CQL Adam learning rate", section="cql",
                            experiment3=True)
    cql_weight: float = setting(0.001, "experiment 3's CQL conservative weight", section="cql",
                                experiment3=True)
    cql_reward_scale: str = setting("none", "experiment 3's reward rescaling", section="cql",
                                    experiment3=True, choices=("none", "max"))

    def check(self) -> None:
        if not 0 < self.train_fraction < 1:
            raise ConfigError(f"--train-fraction: expected a number in (0, 1), got "
                              f"{self.train_fraction}")
        try:
            sources = json.loads(self.sources)
        except json.JSONDecodeError:
            sources = None
        if not isinstance(sources, list) or not all(isinstance(s, str) for s in sources):
            raise ConfigError(f"--data: expected a list of dataset ids or folders, got "
                              f"{self.sources!r}")
        check_methods(self.methods.split())
        if not self.feature_keys.split():
            raise ConfigError("--feature-keys: expected at least one field name")

    @property
    def source_list(self) -> list[str]:
        return json.loads(self.sources)

    def load(self) -> DemonstrationSet:
        """The data these settings name, read and checked again (raises
        :class:`~droid_rl.errors.DemonstrationError` when its content is not the one the
        fingerprint names)."""
        dataset = load_demonstration_set(
            self.source_list, demonstrator_field=self.demonstrator_field or None,
            n_actions=self.n_actions or None)
        if self.fingerprint and dataset.fingerprint() != self.fingerprint:
            raise DemonstrationError(
                f"fingerprint: the data at {self.source_list} is not the data this sweep was "
                f"set up with (content {dataset.fingerprint()[:12]}..., expected "
                f"{self.fingerprint[:12]}...)")
        return dataset

    def build_domain(self) -> DataSet:
        return DataSet(self.load(), env=self.env or None)


class RecordedReward(Transform):
    """Experiment 3's "true reward" of a user's data set: each transition's own recorded reward
    (``("next", "reward")``, times ``sign``: -1 is the negated control), whoever demonstrated it.
    A transform, for :func:`droid_rl.data.relabel_rewards`."""

    def __init__(self, sign: float = 1.0) -> None:
        super().__init__(in_keys=[("next", "reward")], out_keys=[("next", "reward")])
        self.sign = float(sign)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if ("next", "reward") not in tensordict.keys(True):
            raise DemonstrationError("next/reward: the data records no reward to relabel with")
        return tensordict.set(("next", "reward"), self.sign * tensordict["next", "reward"])

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)


#: the rollout metrics' labels and directions (docs/own_data.md#rollouts-in-your-environment)
_LABELS = {"log_likelihood": "Log Likelihood", "kl": "KL Divergence",
           "frechet": "Fréchet Distance", "hausdorff": "Undirected Hausdorff",
           "env_return": "Environment Return"}
_HIGHER = {"log_likelihood": True, "kl": False, "frechet": False, "hausdorff": False,
           "env_return": True}


class DataSet(Domain):
    """A user's :class:`~droid_rl.data.DemonstrationSet` as a domain: the log-likelihood of the
    demonstrators' actions always; with an environment ``env`` (a Gymnasium id the data fits,
    :func:`droid_rl.data.check_env`), rollouts from each demonstration's reset seed, scored
    against it (:func:`droid_rl.evaluation.score_rollouts`: Fréchet, Hausdorff, KL and the env's
    return; by the env's return only without reset seeds), and, where the data records rewards,
    Experiment 3 on them."""

    name = "dataset"
    label = "Your data"
    settings_type = DataSetSettings
    demonstration_key = "episode"
    demonstrator_key = "demonstrator"
    heterogeneity_scope = "every episode of the data, once (every seed splits the same episodes)"
    # the criterion: 90 % of the held-out demonstrations' own recorded return
    validity_criterion = ("demonstrator_return", "demonstration_return")
    return_metric = "env_return"
    reference_reward_name = "recorded reward"
    return_name = "env return"
    validity_goal = "reaches 90 % of the held-out demonstrations' own recorded return (your data)"
    # the data's return is recorded, not a known true return
    validity_criterion_words = "share of the held-out demonstrations' own recorded return"

    def __init__(self, dataset: DemonstrationSet, env: str | None = None) -> None:
        if not isinstance(dataset, DemonstrationSet):
            raise ConfigError(f"dataset: expected a DemonstrationSet, got {type(dataset).__name__}")
        self.dataset, self.env = dataset, env or None
        self.n_actions = dataset.n_actions
        self.paired = self.env is not None and dataset.reset_seeds is not None
        # vector observations: Experiment 3's CQL runs can train stacked, each bitwise its own
        # run (--cql-stack); per-action features cannot
        self.cql_stackable = dataset.feature_shape is None
        if self.env is None:
            metrics = ("log_likelihood",)
        elif self.paired:
            metrics = ("log_likelihood", *TRAJECTORY_METRICS, "env_return")
        else:
            metrics = ("log_likelihood", "env_return")
        self.metrics = metrics
        self.higher_is_better = {m: _HIGHER[m] for m in metrics}
        self.metric_labels = {m: _LABELS[m] for m in metrics}
        extra = ("length",) if self.env is not None else ()
        self.extra_metrics = extra + (("demonstration_return",) if dataset.has_rewards else ())

    # ---- what it is ------------------------------------------------------------------------

    def feature_keys(self, config: ProtocolConfig) -> list[str]:
        return self.settings(config).feature_keys.split()

    #: the report's words; the section "Are my demonstrators really different?" names the fields
    feature_description = ("per-episode summaries of the fields named below (mean and standard "
                           "deviation of each dimension; the share of each action)")

    def capabilities(self, config: ProtocolConfig) -> Capabilities:
        missing = [
            NotComputable("reward recovery", "the data has no true reward to correlate a "
                          "learned reward with"),
            NotComputable("the ceiling reference row, and the headroom between ceiling and "
                          "floor", "the demonstrators' own policies are unknown: only their "
                          "recorded actions are"),
        ]
        if self.env is None:
            missing.append(NotComputable(
                "rollout metrics (Fréchet, Hausdorff and KL distances to the demonstrations, "
                "the environment's return)", "no environment: give --env ENV_ID (the default is "
                "the env a Minari dataset was recorded in)"))
        elif not self.paired:
            missing.append(NotComputable(
                "Fréchet, Hausdorff and KL distances to each held-out demonstration",
                "the data stores no reset seeds, so a rollout cannot start where its "
                "demonstration did; the rollouts are scored by the environment's return only"))
        why = [] if self.dataset.has_rewards else [("the data records no reward for its "
                                                   "validity check")]
        if self.env is None:
            why.append("no environment scores the CQL policies by its return")
        if why:
            missing.append(NotComputable("Experiment 3 (downstream CQL on each learned reward)",
                                         "; ".join(why)))
        if "droid" not in self.chosen_methods(config):
            missing.append(NotComputable(
                "the rank tests (a Friedman test, then Nemenyi tests of DROID against each "
                "method) and DROID's wins, ties and losses", "DROID is not among --methods; "
                "the chosen methods' means are shown"))
        return Capabilities(experiment3=not why, reward_recovery=False, references=(FLOOR,),
                            not_computable=tuple(missing))

    def max_steps(self, config: ProtocolConfig) -> int:
        """The rollouts' step cap: the setting, or the data's longest episode (its recording's own
        cap, so that a rollout is compared with demonstrations as long as it may be)."""
        cap = self.settings(config).max_steps
        return cap or int(self.dataset.demos["step"].max()) + 1

    def chosen_methods(self, config: ProtocolConfig) -> tuple[str, ...]:
        return tuple(self.settings(config).methods.split())

    def n_demonstrators(self, config: ProtocolConfig) -> int:
        return self.dataset.n_demonstrators

    # ---- a unit's data and its scores --------------------------------------------------------

    def prepare(self, seed: int, config: ProtocolConfig) -> dict:
        from droid_rl.stats.heterogeneity import episode_features

        split = split_demonstration_set(self.dataset, seed=seed,
                                        train_fraction=self.settings(config).train_fraction)
        train, heldout = split.train.demos, split.heldout.demos
        feats = episode_features(self.dataset.demos, self.feature_keys(config))
        return {
            "train": train,
            "heldout": heldout,
            "downstream": train,
            "net": network_inputs(train, n_actions=self.n_actions,
                                  n_demonstrators=self.dataset.n_demonstrators),
            "features": (feats.values, feats.demonstrators),
        }

    def score(self, policy, split, data, *, seed, config, demonstrators=None):
        """One row per episode of ``split`` (in storage order): the mean log-probability of the
        demonstrator's recorded actions under ``policy`` (nats per step), and with an environment
        the rollout's scores (:meth:`rollout_scores`)."""
        _, log_probs = policy
        obs, who = split["observation"].numpy(), split["demonstrator"].numpy()
        action, episode = split["action"].numpy(), split["episode"].numpy()
        feats = split.get("action_features", None)
        logp = log_probs(obs, who) if feats is None else log_probs(obs, who, feats.numpy())
        chosen = np.asarray(logp)[np.arange(len(action)), action]
        reward = split.get(("next", "reward"), None)
        _, first = np.unique(episode, return_index=True)
        rows = []
        for e in episode[np.sort(first)]:
            sel = episode == e
            i = int(who[sel][0])
            if demonstrators is not None and i not in demonstrators:
                continue
            row = {"episode": int(e), "demonstrator": i,
                   "log_likelihood": float(chosen[sel].mean())}
            if reward is not None:
                row["demonstration_return"] = float(reward[torch.from_numpy(sel)].sum())
            rows.append(row)
        if self.env is not None:
            rows = self.rollout_scores(policy, split, rows, seed=seed, config=config,
                                       demonstrators=demonstrators)
        return rows

    def rollout_scores(self, policy, split, rows: list[dict], *, seed: int,
                       config: ProtocolConfig, demonstrators=None) -> list[dict]:
        """``rows`` with each episode's rollout scores: paired with its demonstration by its reset
        seed (Fréchet, Hausdorff, KL, env return, length), or, without reset seeds, the ``j``-th
        rollout of a demonstrator (from reset ``seed + j``, the same for every method) given to
        its ``j``-th episode (env return, length)."""
        act, _ = policy
        ids = [r["episode"] for r in rows]
        seeds = self.dataset.reset_seeds
        scores = score_rollouts(
            act, self.env, split, max_steps=self.max_steps(config), seed=seed,
            reset_seeds=None if seeds is None else {e: seeds[e] for e in
                                                    np.unique(split["episode"].numpy())},
            demonstrators=demonstrators)
        if self.paired:
            by_episode = {s.episode: s for s in scores.episodes}
            matched = [by_episode[e] for e in ids]
        else:  # demonstrator by demonstrator, as many rollouts as it has episodes here
            queue = {}
            for s in scores.episodes:
                queue.setdefault(s.demonstrator, []).append(s)
            matched = [queue[r["demonstrator"]].pop(0) for r in rows]
        out = []
        for row, s in zip(rows, matched):
            row = {**row, "env_return": s.env_return, "length": s.length}
            if self.paired:
                row |= {m: getattr(s, m) for m in TRAJECTORY_METRICS}
            out.append(row)
        return out

    def cql_policy(self, policy) -> Policy:
        return (lambda o, w, *f: policy.act(o, *f)), (lambda o, w, *f: policy.log_probs(o, *f))

    def reference_policies(self, data, seed):
        floor = UniformPolicy(self.n_actions, seed=seed)
        return {FLOOR: (floor.act, floor.log_probs)}

    def true_reward(self, i: int) -> RecordedReward:
        """The data's own recorded reward (every demonstrator's transitions keep theirs)."""
        if not self.dataset.has_rewards:
            raise ConfigError("true_reward: the data records no reward (Experiment 3 is not "
                              "computable here)")
        return RecordedReward(1.0)

    def negated_true_reward(self, i: int) -> RecordedReward:
        self.true_reward(i)
        return RecordedReward(-1.0)

    def reward_recovery(self, model, heldout, config):
        raise ConfigError("reward_recovery: a user's data set has no true reward to recover")

    # ---- heterogeneity -----------------------------------------------------------------------

    def heterogeneity(self, runs, config: ProtocolConfig):
        """:func:`~droid_rl.stats.demonstrator_heterogeneity` of the data's episodes, once: every
        seed's unit holds the same episodes, which pooled would count each several times."""
        from droid_rl.stats import demonstrator_heterogeneity

        return demonstrator_heterogeneity(
            self.dataset.demos, names=self.dataset.demonstrators, keys=self.feature_keys(config),
            permutations=config.permutations, seed=config.seeds[0])

    def report_lines(self, stats, config: ProtocolConfig) -> list[str]:
        """"Are my demonstrators really different?": every pair's verdict in words."""
        het = stats.heterogeneity
        p, labels = het.p_adjusted.to_numpy(), list(het.labels)
        keys = ", ".join(f"`{k}`" for k in self.feature_keys(config))
        lines = [
            "### Are my demonstrators really different?",
            "",
            (f"One sample per episode, summarising {keys} over the episode (the mean and "
             "standard deviation of each dimension; for actions, the share of each); pairwise "
             f"PERMANOVA, {het.permutations} permutations, Holm-corrected over the "
             f"{len(labels) * (len(labels) - 1) // 2} pairs, α = {het.alpha:g}."),
            "",
        ]
        for i, a in enumerate(labels):
            for j in range(i + 1, len(labels)):
                verdict = ("they differ" if p[i, j] < het.alpha
                           else "no evidence that they differ")
                lines.append(f"- {a} vs {labels[j]}: {verdict} (adjusted p = {p[i, j]:.3g})")
        return lines + [""]
