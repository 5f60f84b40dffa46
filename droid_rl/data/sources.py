"""A user's demonstration data set, loaded from any source droid-rl reads, checked for a comparison
of methods and demonstrators (docs/own_data.md#benchmark-your-data-the-data-layer).

:func:`load_demonstration_set` is the boundary. It reads

- local Minari dataset ids, loaded ``minari.MinariDataset`` objects, a Minari dataset folder, or a
  folder of Minari datasets (every dataset below it, in id order);
- a folder written by :func:`droid_rl.data.save_demonstrations`;
- a saved TensorDict (``TensorDict.memmap`` / ``TensorDict.save``, read back without pickle) or a
  TensorDict in memory, in the schema layout (``docs/schema.md``) or TorchRL's transition layout
  (read by :func:`droid_rl.data.from_tensordict`);

with one source per demonstrator, or sources whose episodes name their demonstrator
(``demonstrator_field``). What comes back is a :class:`DemonstrationSet`: the validated
demonstrations and what a benchmark needs to know about them (names, sizes, reset seeds, rewards,
the environment they were recorded in). Every refusal is a :class:`~droid_rl.errors.DroidInputError`
naming the field, raised before anything is written anywhere.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from droid_rl.data.demonstrations import make_demonstrations
from droid_rl.data.io import load_demonstrations
from droid_rl.data.split import split_by_episode
from droid_rl.errors import ConfigError, DemonstrationError

__all__ = [
    "RESET_SEEDS_FIELD",
    "DemonstrationSet",
    "DemonstrationSplit",
    "load_demonstration_set",
    "split_demonstration_set",
]

#: Where a folder written by :func:`~droid_rl.data.save_demonstrations` may keep each episode's
#: reset seed: ``metadata={"reset_seeds": {episode id: seed}}``.
RESET_SEEDS_FIELD = "reset_seeds"
#: Minari's episode metadata field of the seed ``env.reset(seed=...)`` was called with
#: (``minari.DataCollector`` writes it for every episode).
_MINARI_SEED = "seed"
_SCHEMA_MARKERS = ("episode", "step", ("next", "action"))


@dataclass(frozen=True, eq=False)  # a TensorDict has no truth value: compare fields yourself
class DemonstrationSet:
    """Validated demonstrations of several demonstrators, and what is known of where they came from.

    Attributes:
        demos: the demonstrations, batch ``[T]`` (docs/schema.md), demonstrator ids ``0..N-1``.
        n_actions: size of the discrete action set.
        obs_dim: length of an observation vector.
        demonstrators: the ``N`` demonstrator names, in id order (name ``k`` is id ``k``).
        reset_seeds: ``{episode id: seed}``, the seed each episode's ``env.reset(seed=...)`` was
            called with, for every episode of ``demos``; ``None`` where the data did not store one
            for every episode (a rollout then cannot start from a demonstration's own initial
            state, and is compared by distribution only).
        has_rewards: ``demos`` carries ``("next", "reward")``. A source whose rewards are all 0
            carries no reward signal (:func:`~droid_rl.data.to_minari` writes zeros where the
            demonstrations had none), so it is read as reward-free.
        env_spec: the Gymnasium ``EnvSpec`` the data was recorded in, where a Minari dataset stored
            one; else ``None``.
        sources: what was read, one entry per source (dataset ids, paths).
    """

    demos: TensorDict
    n_actions: int
    obs_dim: int
    demonstrators: tuple[str, ...]
    reset_seeds: Mapping[int, int] | None
    has_rewards: bool
    env_spec: Any = None
    sources: tuple[str, ...] = ()

    @property
    def n_demonstrators(self) -> int:
        return len(self.demonstrators)

    @property
    def env_id(self) -> str | None:
        """The recorded environment's id (``"CartPole-v1"``), or ``None``."""
        return None if self.env_spec is None else self.env_spec.id

    @property
    def feature_shape(self) -> tuple[int, int] | None:
        """``(n_actions, F)`` of the per-action features, or ``None`` without them."""
        feats = self.demos.get("action_features", None)
        return None if feats is None else (int(feats.shape[1]), int(feats.shape[2]))

    def episodes(self, demonstrator: int | None = None) -> np.ndarray:
        """The episode ids, in storage order, of one demonstrator (or all), int64 ``[E]``."""
        episode = self.demos["episode"].numpy()
        if demonstrator is not None:
            episode = episode[self.demos["demonstrator"].numpy() == int(demonstrator)]
        _, first = np.unique(episode, return_index=True)
        return episode[np.sort(first)]

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the content: every field's name, dtype, shape and bytes, the action set,
        the demonstrator names, the reset seeds and the env id. The same data read from another
        source kind has the same fingerprint; a cache can key a benchmark's jobs on it."""
        h = hashlib.sha256()
        head = {
            "n_actions": self.n_actions,
            "demonstrators": list(self.demonstrators),
            "reset_seeds": None if self.reset_seeds is None else sorted(self.reset_seeds.items()),
            "env_id": self.env_id,
        }
        h.update(json.dumps(head, sort_keys=True).encode())
        leaves = self.demos.items(include_nested=True, leaves_only=True)
        for key, value in sorted(leaves, key=lambda kv: str(kv[0])):
            h.update(f"{key}|{value.dtype}|{list(value.shape)}".encode())
            h.update(value.contiguous().numpy().tobytes())
        return h.hexdigest()

    def subset(self, mask: torch.Tensor) -> DemonstrationSet:
        """The same set restricted to the transitions of ``mask`` (bool ``[T]``, whole episodes),
        with the reset seeds of the episodes kept."""
        demos = self.demos[mask]
        seeds = self.reset_seeds
        if seeds is not None:
            seeds = {int(e): seeds[int(e)] for e in np.unique(demos["episode"].numpy())}
        return dataclasses.replace(self, demos=demos, reset_seeds=seeds)


