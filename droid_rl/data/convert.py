"""Episodes to schema arrays: what every converter into droid-rl's demonstrations shares
(docs/own_data.md). The converters themselves: :mod:`droid_rl.data.tensordicts` (TorchRL) and
:mod:`droid_rl.data.minari_datasets` (Minari, both ways).

Every converter ends in :func:`droid_rl.data.make_demonstrations`, so what comes out follows
``docs/schema.md`` and has been checked like any other demonstration set. What the converters add:

- ``("next", "action")``, the demonstrator's action at ``s'``, by shifting the actions within each
  episode. The last transition of an episode has no logged action at its final state; the
  ``last_action`` rule fills it:

  - ``"repeat"`` (default): the episode's last action again, ``a'_{T-1} = a_{T-1}``;
  - ``"drop"``: drop the episode's last transition instead; the transition before it becomes the
    last one, with its known next action, and is truncated (done, not terminated), because its
    next state was not terminal.

  Where the action at the final state was recorded
  (:func:`~droid_rl.data.minari_datasets.to_minari` keeps it in the episode metadata field
  ``droid_rl_final_action``), it is used and the rule is not needed.
- ``("next", "terminated")`` / ``("next", "done")`` from Minari's terminations and truncations (or
  TorchRL's ``terminated`` / ``done``): ``terminated`` where the final state is terminal, ``done``
  at every episode's last transition (terminated or truncated).
- ``demonstrator``, ``episode`` and ``step``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from droid_rl.errors import DemonstrationError

__all__ = ["LAST_ACTION_RULES", "check_last_action", "concat_episodes", "demonstrator_ids",
           "episode_arrays"]

#: The rules for the next action of an episode's last transition (see the module docstring).
LAST_ACTION_RULES = ("repeat", "drop")


# ---- episodes -> schema arrays ----------------------------------------------------------------

def check_last_action(last_action: str) -> None:
    """``last_action`` is one of :data:`LAST_ACTION_RULES`, or a DemonstrationError says so."""
    if last_action not in LAST_ACTION_RULES:
        raise DemonstrationError(
            f"last_action: expected one of {list(LAST_ACTION_RULES)}, got {last_action!r}")


def episode_arrays(ep: dict, last_action: str, where: str) -> dict[str, np.ndarray]:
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


def concat_episodes(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The episodes' schema arrays (:func:`episode_arrays`), one after the other."""
    keys = parts[0].keys()
    for p in parts:  # e.g. one dataset with rewards, another without
        if p.keys() != keys:
            differ = sorted(set(p) ^ set(keys))
            raise DemonstrationError(f"demonstrations: fields {differ} are present in some episodes only")
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def demonstrator_ids(names: list, demonstrators: Sequence | None) -> tuple[list[int], list]:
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
