"""Validation of offline heterogeneous demonstrations and their TensorDict form.

The schema is documented in ``docs/schema.md``: one flat TensorDict of transitions, batch ``[T]``.
:func:`make_demonstrations` is the boundary: it takes numpy arrays (a ``dict`` whose nested keys are
written ``"next/observation"``) or a TensorDict, checks every field and returns a validated
TensorDict. Nothing past it re-checks the data.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from droid_rl.errors import DemonstrationError

__all__ = ["OPTIONAL_KEYS", "REQUIRED_KEYS", "make_demonstrations"]

# key -> (kind, trailing shape description). kind: "float" | "int" | "bool".
REQUIRED_KEYS: dict[tuple[str, ...], str] = {
    ("observation",): "float",
    ("action",): "int",
    ("next", "observation"): "float",
    ("next", "action"): "int",
    ("next", "terminated"): "bool",
    ("next", "done"): "bool",
    ("demonstrator",): "int",
    ("episode",): "int",
    ("step",): "int",
}
OPTIONAL_KEYS: dict[tuple[str, ...], str] = {
    ("action_features",): "float",
    ("next", "action_features"): "float",
    ("next", "reward"): "float",
    ("sol",): "int",
}
_KIND_DTYPE = {"float": torch.float32, "int": torch.int64, "bool": torch.bool}


def _name(key: tuple[str, ...]) -> str:
    return "/".join(key)


def _flatten_input(data: Mapping[str, Any] | TensorDictBase) -> dict[tuple[str, ...], Any]:
    """Map ``"next/observation"`` or ``("next", "observation")`` keys to tuples."""
    if isinstance(data, TensorDictBase):
        return {
            (k,) if isinstance(k, str) else tuple(k): v
            for k, v in data.items(include_nested=True, leaves_only=True)
        }
    if not isinstance(data, Mapping):
        raise DemonstrationError(
            f"demonstrations: expected a dict of arrays or a TensorDict, got {type(data).__name__}"
        )
    flat: dict[tuple[str, ...], Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            for sub, v in _flatten_input(value).items():
                flat[(key, *sub)] = v
        elif isinstance(key, tuple):
            flat[key] = value
        else:
            flat[tuple(str(key).split("/"))] = value
    return flat


def _as_tensor(key: tuple[str, ...], value: Any, kind: str) -> torch.Tensor:
    """Convert one field to a tensor of the schema dtype, refusing lossy or wrong dtypes."""
    name = _name(key)
    if isinstance(value, torch.Tensor):
        arr = value.detach().cpu()
    else:
        try:
            arr = torch.from_numpy(np.ascontiguousarray(np.asarray(value)))
        except (TypeError, ValueError) as err:  # object / ragged arrays, strings, ...
            raise DemonstrationError(f"{name}: expected a rectangular numeric array ({err})") from err
    if kind == "float":
        if not (arr.is_floating_point() or arr.dtype in (torch.int32, torch.int64)):
            raise DemonstrationError(f"{name}: expected a floating-point array, got {arr.dtype}")
        return arr.to(torch.float32)
    if kind == "int":
        if arr.is_floating_point() or arr.is_complex() or arr.dtype == torch.bool:
            raise DemonstrationError(f"{name}: expected an integer array, got {arr.dtype}")
        return arr.to(torch.int64)
    if arr.dtype != torch.bool:
        if arr.is_floating_point() or not bool(((arr == 0) | (arr == 1)).all()):
            raise DemonstrationError(f"{name}: expected a boolean array, got {arr.dtype}")
        arr = arr.to(torch.bool)
    return arr


def _vector(key: tuple[str, ...], t: torch.Tensor, n: int) -> torch.Tensor:
    """A per-transition scalar field: accept ``[T]`` or ``[T, 1]``, return ``[T]``."""
    if t.ndim == 2 and t.shape[1] == 1:
        t = t[:, 0]
    if t.ndim != 1 or t.shape[0] != n:
        raise DemonstrationError(f"{_name(key)}: expected shape [{n}] or [{n}, 1], got {list(t.shape)}")
    return t


def make_demonstrations(
    data: Mapping[str, Any] | TensorDictBase,
    *,
    n_actions: int,
    n_demonstrators: int | None = None,
) -> TensorDict:
    """Validate demonstrations and return them as a TensorDict of batch ``[T]``.

    Args:
        data: arrays following ``docs/schema.md``: a ``dict`` (keys like ``"next/observation"``,
            or nested dicts) of numpy arrays / tensors, or a TensorDict.
        n_actions: size of the discrete action set; actions must lie in ``0..n_actions-1``.
        n_demonstrators: number of demonstrators ``N``; ids must cover ``0..N-1``. Inferred as
            ``max(id) + 1`` when omitted (every id below it must then be present).

    Returns:
        A TensorDict with float32 observations, int64 ``action``/ids of shape ``[T]`` and bool
        ``("next","terminated")``/``("next","done")`` of shape ``[T, 1]``.

    Raises:
        DemonstrationError: naming the field, for missing keys, wrong dtype, rank or size,
            NaN/inf, actions outside the action set, bad demonstrator ids, an empty set, an
            episode whose steps are not consecutive or that mixes demonstrators.
    """
    if not isinstance(n_actions, (int, np.integer)) or n_actions < 1:
        raise DemonstrationError(f"n_actions: expected a positive integer, got {n_actions!r}")
    flat = _flatten_input(data)
    missing = [_name(k) for k in REQUIRED_KEYS if k not in flat]
    if missing:
        raise DemonstrationError(f"demonstrations: missing required keys {missing} (see docs/schema.md)")
    schema = {**REQUIRED_KEYS, **OPTIONAL_KEYS}
    unknown = sorted(_name(k) for k in flat if k not in schema)
    if unknown:  # most often a typo ("next/rewards"); dropping it silently would lose data
        raise DemonstrationError(f"demonstrations: unknown keys {unknown}; expected keys of docs/schema.md")
    fields = {k: _as_tensor(k, v, schema[k]) for k, v in flat.items()}

    obs = fields[("observation",)]
    if obs.ndim != 2:
        raise DemonstrationError(f"observation: expected shape [T, obs_dim], got {list(obs.shape)}")
    n = obs.shape[0]
    if n == 0:
        raise DemonstrationError("demonstrations: the set is empty (observation has 0 transitions)")
    if fields[("next", "observation")].shape != obs.shape:
        raise DemonstrationError(
            f"next/observation: expected shape {list(obs.shape)} like observation, "
            f"got {list(fields[('next', 'observation')].shape)}"
        )
    for key in [k for k, kind in schema.items() if kind in ("int", "bool") and k in fields]:
        fields[key] = _vector(key, fields[key], n)
    if ("next", "reward") in fields:
        fields[("next", "reward")] = _vector(("next", "reward"), fields[("next", "reward")], n)
        fields[("next", "reward")] = fields[("next", "reward")].unsqueeze(-1)
    feats = [k for k in (("action_features",), ("next", "action_features")) if k in fields]
    if len(feats) == 1:
        other = "next/action_features" if feats[0] == ("action_features",) else "action_features"
        raise DemonstrationError(f"{other}: required together with {_name(feats[0])}")
    for key in feats:
        f = fields[key]
        if f.ndim != 3 or f.shape[0] != n or f.shape[1] != n_actions:
            raise DemonstrationError(
                f"{_name(key)}: expected shape [{n}, {n_actions}, n_features], got {list(f.shape)}"
            )
    if feats and fields[feats[0]].shape != fields[feats[1]].shape:
        raise DemonstrationError("next/action_features: expected the same shape as action_features")

    for key, t in fields.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            raise DemonstrationError(f"{_name(key)}: {bad} NaN or infinite values; expected finite numbers")

    for key in (("action",), ("next", "action")):
        a = fields[key]
        if bool(((a < 0) | (a >= n_actions)).any()):
            raise DemonstrationError(
                f"{_name(key)}: values must lie in 0..{n_actions - 1}, got range "
                f"[{int(a.min())}, {int(a.max())}]"
            )

    demo = fields[("demonstrator",)]
    if bool((demo < 0).any()):
        raise DemonstrationError(f"demonstrator: ids must be >= 0, got {int(demo.min())}")
    n_demo = int(demo.max()) + 1 if n_demonstrators is None else int(n_demonstrators)
    if n_demo < 1:
        raise DemonstrationError(f"n_demonstrators: expected a positive integer, got {n_demonstrators!r}")
    if int(demo.max()) >= n_demo:
        raise DemonstrationError(
            f"demonstrator: ids must lie in 0..{n_demo - 1}, got {int(demo.max())}"
        )
    counts = torch.bincount(demo, minlength=n_demo)
    if bool((counts == 0).any()):
        empty = torch.nonzero(counts == 0).flatten().tolist()
        raise DemonstrationError(
            f"demonstrator: ids must cover 0..{n_demo - 1}; demonstrators {empty} have no transitions"
        )

    term, done = fields[("next", "terminated")], fields[("next", "done")]
    if bool((term & ~done).any()):
        raise DemonstrationError("next/done: must be True wherever next/terminated is True")
    _check_episodes(fields[("episode",)], fields[("step",)], demo, done)

    out = TensorDict({}, batch_size=[n])
    for key, t in fields.items():
        if key in (("next", "terminated"), ("next", "done")):
            t = t.unsqueeze(-1)
        out.set(key if len(key) > 1 else key[0], t)
    return out


def _check_episodes(episode: torch.Tensor, step: torch.Tensor, demo: torch.Tensor, done: torch.Tensor) -> None:
    """Steps of an episode are ``0, 1, 2, ...`` in storage order, under one demonstrator, and the
    episode is done at its last transition only."""
    ep, st, dm, dn = episode.numpy(), step.numpy(), demo.numpy(), done.numpy()
    order = np.argsort(ep, kind="stable")
    ep_s, st_s, dm_s, dn_s = ep[order], st[order], dm[order], dn[order]
    same = ep_s[1:] == ep_s[:-1]
    starts = np.concatenate([[True], ~same])
    if (st_s[starts] != 0).any():
        i = int(np.flatnonzero(starts & (st_s != 0))[0])
        raise DemonstrationError(
            f"step: episode {int(ep_s[i])} starts at step {int(st_s[i])}; expected steps 0, 1, 2, ..."
        )
    ends = np.concatenate([~same, [True]])
    if not dn_s[ends].all():
        i = int(np.flatnonzero(ends & ~dn_s)[0])
        raise DemonstrationError(
            f"next/done: episode {int(ep_s[i])} never ends (its last transition, step {int(st_s[i])}, "
            "is not done); expected done at every episode's last transition"
        )
    if dn_s[:-1][same].any():
        i = int(np.flatnonzero(same & dn_s[:-1])[0])
        raise DemonstrationError(
            f"next/done: episode {int(ep_s[i])} is done at step {int(st_s[i])} but goes on; "
            "expected done only at an episode's last transition"
        )
    broken = same & (st_s[1:] != st_s[:-1] + 1)
    if broken.any():
        i = int(np.flatnonzero(broken)[0])
        raise DemonstrationError(
            f"step: episode {int(ep_s[i])} has non-consecutive steps ({int(st_s[i])} followed by "
            f"{int(st_s[i + 1])}); expected consecutive steps in storage order"
        )
    mixed = same & (dm_s[1:] != dm_s[:-1])
    if mixed.any():
        i = int(np.flatnonzero(mixed)[0])
        raise DemonstrationError(
            f"demonstrator: episode {int(ep_s[i])} mixes demonstrators {int(dm_s[i])} and "
            f"{int(dm_s[i + 1])}; expected one demonstrator per episode"
        )

