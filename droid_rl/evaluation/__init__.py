"""Evaluation: trained models seen from outside, rollouts paired with demonstrations, metrics."""

from droid_rl.evaluation.model import LearnedModel
from droid_rl.evaluation.rollout import Rollout, rollout_lockstep

__all__ = ["LearnedModel", "Rollout", "rollout_lockstep"]
