"""Are the demonstrators really different? Pairwise PERMANOVA of their state visitation, one row
per episode (docs/own_data.md#benchmark-your-data-the-data-layer).

PERMANOVA's permutations assume exchangeable observation units. The steps of one episode are not
(each state follows from the one before), so testing steps would count one episode's few hundred
correlated states as independent evidence and call two copies of the same operator different. An
episode is the unit: each starts from its own reset. Its state visitation is summarised by the
per-dimension mean (where the operator keeps the system) and standard deviation (how far it lets it
wander) of its observations, a fixed-length vector whatever the episode's length, on which
:func:`droid_rl.stats.permanova_pairwise` measures Euclidean distances after z-scoring every column.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from droid_rl.errors import DroidInputError
from droid_rl.stats.permanova import PairwisePermanova, permanova_pairwise

__all__ = ["EpisodeFeatures", "demonstrator_heterogeneity", "episode_features"]

#: Integer fields read as choices: an episode's feature is how often it took each one.
_CHOICE_KEYS = (("action",), ("next", "action"))


@dataclass(frozen=True, eq=False)
class EpisodeFeatures:
    """One feature vector per episode.

    Attributes:
        values: float64 ``[E, F]``, episodes in storage order.
        demonstrators: the demonstrator id of each episode, int64 ``[E]``.
        episodes: the episode ids, int64 ``[E]``.
        columns: the ``F`` column names (``"mean observation[2]"``, ``"share action=1"``).
    """

    values: np.ndarray
    demonstrators: np.ndarray
    episodes: np.ndarray
    columns: tuple[str, ...]


def _key(key) -> tuple[str, ...]:
    if isinstance(key, str):
        return tuple(key.split("/"))
    if isinstance(key, tuple) and key and all(isinstance(k, str) for k in key):
        return key
    raise DroidInputError(
        f"keys: expected field names like 'observation' or 'next/reward', got {key!r}"
    )


def episode_features(demos: TensorDictBase, keys: Sequence = ("observation",)) -> EpisodeFeatures:
    """Per-episode summaries of per-transition fields: the samples of
    :func:`demonstrator_heterogeneity`.

    A float field ``[T]`` or ``[T, ...]`` gives the mean and the (population) standard deviation of
    each of its columns over the episode's transitions; ``action`` and ``("next", "action")`` give
    the share of the episode's steps that took each action.

    Args:
        demos: validated demonstrations, batch ``[T]`` (docs/schema.md).
        keys: the fields to summarise (``"observation"``, ``"next/reward"``, ``"action"``, ...).

    Returns:
        :class:`EpisodeFeatures`.
    """
    if not isinstance(demos, TensorDictBase) or demos.batch_dims != 1:
        raise DroidInputError("demos: expected validated demonstrations, a TensorDict of batch [T]")
    if isinstance(keys, str) or not isinstance(keys, Sequence) or not keys:
        raise DroidInputError(f"keys: expected a non-empty list of field names, got {keys!r}")
    episode = demos["episode"]
    ids, inverse = torch.unique(episode, return_inverse=True)
    # storage order of first appearance, as everywhere else in droid-rl
    first = torch.full((len(ids),), len(episode), dtype=torch.long).scatter_reduce(
        0, inverse, torch.arange(len(episode)), reduce="amin"
    )
    order = torch.argsort(first)
    counts = torch.bincount(inverse, minlength=len(ids)).double().unsqueeze(1)
    blocks, columns = [], []
    present = set(demos.keys(include_nested=True, leaves_only=True))
    for raw in keys:
        key = _key(raw)
        name = "/".join(key)
        lookup = key[0] if len(key) == 1 else key
        if lookup not in present:
            fields = sorted("/".join((k,) if isinstance(k, str) else k) for k in present)
            raise DroidInputError(
                f"keys: no field {name!r} in the demonstrations (fields: {fields})"
            )
        x = demos.get(lookup)
        if key in _CHOICE_KEYS:
            x = torch.nn.functional.one_hot(x.long(), int(x.max()) + 1).double()
            share = torch.zeros(len(ids), x.shape[1], dtype=torch.float64).index_add_(0, inverse, x)
            blocks.append(share / counts)
            columns += [f"share {name}={a}" for a in range(x.shape[1])]
            continue
        if not x.is_floating_point():
            raise DroidInputError(f"keys: {name!r} is {x.dtype}; expected a float field, or action")
        x = x.double().reshape(len(episode), -1)
        total = torch.zeros(len(ids), x.shape[1], dtype=torch.float64).index_add_(0, inverse, x)
        mean = total / counts
        sq = torch.zeros_like(total).index_add_(0, inverse, (x - mean[inverse]) ** 2)
        blocks.append(mean)
        blocks.append((sq / counts).sqrt())
        columns += [f"mean {name}[{j}]" for j in range(x.shape[1])]
        columns += [f"std {name}[{j}]" for j in range(x.shape[1])]
    values = torch.cat(blocks, dim=1)[order]
    who = torch.zeros(len(ids), dtype=torch.long).scatter_(0, inverse, demos["demonstrator"])[order]
    return EpisodeFeatures(
        values=values.numpy(),
        demonstrators=who.numpy(),
        episodes=ids[order].numpy(),
        columns=tuple(columns),
    )


def demonstrator_heterogeneity(
    demos: TensorDictBase,
    *,
    names: Sequence[str] | None = None,
    keys: Sequence = ("observation",),
    permutations: int = 999,
    seed: int = 0,
    alpha: float = 0.05,
) -> PairwisePermanova:
    """Pairwise PERMANOVA of the demonstrators on their episodes' state visitation, Holm-corrected.

    Every episode is one sample (:func:`episode_features` of ``keys``), its demonstrator its group;
    :func:`droid_rl.stats.permanova_pairwise` then tests every pair of demonstrators.

    Args:
        demos: validated demonstrations, batch ``[T]``; every demonstrator with >= 2 episodes.
        names: the demonstrator names in id order (the result's labels); ids as strings without.
        keys: the fields summarised per episode (default: the observations).
        permutations, seed, alpha: as for :func:`~droid_rl.stats.permanova_pairwise`.

    Returns:
        :class:`~droid_rl.stats.PairwisePermanova` labelled by demonstrator name.
    """
    feats = episode_features(demos, keys)
    n_demo = int(feats.demonstrators.max()) + 1
    if names is None:
        names = [str(i) for i in range(n_demo)]
    names = [str(n) for n in names]
    if len(names) != n_demo or len(set(names)) != n_demo:
        raise DroidInputError(f"names: expected {n_demo} distinct demonstrator names, got {names}")
    groups = np.asarray(names, dtype=object)[feats.demonstrators]
    return permanova_pairwise(
        feats.values, groups, permutations=permutations, seed=seed, alpha=alpha
    )
