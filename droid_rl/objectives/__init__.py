"""TorchRL loss modules of droid-rl."""

from droid_rl.objectives.avril import AVRILLoss, gaussian_kl_to_standard_normal
from droid_rl.objectives.bc import BCLoss
from droid_rl.objectives.cql import DistributionalCQLLoss, categorical_projection
from droid_rl.objectives.droid import DROIDLoss
from droid_rl.objectives.iq_learn import IQLearnLoss, soft_value
from droid_rl.objectives.target import ForeachSoftUpdate

__all__ = [
    "AVRILLoss",
    "BCLoss",
    "DROIDLoss",
    "DistributionalCQLLoss",
    "ForeachSoftUpdate",
    "IQLearnLoss",
    "categorical_projection",
    "gaussian_kl_to_standard_normal",
    "soft_value",
]
