"""Train / held-out splitting by episode, stratified by demonstrator (supplement Table 1)."""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase

from droid_rl.errors import DemonstrationError

__all__ = ["split_by_episode"]


def split_by_episode(
    demos: TensorDictBase,
    *,
    train_fraction: float = 0.8,
    min_heldout: int = 1,
    seed: int = 0,
) -> tuple[TensorDictBase, TensorDictBase]:
    """Split whole episodes into a training and a held-out set.

    Per demonstrator, ``max(min_heldout, round((1 - train_fraction) * n_episodes))`` of its episodes
    (chosen with a seeded permutation) are held out, and at least one is kept for training, so every
    demonstrator appears on both sides.

    Args:
        demos: validated demonstrations (see :func:`droid_rl.data.make_demonstrations`), batch ``[T]``.
        train_fraction: share of each demonstrator's episodes used for training, in ``(0, 1)``.
        min_heldout: least number of held-out episodes per demonstrator.
        seed: seed of the permutation; the same seed gives the same split.

    Returns:
        ``(train, heldout)`` TensorDicts, each in the original storage order.
    """
    if not 0.0 < float(train_fraction) < 1.0:
        raise DemonstrationError(f"train_fraction: expected a number in (0, 1), got {train_fraction!r}")
    if int(min_heldout) < 0:
        raise DemonstrationError(f"min_heldout: expected an integer >= 0, got {min_heldout!r}")
    episode = demos.get("episode").numpy()
    demo = demos.get("demonstrator").numpy()
    rng = np.random.default_rng(seed)
    heldout_eps: list[np.ndarray] = []
    for d in np.unique(demo):
        eps = np.unique(episode[demo == d])
        n_held = max(int(min_heldout), math.floor((1 - train_fraction) * len(eps) + 0.5))
        if n_held >= len(eps):
            raise DemonstrationError(
                f"demonstrator: demonstrator {int(d)} has {len(eps)} episode(s); need more than "
                f"{n_held} to hold {n_held} out and keep one for training"
            )
        heldout_eps.append(rng.permutation(eps)[:n_held])
    held = np.isin(episode, np.concatenate(heldout_eps))
    mask = torch.from_numpy(held)
    return demos[~mask], demos[mask]
