"""The protocol's names (docs/protocol.md): experiments, methods' labels, the reference rows and the
metrics' labels. Every other module of :mod:`droid_rl.protocol` reads these; this one imports
nothing of the package, so that the package has no import cycle. Each domain's own tables (its
metrics, their direction, its label) live in its plugin (:mod:`droid_rl.protocol.domains`).
"""

from __future__ import annotations

from droid_rl.methods import ABLATIONS

__all__ = [
    "BACKENDS",
    "CEILING",
    "DROID_Q",
    "EXP1",
    "EXP2",
    "EXP3",
    "EXPERIMENTS",
    "FLOOR",
    "LABEL",
    "LOGGERS",
    "METRIC_LABEL",
    "NEGATED_REWARD",
    "REFERENCE",
    "REFERENCE_ROWS",
    "TRUE_REWARD",
]

# experiment key -> the paper's name; experiments 1 and 2 score the imitation policies, 3 the CQL
# ones
EXPERIMENTS = {
    "diverse_demonstration_modelling": "Diverse Demonstration Modelling",
    "policy_transferability": "Policy Transferability",
    "reward_generalisability": "Reward Generalisability",
}
EXP1, EXP2, EXP3 = EXPERIMENTS
REFERENCE = "droid"  # the method every statistical test compares the others with
TRUE_REWARD = "true_reward"  # experiment 3's reference row: CQL on the ground-truth reward
# experiment 3's validity check: CQL on the negated ground-truth reward, same data and settings
NEGATED_REWARD = "negated_true_reward"
# experiment 3's row beyond the paper (droid_rl.protocol.q_reward_row): CQL on DROID's Q-implied
# reward r_Q (docs/method.md, "The Q-implied reward") instead of its reward head's mean
DROID_Q = "droid_q"
# the reference rows of every experiment's table (not entrants of any test): the demonstrators'
# own soft-optimal policies and a uniform-random policy (droid_rl.evaluation.reference)
CEILING, FLOOR = "ceiling", "floor"
REFERENCE_ROWS = (CEILING, FLOOR)
LABEL = {
    "avril_batch": "AVRIL Batch",
    "avril_single": "AVRIL Single",
    "msrd": "MSRD",
    "droid": "DROID",
    TRUE_REWARD: "true reward",
    NEGATED_REWARD: "negated true reward",
    DROID_Q: "DROID (Q-implied reward)",
    CEILING: "ceiling (demonstrators)",
    FLOOR: "floor (uniform random)",
    **{a: f"Ablation {a.split('_')[1]}" for a in ABLATIONS},
    # the anchors beyond the paper (droid_rl.protocol.anchors)
    "bc": "BC",
    "bc_pooled": "BC Pooled",
    "iq_learn": "IQ-Learn",
}
#: metric -> the report's label: every registered domain's metrics
#: (:func:`droid_rl.protocol.domains.register_domain` adds them)
METRIC_LABEL: dict[str, str] = {}
BACKENDS = ("local", "ray")
LOGGERS = ("none", "csv", "wandb")
