"""Demonstrations from Minari datasets, and back to Minari (docs/own_data.md).

Minari is an optional dependency (``pip install "droid-rl[minari]"``); it is imported only when a
Minari function is called. Datasets are read from the local Minari folder only (``minari``'s
``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``): nothing is downloaded. Where the action
at an episode's final state was recorded (:func:`to_minari` keeps it in the episode metadata field
``droid_rl_final_action``), it is the next action of the episode's last transition; otherwise
``last_action`` decides (:mod:`droid_rl.data.convert`).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from tensordict import TensorDict, TensorDictBase

from droid_rl.data.convert import (
    check_last_action,
    concat_episodes,
    demonstrator_ids,
    episode_arrays,
)
from droid_rl.data.demonstrations import make_demonstrations
from droid_rl.errors import DemonstrationError

__all__ = ["from_minari", "to_minari"]

#: Episode metadata fields :func:`to_minari` writes besides the demonstrator (flat keys: HDF5
#: attributes hold no nested dicts).
_FINAL_ACTION, _EPISODE, _SOL = "droid_rl_final_action", "droid_rl_episode", "droid_rl_sol"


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

    check_last_action(last_action)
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
    demo_ids, order = demonstrator_ids(names, demonstrators)
    stored = [e["episode"] for e in episodes]
    # keep the episode ids to_minari stored where every episode has a distinct one
    keep_ids = None not in stored and len(set(stored)) == len(stored)
    parts = []
    for i, (ep, who) in enumerate(zip(episodes, demo_ids)):
        ep["demonstrator"] = who
        ep["episode"] = ep["episode"] if keep_ids else i
        parts.append(episode_arrays(ep, last_action, ep["where"]))
    demos = make_demonstrations(concat_episodes(parts), n_actions=n_actions, n_demonstrators=len(order))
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
