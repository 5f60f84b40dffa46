"""TorchRL loss modules of droid-rl."""

from droid_rl.objectives.avril import AVRILLoss, gaussian_kl_to_standard_normal
from droid_rl.objectives.cql import DistributionalCQLLoss, categorical_projection
from droid_rl.objectives.droid import DROIDLoss
from droid_rl.objectives.target import ForeachSoftUpdate

__all__ = [
    "AVRILLoss",
    "DROIDLoss",
    "DistributionalCQLLoss",
    "ForeachSoftUpdate",
    "categorical_projection",
    "gaussian_kl_to_standard_normal",
]
