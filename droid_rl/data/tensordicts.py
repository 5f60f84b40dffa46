"""Demonstrations from TorchRL tensordicts (rollouts, replay-buffer contents): docs/own_data.md.

The next action of each episode's last transition follows ``last_action``
(:data:`~droid_rl.data.convert.LAST_ACTION_RULES`, :mod:`droid_rl.data.convert`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from droid_rl.data.convert import check_last_action, concat_episodes, episode_arrays
from droid_rl.data.demonstrations import make_demonstrations
from droid_rl.errors import DemonstrationError

__all__ = ["from_tensordict"]


def _td_get(td: TensorDictBase, key, required: bool = True):
    value = td.get(key, None)
    if value is None and required:
        name = key if isinstance(key, str) else "/".join(key)
        raise DemonstrationError(f"{name}: missing from the tensordict; expected TorchRL's transition "
                                 "layout (observation, action, ('next', 'observation'), "
                                 "('next', 'done'), ('next', 'terminated'))")
    return value


def _flag(td: TensorDictBase, key) -> torch.Tensor | None:
    value = _td_get(td, key, required=False)
    if value is None:
        return None
    value = value.reshape(*td.batch_size)  # [*, T, 1] -> [*, T]
    if value.dtype != torch.bool:
        if value.is_floating_point() or not bool(((value == 0) | (value == 1)).all()):
            raise DemonstrationError(f"{'/'.join(key)}: expected a boolean flag, got {value.dtype}")
        value = value.bool()
    return value


def _actions(action: torch.Tensor, batch: torch.Size, n_actions: int | None) -> tuple[torch.Tensor, int | None]:
    """Indices ``[*batch]`` from categorical or one-hot actions (TorchRL's two discrete encodings)."""
    if action.is_floating_point() and action.shape == batch:
        raise DemonstrationError(f"action: expected discrete actions (integers or one-hot), got {action.dtype}")
    if action.shape == batch or action.shape == (*batch, 1):
        if action.is_floating_point():
            raise DemonstrationError(f"action: expected integer actions, got {action.dtype}")
        return action.reshape(batch).long(), n_actions
    if action.shape[:-1] == batch:
        onehot = action.reshape(-1, action.shape[-1])
        if not bool(((onehot == 0) | (onehot == 1)).all()) or not bool((onehot.sum(-1) == 1).all()):
            raise DemonstrationError(
                f"action: shape {list(action.shape)} is neither one index nor one one-hot vector per "
                "transition; expected discrete actions (continuous actions are not supported)")
        if n_actions is not None and action.shape[-1] != n_actions:
            raise DemonstrationError(
                f"action: one-hot actions of width {action.shape[-1]}, but n_actions={n_actions}")
        return action.argmax(-1), int(action.shape[-1])
    raise DemonstrationError(f"action: expected shape {list(batch)} or {[*batch, 'n_actions']} (one-hot), "
                             f"got {list(action.shape)}")


def _segments(done: torch.Tensor, ids: list[torch.Tensor]) -> list[tuple[int, int, bool]]:
    """``(start, stop, ends)`` of each episode of one time-ordered row of ``T`` transitions: an episode
    ends where ``done`` is set, where a collector's trajectory id or an ``episode`` id (``ids``, each
    ``[T]``) changes, and at the end of the row (``ends`` False there: cut off by the collection,
    not ended by the env)."""
    cut = done.clone()
    for x in ids:
        cut[:-1] |= x[1:] != x[:-1]
    out, start = [], 0
    for i in torch.nonzero(cut).flatten().tolist():
        out.append((start, i + 1, bool(done[i])))
        start = i + 1
    if start < len(done):
        out.append((start, len(done), False))
    return out


def from_tensordict(
    td: TensorDictBase | Sequence[TensorDictBase],
    demonstrator: int | str | None = None,
    *,
    n_actions: int | None = None,
    last_action: str = "repeat",
    rewards: bool = False,
    first_episode: int = 0,
) -> TensorDict:
    """Demonstrations from TorchRL's transition layout (collectors, TorchRL's offline datasets).

    Reads ``observation [*, T, d]``, ``action`` (indices ``[*, T]`` or one-hot ``[*, T, A]``),
    ``("next", "observation")``, ``("next", "done")`` and ``("next", "terminated")`` (or
    ``("next", "truncated")``, from which terminated is ``done and not truncated``), and when present
    ``action_features`` / ``("next", "action_features") [*, T, A, F]``, ``("next", "reward")``
    (with ``rewards=True``), ``("collector", "traj_ids")`` and ``episode``. Other keys are not read.
    A batch ``[B, T]`` (a collector over ``B`` envs) is read row by row, each row in time order.
    Episodes end at ``done`` or where the trajectory / episode id changes; an episode still running
    at the end of a row was cut off by the collection and is kept as truncated.

    Args:
        td: one tensordict, or one per demonstrator (then ``demonstrator`` is left out and the
            ``k``-th tensordict is demonstrator ``k``).
        demonstrator: the id of every transition's demonstrator, or the key of a per-transition
            int64 demonstrator id in ``td`` (e.g. ``"demonstrator"``).
        n_actions: the size of the discrete action set; required for index actions, read from
            the width of one-hot actions.
        last_action: the next-action rule of an episode's last transition, ``"repeat"`` or
            ``"drop"`` (module docstring).
        rewards: keep ``("next", "reward")`` (a relabelling target; DROID does not use it).
        first_episode: id of the first episode (ids are consecutive): give later sets a higher
            one when concatenating several conversions.

    Returns:
        Validated demonstrations, batch ``[T']`` (see docs/schema.md).
    """
    check_last_action(last_action)
    if isinstance(td, TensorDictBase):
        tds, whos = [td], [demonstrator]
    elif isinstance(td, Sequence) and td and all(isinstance(x, TensorDictBase) for x in td):
        if demonstrator is not None:
            raise DemonstrationError("demonstrator: leave it out with one tensordict per demonstrator "
                                     "(the k-th tensordict is demonstrator k)")
        tds, whos = list(td), list(range(len(td)))
    else:
        raise DemonstrationError(f"td: expected a TensorDict or a non-empty list of them, got {type(td).__name__}")
    if isinstance(first_episode, bool) or not isinstance(first_episode, (int, np.integer)) or first_episode < 0:
        raise DemonstrationError(f"first_episode: expected an integer >= 0, got {first_episode!r}")
    parts, episode = [], int(first_episode)
    for k, (data, who) in enumerate(zip(tds, whos)):
        where = f"tensordict {k}" if len(tds) > 1 else "the tensordict"
        if data.batch_dims == 0 or data.batch_size.numel() == 0:
            raise DemonstrationError(f"td: {where} has batch size {list(data.batch_size)}; expected "
                                     "[T] or [B, T] transitions, T >= 1")
        if isinstance(who, str):
            ids = _td_get(data, who)
            if ids.is_floating_point():
                raise DemonstrationError(f"{who}: expected integer demonstrator ids, got {ids.dtype}")
            ids = ids.reshape(data.batch_size).long()
        elif isinstance(who, (int, np.integer)) and not isinstance(who, bool) and who >= 0:
            ids = torch.full(data.batch_size, int(who), dtype=torch.long)
        else:
            raise DemonstrationError(f"demonstrator: expected an id >= 0 or the key of per-transition ids, "
                                     f"got {who!r}")
        action, n_actions = _actions(_td_get(data, "action"), data.batch_size, n_actions)
        done = _flag(data, ("next", "done"))
        if done is None:
            _td_get(data, ("next", "done"))
        term = _flag(data, ("next", "terminated"))
        if term is None:
            trunc = _flag(data, ("next", "truncated"))
            if trunc is None:
                raise DemonstrationError("next/terminated: missing, and no next/truncated to derive it "
                                         "from; expected TorchRL's ('next', 'terminated') flag")
            term = done & ~trunc
        obs, nxt = _td_get(data, "observation"), _td_get(data, ("next", "observation"))
        feats = _td_get(data, "action_features", required=False)
        next_feats = _td_get(data, ("next", "action_features"), required=False)
        reward = _td_get(data, ("next", "reward"), required=False) if rewards else None
        if rewards and reward is None:
            raise DemonstrationError("next/reward: missing, but rewards=True")
        # rows of T time steps: [B, T] (a collector over B envs) or one row [T]
        t = data.shape[-1]

        def rows(x: torch.Tensor | None, _t: int = t, _dims: int = data.batch_dims) -> torch.Tensor | None:
            return None if x is None else x.reshape(-1, _t, *x.shape[_dims:])

        id_keys = [rows(data.get(k).reshape(data.batch_size)) for k in (("collector", "traj_ids"), "episode")
                   if data.get(k, None) is not None]
        if reward is not None:
            reward = reward.reshape(data.batch_size)
        cols = {"obs": rows(obs), "next_obs": rows(nxt), "action": rows(action), "term": rows(term),
                "who": rows(ids), "feats": rows(feats), "next_feats": rows(next_feats),
                "reward": rows(reward)}
        for r in range(cols["obs"].shape[0]):
            for start, stop, ends in _segments(rows(done)[r], [x[r] for x in id_keys]):
                seg = {k: None if v is None else v[r, start:stop].numpy() for k, v in cols.items()}
                if (seg["who"] != seg["who"][0]).any():
                    raise DemonstrationError(
                        f"{who}: the episode at steps {start}..{stop - 1} of {where} mixes demonstrators "
                        f"{sorted(set(seg['who'].tolist()))}; expected one demonstrator per episode")
                seg.update(terminated=ends and bool(seg.pop("term")[-1]), final_action=None,
                           demonstrator=int(seg.pop("who")[0]), episode=episode)
                parts.append(episode_arrays(seg, last_action, f"episode {episode} ({where}, steps "
                                                                f"{start}..{stop - 1})"))
                episode += 1
    if n_actions is None:
        raise DemonstrationError("n_actions: required for index actions (the size of the discrete action set)")
    return make_demonstrations(concat_episodes(parts), n_actions=n_actions)