@dataclass(frozen=True, eq=False)
class DemonstrationSplit:
    """Whole episodes split into training and held-out, stratified by demonstrator.

    Attributes:
        train, heldout: the two parts, each a :class:`DemonstrationSet` with every demonstrator
            (``heldout.reset_seeds`` are the seeds of the held-out episodes).
        seed: the seed of the split.
        train_fraction: the share of each demonstrator's episodes used for training.
    """

    train: DemonstrationSet
    heldout: DemonstrationSet
    seed: int
    train_fraction: float


# ---- loading ---------------------------------------------------------------------------------


@dataclass
class _Part:
    """One non-Minari source read into the schema."""

    demos: TensorDict
    n_actions: int
    names: list[str]
    seeds: dict[int, int] | None
    label: str
    named: bool = False  # the names were stored with the data (not just the ids)


def _is_minari_folder(path: Path) -> bool:
    return (path / "data" / "metadata.json").is_file()


def _minari_folders(root: Path) -> list[Path]:
    """The Minari dataset folders at or below ``root`` (a folder with data/ in it), sorted."""
    if _is_minari_folder(root):
        return [root]
    return sorted({meta.parent.parent for meta in root.rglob("data/metadata.json")})


def _import_minari():
    try:
        import minari
    except ImportError:  # an optional extra
        return None
    return minari


def _minari_items(source) -> list | None:
    """``source`` as Minari datasets (ids or loaded datasets), or None when it is not Minari.

    Minari is imported only for a source that can be Minari data, so that TensorDict sources need
    neither the extra nor its import time."""
    if type(source).__name__ == "MinariDataset":
        return [source]
    if not isinstance(source, (str, os.PathLike)):
        return None
    path = Path(source)
    if path.is_dir():
        folders = _minari_folders(path)
        if not folders:
            return None
        minari = _import_minari()
        if minari is None:
            raise ImportError('Minari is not installed: pip install "droid-rl[minari]"')
        return [minari.MinariDataset(f / "data") for f in folders]
    if path.exists():
        return None  # a file: refused below with the other kinds
    if _import_minari() is None:
        raise DemonstrationError(
            f"sources: {str(source)!r} is not a folder, and Minari is not installed to read it "
            'as a Minari dataset id (pip install "droid-rl[minari]")'
        )
    from minari.storage.datasets_root_dir import get_dataset_path

    if not (get_dataset_path(str(source)) / "data").is_dir():
        raise DemonstrationError(
            f"sources: {str(source)!r} is neither a folder (demonstrations, a saved TensorDict, "
            f"Minari datasets) nor a local Minari dataset id (Minari looked in "
            f"{get_dataset_path(str(source))})"
        )
    return [str(source)]


def _schema_layout(td: TensorDictBase) -> bool:
    keys = set(td.keys(include_nested=True))
    return all(k in keys for k in _SCHEMA_MARKERS)


