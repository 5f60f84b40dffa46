"""Offline heterogeneous demonstrations: validation, conversion (Minari, TorchRL), a user's data set
from any of its sources, splitting, replay buffers, storage, relabelling."""

from droid_rl.data.buffer import BalancedSampler, make_replay_buffer
from droid_rl.data.demonstrations import make_demonstrations
from droid_rl.data.env_check import check_env
from droid_rl.data.io import load_demonstrations, save_demonstrations
from droid_rl.data.minari_datasets import from_minari, to_minari
from droid_rl.data.relabel import (
    LearnedRewardTransform,
    RewardRelabel,
    TransitionRewardRelabel,
    learned_reward_fn,
    relabel_rewards,
    scale_rewards,
)
from droid_rl.data.sources import (
    DemonstrationSet,
    DemonstrationSplit,
    load_demonstration_set,
    split_demonstration_set,
)
from droid_rl.data.split import split_by_episode
from droid_rl.data.tensordicts import from_tensordict

__all__ = [
    "BalancedSampler",
    "DemonstrationSet",
    "DemonstrationSplit",
    "LearnedRewardTransform",
    "RewardRelabel",
    "TransitionRewardRelabel",
    "check_env",
    "from_minari",
    "from_tensordict",
    "learned_reward_fn",
    "load_demonstration_set",
    "load_demonstrations",
    "make_demonstrations",
    "make_replay_buffer",
    "relabel_rewards",
    "save_demonstrations",
    "scale_rewards",
    "split_by_episode",
    "split_demonstration_set",
    "to_minari",
]
