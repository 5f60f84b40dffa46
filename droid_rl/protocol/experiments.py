"""The protocol's names (docs/protocol.md): domains, experiments, methods' labels, metrics and their
direction. Every other module of :mod:`droid_rl.protocol` reads these; this one imports nothing of
the package, so that the package has no import cycle.
"""

from __future__ import annotations

from droid_rl.evaluation import cartpole as cartpole_eval
from droid_rl.evaluation import mars as mars_eval
from droid_rl.methods import ABLATIONS

__all__ = [
    "BACKENDS",
    "CEILING",
    "DOMAINS",
    "DOMAIN_LABEL",
    "EXP1",
    "EXP2",
    "EXP3",
    "EXPERIMENTS",
    "EXTRA",
    "FLOOR",
    "HIGHER_IS_BETTER",
    "LABEL",
    "LOGGERS",
    "METRICS",
    "METRIC_LABEL",
    "NEGATED_REWARD",
    "REFERENCE",
    "REFERENCE_ROWS",
    "TRUE_REWARD",
]

DOMAINS = ("cartpole", "mars")
DOMAIN_LABEL = {"cartpole": "CartPole", "mars": "Mars Path Planning"}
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
    CEILING: "ceiling (demonstrators)",
    FLOOR: "floor (uniform random)",
    **{a: f"Ablation {a.split('_')[1]}" for a in ABLATIONS},
    # the anchors beyond the paper (droid_rl.protocol.anchors)
    "bc": "BC",
    "bc_pooled": "BC Pooled",
    "iq_learn": "IQ-Learn",
}
# the tested metrics per domain, in the order of supplement Tables 2 and 3 (true return: beyond the
# paper)
METRICS = {
    "cartpole": ("kl", "frechet", "hausdorff", "log_likelihood", "true_return"),
    "mars": ("hausdorff", "midpoint_distance", "final_distance", "log_likelihood", "true_return"),
}
HIGHER_IS_BETTER = {"cartpole": cartpole_eval.HIGHER_IS_BETTER, "mars": mars_eval.HIGHER_IS_BETTER}
METRIC_LABEL = {
    "kl": "KL Divergence",
    "frechet": "Fréchet Distance",
    "hausdorff": "Undirected Hausdorff",
    "log_likelihood": "Log Likelihood",
    "true_return": "True Return",
    "midpoint_distance": "Distance from Waypoint",
    "final_distance": "Final Distance",
}
# recorded besides the tested metrics (context, not tested)
EXTRA = {"cartpole": ("expert_true_return", "length"), "mars": ("expert_true_return",)}
BACKENDS = ("local", "ray")
LOGGERS = ("none", "csv", "wandb")
