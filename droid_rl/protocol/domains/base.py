"""The interface of one protocol domain (docs/domains.md): how a domain
generates its demonstrations, prepares a unit's data, rolls a policy out and scores it, relabels
with its true reward, measures reward recovery and draws its own figures, and what it names: its
settings, metrics and labels.

A domain is a :class:`Domain` subclass with a :class:`~.settings.DomainSettings` dataclass, made
known to the protocol by :func:`~droid_rl.protocol.domains.register_domain`; nothing else in the
package branches on the domain.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from droid_rl.evaluation.validity import experiment3_validity
from droid_rl.protocol.domains.settings import DomainSettings
from droid_rl.protocol.experiments import REFERENCE_ROWS

if TYPE_CHECKING:  # the config holds the domains' settings: it imports this package, not back
    from droid_rl.protocol.config import ProtocolConfig
    from droid_rl.protocol.results import UnitOutput

__all__ = ["Capabilities", "Domain", "NotComputable", "Policy"]

#: ``(act, log_probs)`` of a policy in a domain's own calling convention (see each domain)
Policy = tuple[Callable, Callable]


@dataclass(frozen=True)
class NotComputable:
    """One result a domain cannot give, and why (report.md and results.json name it).

    Attributes:
        what: the result, in the report's words ("reward recovery", "Experiment 3").
        reason: why not, in a sentence ("the data has no true reward").
    """

    what: str
    reason: str


@dataclass(frozen=True)
class Capabilities:
    """What a domain can compute (docs/domains.md#what-a-domain-can-compute). A built-in domain has
    everything; a domain made from a user's data may lack a true reward (no reward recovery), an
    environment or rewards (no Experiment 3) or the demonstrators' own policies (no ceiling row).

    Attributes:
        experiment3: Experiment 3 (downstream CQL on each learned reward, with its validity check
            on the true reward and its negation) runs.
        reward_recovery: the learned rewards are correlated with a true reward.
        references: the reference rows it scores (a subset of
            :data:`~droid_rl.protocol.experiments.REFERENCE_ROWS`).
        not_computable: every result left out, with its reason, for the report.
    """

    experiment3: bool = True
    reward_recovery: bool = True
    references: tuple[str, ...] = REFERENCE_ROWS
    not_computable: tuple[NotComputable, ...] = ()


class Domain(ABC):
    """One domain of the protocol. Subclasses set the class attributes and the methods below."""

    #: the domain's key (``--domains``, results.json's ``domain``, file names); the prefix of its
    #: settings' flags
    name: str
    #: the report's name of the domain
    label: str
    #: whether a sweep without ``--domains`` runs it
    default: bool = True
    #: its settings: a frozen :class:`~.settings.DomainSettings` dataclass
    settings_type: type[DomainSettings]
    #: the tested metrics, in the order of the report's tables
    metrics: tuple[str, ...]
    #: recorded besides the tested metrics (context, not tested)
    extra_metrics: tuple[str, ...] = ()
    #: metric -> whether higher is better, for every tested metric
    higher_is_better: Mapping[str, bool]
    #: metric -> the report's label, for every tested metric (a label shared with another domain
    #: must be the same)
    metric_labels: Mapping[str, str]
    #: the size of the action set
    n_actions: int
    #: the record field of a demonstration's id in the domain's metric rows ("episode", "sol")
    demonstration_key: str
    #: who demonstrated it ("demonstrator", "planner"); also the word the report uses
    demonstrator_key: str
    #: what the heterogeneity test's features are, in the report's words
    feature_description: str
    #: which demonstrations the heterogeneity test pools, in the report's words
    heterogeneity_scope: str = "every demonstration of every seed"
    #: Experiment 3's absolute validity criterion: the keyword of
    #: :func:`droid_rl.evaluation.validity.experiment3_validity` and the metric (of the true
    #: reward's CQL rows) that feeds it
    validity_criterion: tuple[str, str]
    #: the metric of the return that Experiment 3's validity check compares (the true reward's
    #: CQL policy's against the negated reward's)
    return_metric: str = "true_return"
    #: the report's words for Experiment 3's reference reward, for the return the validity check
    #: compares, and for the check's absolute half (a clause after "and")
    reference_reward_name: str = "true reward"
    return_name: str = "true return"
    validity_goal: str = "meets the absolute criterion of the table's Criterion column"
    #: the Criterion column's words for that criterion; ``None``: the check's own, which name a
    #: known true return or the goal
    validity_criterion_words: str | None = None
    #: whether Experiment 3's CQL runs take vector observations, so that a unit's runs can train
    #: stacked (:func:`droid_rl.downstream.train_cql_stacked`); per-action features cannot
    cql_stackable: bool = False
    #: the shaping-invariant reward recovery's metrics (:meth:`shaping_recovery`,
    #: :mod:`droid_rl.protocol.reward_recovery`) in the order of the report's table; none: the
    #: domain has no such recovery (its units run no recovery jobs)
    shaping_metrics: tuple[str, ...] = ()
    #: metric -> whether higher is better, for every shaping metric
    shaping_higher_is_better: Mapping[str, bool] = {}
    #: metric -> the report's label, for every shaping metric
    shaping_labels: Mapping[str, str] = {}
    #: what one block of the shaping metrics' tests is, in the report's words
    shaping_block: str = "demonstrator"

    def settings(self, config: ProtocolConfig) -> DomainSettings:
        """This domain's settings in ``config``."""
        return config.settings(self.name)

    def runs_ablations(self, config: ProtocolConfig) -> bool:
        """Whether experiments 1-2 run Ablations 1-6 besides the paper methods."""
        return False

    def capabilities(self, config: ProtocolConfig) -> Capabilities:
        """What this domain computes under ``config`` (default: everything)."""
        return Capabilities()

    def chosen_methods(self, config: ProtocolConfig) -> tuple[str, ...] | None:
        """The methods its units train, in order, where the domain names them (a user's
        ``--methods``); ``None``: the protocol's own (the paper's methods, the ablations where
        :meth:`runs_ablations`, the anchors with ``anchors``)."""
        return None

    @abstractmethod
    def n_demonstrators(self, config: ProtocolConfig) -> int: ...

    def training_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        """(iterations, batch size) of every method: the settings' ``iterations`` and
        ``batch_size`` (override where a domain names them otherwise)."""
        s = self.settings(config)
        return s.iterations, s.batch_size

    def cql_sizes(self, config: ProtocolConfig) -> tuple[int, int]:
        """(iterations, batch size) of experiment 3's downstream CQL: the settings'
        ``cql_iterations`` and the methods' ``batch_size`` (Mars has a batch size of its own)."""
        s = self.settings(config)
        return s.cql_iterations, s.batch_size

    def cql_support(self, config: ProtocolConfig) -> str:
        """How experiment 3's C51 support is chosen (:data:`droid_rl.downstream.SUPPORTS`):
        ``"reward_bound"``, every return the rewards allow; a domain whose rewards are a few
        large values among small ones says ``"data_returns"`` (Lunar Lander's setting)."""
        return "reward_bound"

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

    def negated_true_reward(self, i: int) -> Callable:
        """Experiment 3's control: the negation of :meth:`true_reward` (``i``'s), in the same
        form."""
        true = self.true_reward(i)
        return lambda obs, who, feats: -true(obs, who, feats)

    @abstractmethod
    def reward_recovery(self, model, heldout, config: ProtocolConfig) -> dict:
        """Correlation of the learned and true rewards (``droid_rl.evaluation.<domain>``)."""

    def shaping_recovery(self, model, data: dict, *, seed: int, config: ProtocolConfig) -> list[dict]:
        """Every reward of ``model`` (the reward head's mean, ``"posterior"``, and the Q-implied
        reward, ``"q"``) scored against the true rewards by :attr:`shaping_metrics`, figures
        that potential shaping cannot move (docs/protocol.md "Reward recovery").

        Returns:
            One row per (source, block, metric): ``source``, ``demonstration`` (the block's id
            within the seed: what :attr:`shaping_block` names), ``demonstrator`` (whose reward),
            ``metric`` and ``value``.
        """
        raise NotImplementedError(f"{self.name}: no shaping-invariant reward recovery")

    def exp4_folds(self, seed: int, config: ProtocolConfig) -> list[tuple[int, ...]]:
        """Experiment 4's folds of one seed (docs/protocol.md "Experiment 4"): the demonstrators
        each fold holds out. Default: each demonstrator in turn, with 3 demonstrators or more (a
        fold must leave two to learn from); none with fewer."""
        n = self.n_demonstrators(config)
        return [(i,) for i in range(n)] if n >= 3 else []

    def heterogeneity(self, runs: list[UnitOutput], config: ProtocolConfig):
        """The pairwise PERMANOVA of the demonstrators (a
        :class:`~droid_rl.stats.PairwisePermanova`) over the heterogeneity features of every unit
        of ``runs`` (the domain's seeds; each seed's demonstrations are its own)."""
        import numpy as np

        from droid_rl.stats import permanova_pairwise

        x = np.concatenate([run.features[0] for run in runs])
        groups = np.concatenate([run.features[1] for run in runs])
        return permanova_pairwise(x, groups, permutations=config.permutations, seed=config.seeds[0])

    def report_lines(self, stats, config: ProtocolConfig) -> list[str]:
        """Lines of the domain's own at the end of its report section (``stats``: its
        :class:`~droid_rl.protocol.results.DomainAnalysis`)."""
        return []

    def kept_paths(self, rows: list[dict]) -> dict[int, list]:
        """From a method's experiment-2 rows, what the unit keeps for the domain's figures."""
        return {}

    def figure_summary(self, data: dict, paths: dict[str, dict]) -> dict | None:
        """Plain data a unit keeps for :meth:`unit_figures` (``paths``: method -> its
        :meth:`kept_paths`), or ``None``."""
        return None

    def unit_figures(
        self, unit: UnitOutput, seed: int, folder: Path, config: ProtocolConfig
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
        check = experiment3_validity(
            [true_rows[k] for k in ids],
            [negated_rows[k] for k in ids],
            **{keyword: [criterion[k] for k in ids]},
        )
        if self.validity_criterion_words is not None:
            check["criterion"] = self.validity_criterion_words
        return check