def _tensordict_part(
    td: TensorDictBase,
    label: str,
    demonstrator_field: str | None,
    n_actions: int | None,
    last_action: str,
) -> _Part:
    if _schema_layout(td):
        if demonstrator_field not in (None, "demonstrator"):
            raise DemonstrationError(
                f"demonstrator_field: {label} follows the demonstration schema, whose "
                f"demonstrator is the 'demonstrator' field; got {demonstrator_field!r}"
            )
        if n_actions is None:
            raise DemonstrationError(
                f"n_actions: required to read {label} (index actions; the "
                "size of the discrete action set)"
            )
        demos = make_demonstrations(td, n_actions=int(n_actions))
    else:
        rewards = td.get(("next", "reward"), None) is not None
        # without a field, the source is one demonstrator
        who = 0 if demonstrator_field is None else demonstrator_field
        from droid_rl.data.tensordicts import from_tensordict

        demos = from_tensordict(
            td, who, n_actions=n_actions, last_action=last_action, rewards=rewards
        )
        if n_actions is None:  # read from the one-hot width by from_tensordict
            n_actions = int(td.get("action").shape[-1])
    n_demo = int(demos["demonstrator"].max()) + 1
    return _Part(demos, int(n_actions), [str(i) for i in range(n_demo)], None, label)


def _folder_part(
    path: Path, demonstrator_field: str | None, n_actions: int | None, last_action: str
) -> _Part:
    if (path / "droid_rl.json").is_file():
        if demonstrator_field not in (None, "demonstrator"):
            raise DemonstrationError(
                f"demonstrator_field: {path} is a demonstration folder, whose demonstrator is the "
                f"'demonstrator' field; got {demonstrator_field!r}"
            )
        demos, meta = load_demonstrations(path)
        n_demo = int(demos["demonstrator"].max()) + 1
        extra = meta.get("metadata") or {}
        names = extra.get("demonstrators")
        named = names is not None
        if names is None:
            names = list(range(n_demo))
        if not isinstance(names, list) or len(names) != n_demo:
            raise DemonstrationError(
                f"demonstrators: {path} stores {names!r}; expected a list of "
                f"{n_demo} names (one per demonstrator id)"
            )
        seeds = _stored_seeds(extra.get(RESET_SEEDS_FIELD), demos, str(path))
        return _Part(
            demos, int(meta["n_actions"]), [str(n) for n in names], seeds, str(path), named
        )
    if (path / "meta.json").is_file():
        try:
            td = TensorDict.load_memmap(path, allow_pickle=False).to_tensordict()
        except Exception as err:  # tensordict raises a variety of errors on damaged folders
            raise DemonstrationError(
                f"sources: {path} could not be read as a saved TensorDict "
                f"({type(err).__name__}: {err})"
            ) from err
        return _tensordict_part(td, str(path), demonstrator_field, n_actions, last_action)
    raise DemonstrationError(
        f"sources: {path} is neither a demonstration folder (droid_rl.data.save_demonstrations), a "
        "saved TensorDict (TensorDict.memmap) nor a folder of Minari datasets"
    )


def _stored_seeds(stored, demos: TensorDict, where: str) -> dict[int, int] | None:
    """``metadata["reset_seeds"]`` of a demonstration folder: ``{episode id: seed}`` for every
    episode (JSON keys are strings)."""
    if stored is None:
        return None
    episodes = {int(e) for e in np.unique(demos["episode"].numpy())}
    try:
        seeds = {int(k): int(v) for k, v in dict(stored).items()}
    except (TypeError, ValueError):
        raise DemonstrationError(
            f"{RESET_SEEDS_FIELD}: {where} stores {stored!r}; expected {{episode id: integer seed}}"
        ) from None
    if set(seeds) != episodes:
        missing = sorted(episodes - set(seeds))[:5]
        raise DemonstrationError(
            f"{RESET_SEEDS_FIELD}: {where} gives seeds for episodes that are not "
            f"its episodes, or none for {missing}; expected one per episode"
        )
    return seeds


def _episode_order(demos: TensorDict) -> np.ndarray:
    episode = demos["episode"].numpy()
    _, first = np.unique(episode, return_index=True)
    return episode[np.sort(first)]


def _load_minari(items: list, demonstrator_field: str | None, last_action: str):
    import minari

    from droid_rl.data.minari_datasets import from_minari

    demos, info = from_minari(
        items, demonstrator_field=demonstrator_field, last_action=last_action, rewards=True
    )
    loaded = [minari.load_dataset(i, download=False) if isinstance(i, str) else i for i in items]
    # from_minari reads dataset after dataset, episode after episode: the k-th episode of the
    # result is the k-th episode metadata read here
    metas = [m for d in loaded for m in d.storage.get_episode_metadata(d.episode_indices)]
    order = _episode_order(demos)
    seeds = None
    if len(metas) == len(order) and all(m.get(_MINARI_SEED) is not None for m in metas):
        seeds = {int(e): int(m[_MINARI_SEED]) for e, m in zip(order, metas)}
    if demonstrator_field is None:
        names = [str(d.id) for d in loaded]
    else:
        names = [str(n) for n in info["demonstrators"]]
    specs = {d.env_spec.id: d.env_spec for d in loaded if d.env_spec is not None}
    if len(specs) > 1:
        raise DemonstrationError(
            f"env_spec: the datasets were recorded in different environments "
            f"{sorted(specs)}; expected one"
        )
    spec = next(iter(specs.values()), None)
    return demos, int(info["n_actions"]), names, seeds, spec, [str(d.id) for d in loaded]


