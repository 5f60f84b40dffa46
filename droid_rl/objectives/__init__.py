"""TorchRL loss modules of droid-rl."""

from droid_rl.objectives.avril import AVRILLoss, gaussian_kl_to_standard_normal
from droid_rl.objectives.droid import DROIDLoss

__all__ = ["AVRILLoss", "DROIDLoss", "gaussian_kl_to_standard_normal"]
