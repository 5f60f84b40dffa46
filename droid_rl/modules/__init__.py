"""Networks of droid-rl: batched ensembles and per-action reward / Q heads."""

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
    "EnsembleLinear",
    "EnsembleMLP",
    "PerActionNet",
    "QHead",
    "RewardHead",
    "reward_module",
    "value_module",
]