def _merge_parts(parts: list[_Part], demonstrator_field: str | None):
    """One schema set from several non-Minari parts: part ``k`` is demonstrator ``k`` (no field), or
    the parts share one numbering of demonstrators (with a field)."""
    if len(parts) == 1:
        p = parts[0]
        return p.demos, p.n_actions, p.names, p.seeds
    first = parts[0]
    for p in parts[1:]:
        if p.n_actions != first.n_actions:
            raise DemonstrationError(
                f"action_space: {p.label} has {p.n_actions} actions, {first.label} "
                f"{first.n_actions}; expected the same action space"
            )
        for key in ("observation", "action_features"):
            a, b = p.demos.get(key, None), first.demos.get(key, None)
            shape_a = None if a is None else tuple(a.shape[1:])
            shape_b = None if b is None else tuple(b.shape[1:])
            if shape_a != shape_b:
                raise DemonstrationError(
                    f"observation_space: {p.label} has {key} of shape {shape_a}, {first.label} "
                    f"{shape_b}; expected the same observation space"
                )
        if (("next", "reward") in p.demos.keys(True)) != (
            ("next", "reward") in first.demos.keys(True)
        ):
            raise DemonstrationError(
                f"next/reward: {p.label} and {first.label} differ in having "
                "rewards; expected all sources with rewards or none"
            )
    out, names, seeds, offset = [], [], {}, 0
    for k, p in enumerate(parts):
        td = p.demos.clone()
        n_demo = int(td["demonstrator"].max()) + 1
        if demonstrator_field is None:
            if n_demo != 1:
                raise DemonstrationError(
                    f"demonstrator: {p.label} holds {n_demo} demonstrators; with several sources "
                    "and no demonstrator_field, each source is one demonstrator"
                )
            td["demonstrator"] = torch.full_like(td["demonstrator"], k)
            names.append(p.names[0] if p.named else p.label)
        # episode ids must be unique across the whole set: shift each part past the previous ones
        td["episode"] = td["episode"] - td["episode"].min() + offset
        if p.seeds is not None and seeds is not None:
            shift = offset - int(p.demos["episode"].min())
            seeds.update({e + shift: s for e, s in p.seeds.items()})
        else:
            seeds = None
        offset = int(td["episode"].max()) + 1
        out.append(td)
    if demonstrator_field is not None:
        names = [str(i) for i in range(max(int(t["demonstrator"].max()) for t in out) + 1)]
    demos = make_demonstrations(
        torch.cat(out), n_actions=first.n_actions, n_demonstrators=len(names)
    )
    return demos, first.n_actions, names, seeds


