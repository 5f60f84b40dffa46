"""Evaluation: trained models seen from outside, rollouts paired with demonstrations, metrics."""

from droid_rl.evaluation.env_rollouts import (
    DemonstratorScore,
    EpisodeScore,
    RolloutScores,
    rollout_episode,
    score_rollouts,
)
from droid_rl.evaluation.model import LearnedModel
from droid_rl.evaluation.rollout import Rollout, rollout_lockstep

__all__ = [
    "DemonstratorScore",
    "EpisodeScore",
    "LearnedModel",
    "Rollout",
    "RolloutScores",
    "rollout_episode",
    "rollout_lockstep",
    "score_rollouts",
]
