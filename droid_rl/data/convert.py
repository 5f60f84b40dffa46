"""Demonstrations from Minari datasets and TorchRL tensordicts, and back to Minari (docs/own_data.md).

Every converter ends in :func:`droid_rl.data.make_demonstrations`, so what comes out follows
``docs/schema.md`` and has been checked like any other demonstration set. What the converters add:

- ``("next", "action")``, the demonstrator's action at ``s'``, by shifting the actions within each
  episode. The last transition of an episode has no logged action at its final state; the
  ``last_action`` rule fills it:

  - ``"repeat"`` (default): the episode's last action again, ``a'_{T-1} = a_{T-1}``;
  - ``"drop"``: drop the episode's last transition instead; the transition before it becomes the
    last one, with its known next action, and is truncated (done, not terminated), because its
    next state was not terminal.

  Where the action at the final state was recorded (:func:`to_minari` keeps it in the episode
  metadata field ``droid_rl_final_action``), it is used and the rule is not needed.
- ``("next", "terminated")`` / ``("next", "done")`` from Minari's terminations and truncations (or
  TorchRL's ``terminated`` / ``done``): ``terminated`` where the final state is terminal, ``done``
  at every episode's last transition (terminated or truncated).
- ``demonstrator``, ``episode`` and ``step``.

Minari is an optional dependency (``pip install "droid-rl[minari]"``); it is imported only when a
Minari function is called. Datasets are read from the local Minari folder only (``minari``'s
``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``): nothing is downloaded.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from droid_rl.data.demonstrations import make_demonstrations
from droid_rl.errors import DemonstrationError

__all__ = ["LAST_ACTION_RULES", "from_minari", "from_tensordict", "to_minari"]

#: The rules for the next action of an episode's last transition (see the module docstring).
LAST_ACTION_RULES = ("repeat", "drop")
#: Episode metadata fields :func:`to_minari` writes besides the demonstrator (flat keys: HDF5
#: attributes hold no nested dicts).
_FINAL_ACTION, _EPISODE, _SOL = "droid_rl_final_action", "droid_rl_episode", "droid_rl_sol"


# ---- episodes -> schema arrays ----------------------------------------------------------------

def _check_rule(last_action: str) -> None:
    if last_action not in LAST_ACTION_RULES:
        raise DemonstrationError(
            f"last_action: expected one of {list(LAST_ACTION_RULES)}, got {last_action!r}")


def _episode_arrays(ep: dict, last_action: str, where: str) -> dict[str, np.ndarray]:
    """Schema arrays of one episode.

    ``ep`` holds ``obs`` / ``next_obs`` ``[T, d]``, ``action [T]``, ``terminated`` (bool: the final
    state is terminal), ``final_action`` (int or None), ``demonstrator``, ``episode`` and
    optionally ``feats`` / ``next_feats [T, A, F]``, ``reward [T]``, ``sol``. ``where`` names the
    episode in error messages.
    """
    action = np.asarray(ep["action"]).reshape(-1)
    t = len(action)
    if t == 0:
        raise DemonstrationError(f"episode: {where} has 0 transitions; expected at least 1")
    terminated = bool(ep["terminated"])
    final = ep.get("final_action")
    optional = {k: ep[k] for k in ("feats", "next_feats", "reward") if ep.get(k) is not None}
    obs, next_obs = np.asarray(ep["obs"]), np.asarray(ep["next_obs"])
    if final is None and last_action == "drop":
        if t < 2:
            raise DemonstrationError(
                f"episode: {where} has 1 transition; last_action='drop' needs at least 2 "
                "(use last_action='repeat')")
        t -= 1
        action_next = action[1:]
        obs, next_obs, action = obs[:t], next_obs[:t], action[:t]
        optional = {k: np.asarray(v)[:t] for k, v in optional.items()}
        terminated = False  # the new final state is the old last state, which was not terminal
    else:
        last = int(action[-1]) if final is None else int(final)
        action_next = np.concatenate([action[1:], [last]])
    done = np.zeros(t, bool)
    done[-1] = True
    out = {
        "observation": obs,
        "action": action,
        "next/observation": next_obs,
        "next/action": action_next,
        "next/terminated": done & terminated,
        "next/done": done,
        "demonstrator": np.full(t, int(ep["demonstrator"]), np.int64),
        "episode": np.full(t, int(ep["episode"]), np.int64),
        "step": np.arange(t, dtype=np.int64),
    }
    if "feats" in optional:
        out["action_features"] = optional["feats"]
        out["next/action_features"] = optional["next_feats"]
    if "reward" in optional:
        out["next/reward"] = np.asarray(optional["reward"], np.float32).reshape(-1)
    if ep.get("sol") is not None:
        out["sol"] = np.full(t, int(ep["sol"]), np.int64)
    return out


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = parts[0].keys()
    for p in parts:  # e.g. one dataset with rewards, another without
        if p.keys() != keys:
            differ = sorted(set(p) ^ set(keys))
            raise DemonstrationError(f"demonstrations: fields {differ} are present in some episodes only")
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def _demonstrator_ids(names: list, demonstrators: Sequence | None) -> tuple[list[int], list]:
    """Map each episode's demonstrator name to an id: its index in ``demonstrators`` (given) or in
    the sorted distinct names. Returns ``(ids, names in id order)``."""
    if demonstrators is None:
        distinct = set(names)
        try:
            order = sorted(distinct)
        except TypeError:  # mixed kinds (3 and "ann"): sort by text
            order = sorted(distinct, key=str)
    else:
        order = list(demonstrators)
        if len(set(order)) != len(order):
            raise DemonstrationError(f"demonstrators: expected distinct names, got {order!r}")
        unknown = sorted({str(n) for n in names if n not in order})
        if unknown:
            raise DemonstrationError(
                f"demonstrator: episodes name demonstrators {unknown} that are not in "
                f"demonstrators={order!r}")
        absent = [n for n in order if n not in set(names)]
        if absent:
            # a held-out split without one of the training demonstrators, most often
            raise DemonstrationError(
                f"demonstrator: {absent!r} of demonstrators={order!r} have no episodes here; every "
                "demonstrator needs episodes in every split")
    index = {n: i for i, n in enumerate(order)}
    return [index[n] for n in names], order


# ---- TorchRL ---------------------------------------------------------------------------------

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
    _check_rule(last_action)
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
                parts.append(_episode_arrays(seg, last_action, f"episode {episode} ({where}, steps "
                                                                f"{start}..{stop - 1})"))
                episode += 1
    if n_actions is None:
        raise DemonstrationError("n_actions: required for index actions (the size of the discrete action set)")
    return make_demonstrations(_concat(parts), n_actions=n_actions)


# ---- Minari ----------------------------------------------------------------------------------

def _minari():
    try:
        import minari
    except ImportError as err:  # an optional extra
        raise ImportError('Minari is not installed: pip install "droid-rl[minari]"') from err
    return minari


def _space_summary(space) -> str:
    return type(space).__name__ + (f"{tuple(space.shape)}" if getattr(space, "shape", None) is not None else "")


def _observation_layout(space, name: str) -> tuple[int, tuple[int, int] | None]:
    """``(obs_dim, (n_actions, F) or None)`` of a Minari observation space droid-rl can read: a 1-D
    ``Box``, or a ``Dict`` with a 1-D ``Box`` ``"observation"`` and optionally an ``[A, F]`` ``Box``
    ``"action_features"``."""
    from gymnasium import spaces

    expected = ("expected a 1-D Box, or a Dict of a 1-D Box 'observation' and optionally an "
                "[n_actions, F] Box 'action_features'")
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return int(space.shape[0]), None
    if isinstance(space, spaces.Dict):
        keys = set(space.spaces)
        obs, feats = space.spaces.get("observation"), space.spaces.get("action_features")
        if keys <= {"observation", "action_features"} and isinstance(obs, spaces.Box) and len(obs.shape) == 1:
            if feats is None:
                return int(obs.shape[0]), None
            if isinstance(feats, spaces.Box) and len(feats.shape) == 2:
                return int(obs.shape[0]), (int(feats.shape[0]), int(feats.shape[1]))
        raise DemonstrationError(f"observation_space: {name} has a Dict of {sorted(keys)}; {expected}")
    raise DemonstrationError(f"observation_space: {name} has {_space_summary(space)}; {expected}")


def _field(meta: Mapping, field: str):
    """An episode metadata field: a flat key, or a ``/`` path into nested dicts (``options/x``)."""
    if field in meta:
        return True, meta[field]
    node: Any = meta
    for part in field.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _plain(value):
    """numpy scalars / bytes from HDF5 attributes -> int or str (demonstrator names)."""
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise TypeError(type(value).__name__)
    return value


def from_minari(
    datasets,
    *,
    demonstrator_field: str | None = None,
    demonstrators: Sequence | None = None,
    last_action: str = "repeat",
    rewards: bool = False,
) -> tuple[TensorDict, dict]:
    """Demonstrations from local Minari datasets.

    Either one dataset per demonstrator (``demonstrator_field=None``: the ``k``-th dataset is
    demonstrator ``k``), or datasets whose episodes name their demonstrator in an episode metadata
    field: ``demonstrator_field="options/operator"`` reads the ``operator`` reset option that
    ``minari.DataCollector`` stores for each episode; a field written with
    ``dataset.storage.update_episode_metadata`` works too. The names (ints or strings) become ids
    ``0..N-1`` in sorted order, or in the order of ``demonstrators``.

    Observations are a 1-D ``Box`` (``observation``) or a ``Dict`` of ``"observation"`` and
    optionally ``"action_features"`` (``[n_actions, F]`` per step). Actions must be ``Discrete``
    (``Discrete(n, start=s)`` actions are shifted to ``0..n-1``). Every dataset must have the same
    spaces. ``("next", "action")``, ``terminated`` and ``done`` follow the module docstring.

    Args:
        datasets: a local dataset id, a loaded ``minari.MinariDataset``, or a list of them.
        demonstrator_field: the episode metadata field naming the demonstrator (see above).
        demonstrators: the names in id order; give the training split's ``info["demonstrators"]``
            when reading a held-out split, so that ids agree.
        last_action: ``"repeat"`` or ``"drop"`` (module docstring).
        rewards: keep the datasets' rewards as ``("next", "reward")``.

    Returns:
        ``(demos, info)``: validated demonstrations (docs/schema.md) in dataset then episode order,
        episode ids ``0, 1, ...`` (those :func:`to_minari` stored, where present), and
        ``info = {"n_actions", "demonstrators" (names in id order), "datasets" (ids)}``.

    Raises:
        DemonstrationError: naming the field: a non-discrete action space, an unreadable or
            mismatched observation space, an episode without the demonstrator field, an episode of
            0 transitions, a listed demonstrator without episodes, a dataset id not found locally.
    """
    minari = _minari()
    from gymnasium import spaces

    _check_rule(last_action)
    items = list(datasets) if isinstance(datasets, (list, tuple)) else [datasets]
    if not items:
        raise DemonstrationError("datasets: expected at least one Minari dataset")
    if demonstrator_field is not None and not (isinstance(demonstrator_field, str) and demonstrator_field):
        raise DemonstrationError(f"demonstrator_field: expected a metadata field name, got {demonstrator_field!r}")
    loaded = []
    for item in items:
        if isinstance(item, str):
            try:
                item = minari.load_dataset(item, download=False)  # never the remote hub
            except FileNotFoundError:
                from minari.storage.datasets_root_dir import get_dataset_path

                raise DemonstrationError(f"datasets: no local Minari dataset {item!r} (looked in "
                                         f"{get_dataset_path(item)}); only local datasets are read") from None
        elif not isinstance(item, minari.MinariDataset):
            raise DemonstrationError(f"datasets: expected Minari dataset ids or MinariDataset objects, "
                                     f"got {type(item).__name__}")
        loaded.append(item)
    ids = [d.id for d in loaded]
    first = loaded[0]
    layout = _observation_layout(first.observation_space, repr(ids[0]))
    n_actions = start = None
    for d, name in zip(loaded, ids):
        a = d.action_space
        if not isinstance(a, spaces.Discrete):
            raise DemonstrationError(f"action_space: dataset {name!r} has {_space_summary(a)} actions; "
                                     "droid-rl needs a Discrete action space")
        if n_actions is None:
            n_actions, start = int(a.n), int(a.start)
        elif (int(a.n), int(a.start)) != (n_actions, start):
            raise DemonstrationError(f"action_space: dataset {name!r} has Discrete({int(a.n)}), dataset "
                                     f"{ids[0]!r} Discrete({n_actions}); expected the same action space")
        if _observation_layout(d.observation_space, repr(name)) != layout or \
                d.observation_space.shape != first.observation_space.shape:
            raise DemonstrationError(
                f"observation_space: dataset {name!r} has {d.observation_space}, dataset {ids[0]!r} "
                f"{first.observation_space}; expected the same observation space")
    if layout[1] is not None and layout[1][0] != n_actions:
        raise DemonstrationError(f"observation_space: action_features has {layout[1][0]} rows, the action "
                                 f"space {n_actions} actions; expected one row per action")

    episodes, names = [], []
    for k, (d, name) in enumerate(zip(loaded, ids)):
        metas = list(d.storage.get_episode_metadata(d.episode_indices))
        for meta, ep in zip(metas, d.iterate_episodes()):
            where = f"episode {ep.id} of dataset {name!r}"
            if demonstrator_field is None:
                names.append(k)
            else:
                found, value = _field(meta, demonstrator_field)
                if not found:
                    fields = sorted(meta)
                    raise DemonstrationError(
                        f"demonstrator_field: {where} has no metadata field {demonstrator_field!r} "
                        f"(it has {fields}); expected every episode to name its demonstrator there")
                try:
                    names.append(_plain(value))
                except TypeError:
                    raise DemonstrationError(
                        f"demonstrator_field: {where} has {demonstrator_field!r} = {value!r}; expected "
                        "an integer or a string") from None
            obs = ep.observations
            feats = None
            if isinstance(obs, dict):
                feats = obs.get("action_features")
                obs = obs["observation"]
            obs = np.asarray(obs)
            t = len(ep.actions)
            if t == 0:
                raise DemonstrationError(f"episode: {where} has 0 transitions; expected at least 1")
            if len(obs) != t + 1 or (feats is not None and len(feats) != t + 1):
                raise DemonstrationError(f"observations: {where} has {len(obs)} observations for {t} "
                                         f"actions; expected {t + 1} (the states s_0..s_T)")
            term, trunc = np.asarray(ep.terminations, bool), np.asarray(ep.truncations, bool)
            if bool((term[:-1] | trunc[:-1]).any()):
                i = int(np.flatnonzero(term[:-1] | trunc[:-1])[0])
                raise DemonstrationError(f"terminations: {where} ends at step {i} but goes on to step "
                                         f"{t - 1}; expected an episode to end at its last step only")
            found, final = _field(meta, _FINAL_ACTION)
            found_ep, ep_id = _field(meta, _EPISODE)
            _, sol = _field(meta, _SOL)
            episodes.append({
                "obs": obs[:-1], "next_obs": obs[1:],
                "action": np.asarray(ep.actions).reshape(t) - start,
                "terminated": bool(term[-1]),
                "final_action": _plain(final) - start if found else None,
                "episode": _plain(ep_id) if found_ep else None,
                "feats": None if feats is None else np.asarray(feats)[:-1],
                "next_feats": None if feats is None else np.asarray(feats)[1:],
                "reward": np.asarray(ep.rewards) if rewards else None,
                "sol": None if sol is None else _plain(sol),
                "where": where,
            })
    if not episodes:
        raise DemonstrationError(f"datasets: {ids} hold no episodes")
    demo_ids, order = _demonstrator_ids(names, demonstrators)
    stored = [e["episode"] for e in episodes]
    # keep the episode ids to_minari stored where every episode has a distinct one
    keep_ids = None not in stored and len(set(stored)) == len(stored)
    parts = []
    for i, (ep, who) in enumerate(zip(episodes, demo_ids)):
        ep["demonstrator"] = who
        ep["episode"] = ep["episode"] if keep_ids else i
        parts.append(_episode_arrays(ep, last_action, ep["where"]))
    demos = make_demonstrations(_concat(parts), n_actions=n_actions, n_demonstrators=len(order))
    return demos, {"n_actions": n_actions, "demonstrators": order, "datasets": ids}


def to_minari(
    demos: TensorDictBase,
    dataset_id: str,
    *,
    n_actions: int,
    env=None,
    demonstrators: Sequence | None = None,
    demonstrator_field: str = "demonstrator",
    **minari_kwargs,
):
    """Write demonstrations as a local Minari dataset (one Minari episode per droid-rl episode).

    Each episode stores ``s_0..s_T`` (``observation`` then the last ``("next", "observation")``),
    its actions, rewards (``("next", "reward")``, zeros without one), terminations
    (``("next", "terminated")``) and truncations (done but not terminated). With
    ``action_features`` the observations are a ``Dict`` of ``"observation"`` and
    ``"action_features"``. The episode metadata holds the demonstrator (field
    ``demonstrator_field``: its id, or its name from ``demonstrators``), the droid-rl episode id,
    the action at the final state (``droid_rl_final_action``, which Minari has no place for) and
    ``sol`` where present, so that ``from_minari(..., demonstrator_field=demonstrator_field)`` gives
    the same demonstrations back.

    Args:
        demos: demonstrations (validated again here), batch ``[T]``.
        dataset_id: a new Minari id, ``(namespace/)name-v<version>``.
        n_actions: size of the action set (the dataset's ``Discrete(n_actions)``).
        env: the env id, ``gymnasium.Env`` or ``EnvSpec`` the data comes from (stored by Minari,
            for ``dataset.recover_environment()``); its spaces must fit the data. ``None``: a
            ``Box(-inf, inf)`` observation space.
        demonstrators: names in id order, written instead of the ids.
        demonstrator_field: the episode metadata field that names the demonstrator.
        **minari_kwargs: passed to ``minari.create_dataset_from_buffers`` (``author``,
            ``description``, ``algorithm_name``, ``data_format``, ...).

    Returns:
        The new ``minari.MinariDataset``.
    """
    minari = _minari()
    import gymnasium as gym
    from gymnasium import spaces
    from minari.data_collector import EpisodeBuffer
    from minari.storage.datasets_root_dir import get_dataset_path

    demos = make_demonstrations(demos, n_actions=n_actions)
    if not isinstance(dataset_id, str) or not dataset_id:
        raise DemonstrationError(f"dataset_id: expected a Minari dataset id string, got {dataset_id!r}")
    if not isinstance(demonstrator_field, str) or not demonstrator_field or "/" in demonstrator_field:
        raise DemonstrationError(f"demonstrator_field: expected a field name without '/', got {demonstrator_field!r}")
    if get_dataset_path(dataset_id).exists():
        raise DemonstrationError(f"dataset_id: a local Minari dataset {dataset_id!r} already exists; "
                                 "delete it with minari.delete_dataset or choose another id")
    n_demo = int(demos["demonstrator"].max()) + 1
    if demonstrators is not None and len(demonstrators) != n_demo:
        raise DemonstrationError(f"demonstrators: expected {n_demo} names (one per id), got {len(demonstrators)}")
    obs, nxt = demos["observation"].numpy(), demos["next", "observation"].numpy()
    feats = demos.get("action_features", None)
    next_feats = None if feats is None else demos["next", "action_features"].numpy()
    feats = None if feats is None else feats.numpy()
    reward = demos.get(("next", "reward"), None)
    reward = np.zeros(len(obs), np.float64) if reward is None else reward[:, 0].double().numpy()
    box = spaces.Box(-np.inf, np.inf, (obs.shape[1],), np.float32)
    obs_space = box if feats is None else spaces.Dict({
        "observation": box,
        "action_features": spaces.Box(-np.inf, np.inf, feats.shape[1:], np.float32)})
    action_space = spaces.Discrete(int(n_actions))
    if env is not None:
        made = gym.make(env) if isinstance(env, str) else env
        env_obs = getattr(made, "observation_space", None)
        if env_obs is None or _observation_layout(env_obs, "env") != (obs.shape[1], None if feats is None
                                                                        else tuple(feats.shape[1:])):
            raise DemonstrationError(f"env: its observation space {env_obs} does not fit the demonstrations' "
                                     f"observations {obs_space}")
        if getattr(made, "action_space", None) != action_space:
            raise DemonstrationError(f"env: its action space {getattr(made, 'action_space', None)} is not "
                                     f"{action_space}")
        obs_space = env_obs

    episode, step = demos["episode"].numpy(), demos["step"].numpy()
    action, next_action = demos["action"].numpy(), demos["next", "action"].numpy()
    term, done = demos["next", "terminated"][:, 0].numpy(), demos["next", "done"][:, 0].numpy()
    who, sol = demos["demonstrator"].numpy(), demos.get("sol", None)
    buffers, metas = [], []
    _, first_rows = np.unique(episode, return_index=True)
    for e in episode[np.sort(first_rows)]:  # episodes in storage order
        rows = np.flatnonzero(episode == e)
        rows = rows[np.argsort(step[rows], kind="stable")]
        last = rows[-1]
        # Minari keeps one observation and one action per step: a next state or next action that
        # is not the following step's would be lost, so refuse rather than change the data
        for key, now, after in (("next/observation", obs, nxt), ("next/action", action, next_action),
                                ("next/action_features", feats, next_feats)):
            if now is not None and not np.array_equal(after[rows[:-1]], now[rows[1:]]):
                i = int(np.flatnonzero([not np.array_equal(after[a], now[b])
                                        for a, b in itertools.pairwise(rows)])[0])
                raise DemonstrationError(
                    f"{key}: episode {int(e)} step {int(step[rows[i]])} differs from the next step's "
                    f"{key.split('/')[1]}; Minari stores one per step, so it cannot keep both")
        o = np.concatenate([obs[rows], nxt[last:last + 1]])
        if feats is not None:
            o = {"observation": o, "action_features": np.concatenate([feats[rows], next_feats[last:last + 1]])}
        buffers.append(EpisodeBuffer(
            observations=o, actions=action[rows], rewards=list(reward[rows]),
            terminations=list(term[rows]), truncations=list(done[rows] & ~term[rows])))
        d = int(who[last])
        meta = {demonstrator_field: d if demonstrators is None else demonstrators[d],
                _EPISODE: int(e), _FINAL_ACTION: int(next_action[last])}
        if sol is not None:
            meta[_SOL] = int(sol[last])
        metas.append(meta)
    dataset = minari.create_dataset_from_buffers(
        dataset_id, buffers, env=env, observation_space=obs_space, action_space=action_space,
        **minari_kwargs)
    dataset.storage.update_episode_metadata(metas, range(len(metas)))
    return minari.load_dataset(dataset_id, download=False)