def load_demonstration_set(
    sources,
    *,
    demonstrator_field: str | None = None,
    n_actions: int | None = None,
    last_action: str = "repeat",
) -> DemonstrationSet:
    """Read a user's demonstrations for a comparison of methods and demonstrators.

    Args:
        sources: one source or a list of them, all Minari or all not: a local Minari dataset id, a
            ``minari.MinariDataset``, a folder of Minari datasets; a folder written by
            :func:`~droid_rl.data.save_demonstrations`; a saved TensorDict folder or a TensorDict.
            Without ``demonstrator_field``, each of several sources is one demonstrator (a folder of
            Minari datasets counts as its datasets), named by its dataset id or path; one source
            then has to hold several demonstrators itself (a demonstration folder does).
        demonstrator_field: where the demonstrators are named: a Minari episode metadata field
            (``"options/operator"`` reads a ``DataCollector``'s reset option), or the key of
            per-transition integer ids in a TorchRL-layout TensorDict.
        n_actions: the size of the action set, where the data cannot tell (a TensorDict of index
            actions); Minari datasets and demonstration folders store it.
        last_action: the next-action rule of an episode's last transition, ``"repeat"`` or
            ``"drop"`` (as for :func:`~droid_rl.data.from_minari`).

    Returns:
        The :class:`DemonstrationSet`.

    Raises:
        DemonstrationError: naming the field: fewer than 2 demonstrators; a demonstrator with fewer
            than 2 episodes (nothing to hold out); continuous actions; mismatched observation or
            action spaces across sources; datasets recorded in different environments; anything the
            converters refuse (docs/bad_inputs.md).
    """
    items = list(sources) if isinstance(sources, (list, tuple)) else [sources]
    if not items:
        raise DemonstrationError("sources: expected at least one data source")
    as_minari = [_minari_items(s) for s in items]
    kinds = {m is not None for m in as_minari}
    if len(kinds) > 1:
        raise DemonstrationError(
            "sources: mix Minari datasets with other sources; convert them to one "
            "kind first (droid_rl.data.to_minari or from_minari)"
        )
    spec = None
    if kinds == {True}:
        flat = [x for m in as_minari for x in m]
        demos, n_act, names, seeds, spec, labels = _load_minari(
            flat, demonstrator_field, last_action
        )
    else:
        parts = []
        for k, s in enumerate(items):
            if isinstance(s, TensorDictBase):
                label = f"tensordict {k}" if len(items) > 1 else "the tensordict"
                parts.append(_tensordict_part(s, label, demonstrator_field, n_actions, last_action))
            elif isinstance(s, (str, os.PathLike)) and Path(s).is_dir():
                parts.append(_folder_part(Path(s), demonstrator_field, n_actions, last_action))
            elif isinstance(s, (str, os.PathLike)):
                raise DemonstrationError(
                    f"sources: {s} is a file; expected a folder (demonstrations, "
                    "a saved TensorDict, Minari datasets) or a Minari dataset id"
                )
            else:
                raise DemonstrationError(
                    f"sources: expected dataset ids, paths, MinariDatasets or "
                    f"TensorDicts, got {type(s).__name__}"
                )
        demos, n_act, names, seeds = _merge_parts(parts, demonstrator_field)
        labels = [p.label for p in parts]
    if n_actions is not None and int(n_actions) != n_act:
        raise DemonstrationError(f"n_actions: given {n_actions}, but the data has {n_act} actions")
    if len(set(names)) != len(names):
        raise DemonstrationError(
            f"demonstrators: names {names} collide as strings; expected distinct"
        )
    has_rewards = ("next", "reward") in demos.keys(True)
    if has_rewards and not bool(demos["next", "reward"].ne(0).any()):
        demos = demos.exclude(("next", "reward"))  # all zeros: no reward was recorded
        has_rewards = False
    dset = DemonstrationSet(
        demos=demos,
        n_actions=n_act,
        obs_dim=int(demos["observation"].shape[1]),
        demonstrators=tuple(names),
        reset_seeds=seeds,
        has_rewards=has_rewards,
        env_spec=spec,
        sources=tuple(labels),
    )
    _check_comparable(dset)
    return dset


def _check_comparable(dset: DemonstrationSet) -> None:
    """At least two demonstrators, each with an episode to train on and one to hold out."""
    if dset.n_demonstrators < 2:
        raise DemonstrationError(
            f"demonstrator: the data holds 1 demonstrator ({dset.demonstrators[0]!r}); comparing "
            "demonstrators needs at least 2: give one source per demonstrator, or a "
            "demonstrator_field naming each episode's demonstrator"
        )
    for i, name in enumerate(dset.demonstrators):
        n = len(dset.episodes(i))
        if n < 2:
            raise DemonstrationError(
                f"demonstrator: {name!r} has {n} episode; expected at least 2, one to train on and "
                "one to hold out"
            )


# ---- the split -------------------------------------------------------------------------------


def split_demonstration_set(
    dset: DemonstrationSet, *, seed: int, train_fraction: float = 0.8
) -> DemonstrationSplit:
    """Split whole episodes into training and held-out, per demonstrator, with a seeded permutation.

    Each demonstrator keeps ``max(1, round((1 - train_fraction) * n_episodes))`` episodes out and at
    least one in (:func:`droid_rl.data.split_by_episode`): with 0.8 and 5 episodes, 4 train and 1
    is held out; with 2 episodes, 1 and 1. The same seed gives the same split.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected an integer >= 0, got {seed!r}")
    if (
        isinstance(train_fraction, bool)
        or not isinstance(train_fraction, (int, float))
        or not math.isfinite(train_fraction)
    ):
        raise ConfigError(f"train_fraction: expected a number in (0, 1), got {train_fraction!r}")
    _, heldout = split_by_episode(
        dset.demos, train_fraction=float(train_fraction), min_heldout=1, seed=int(seed)
    )
    held = torch.from_numpy(
        np.isin(dset.demos["episode"].numpy(), np.unique(heldout["episode"].numpy()))
    )
    return DemonstrationSplit(
        train=dset.subset(~held),
        heldout=dset.subset(held),
        seed=int(seed),
        train_fraction=float(train_fraction),
    )
