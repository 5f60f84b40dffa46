"""Networks of droid-rl: batched ensembles, per-action reward / Q heads, distributional Q nets."""

from droid_rl.modules.distributional import (
    DuelingDistributionalQNet,
    dueling_combine,
    make_cql_actor,
    make_support,
)
from droid_rl.modules.ensemble import EnsembleLinear, EnsembleMLP
from droid_rl.modules.heads import (
    LOG_STD_BOUND,
    PerActionNet,
    QHead,
    RewardHead,
    reward_module,
    value_module,
)

__all__ = [
    "LOG_STD_BOUND",
    "DuelingDistributionalQNet",
    "EnsembleLinear",
    "EnsembleMLP",
    "PerActionNet",
    "QHead",
    "RewardHead",
    "dueling_combine",
    "make_cql_actor",
    "make_support",
    "reward_module",
    "value_module",
]
