"""Offline heterogeneous demonstrations: validation, splitting, replay buffers, storage, relabelling."""

from droid_rl.data.buffer import BalancedSampler, make_replay_buffer
from droid_rl.data.demonstrations import make_demonstrations
from droid_rl.data.io import load_demonstrations, save_demonstrations
from droid_rl.data.relabel import RewardRelabel, learned_reward_fn, relabel_rewards, scale_rewards
from droid_rl.data.split import split_by_episode

__all__ = [
    "BalancedSampler",
    "RewardRelabel",
    "learned_reward_fn",
    "relabel_rewards",
    "scale_rewards",
    "load_demonstrations",
    "make_demonstrations",
    "make_replay_buffer",
    "save_demonstrations",
    "split_by_episode",
]
