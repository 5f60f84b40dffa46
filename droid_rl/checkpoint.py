"""Training checkpoints that survive being killed at any moment and load without pickled code.

A checkpoint is one file, ``ckpt-<iteration>.pt`` in a checkpoint folder, laid out as::

    DROID-RL-CHECKPOINT/1\\n                       # magic line
    sha256=<64 hex digits> size=<payload bytes>\\n  # integrity header
    <payload>                                    # torch.save() of a dict of plain data + tensors

The payload holds only tensors, numbers, strings, lists, tuples and dicts (RNG states are stored as
tensors), so it is read with ``torch.load(..., weights_only=True)``: no pickled code is ever run.
Before anything is unpickled the header is checked against the bytes on disk, so a truncated or
bit-flipped file is refused with :class:`~droid_rl.errors.CheckpointError` instead of being loaded
half-way.

Writes are atomic: the file is written under a temporary name in the same folder, flushed and
``fsync``-ed, renamed over its final name with ``os.replace`` and the folder is ``fsync``-ed. A
crash (even ``SIGKILL``) leaves either the old set of checkpoints or the old set plus a complete new
one, never a torn file under a checkpoint name. The previous checkpoint is kept (``keep=2``), so a
checkpoint damaged later (disk, copy, user) still leaves a good one to fall back to:
:meth:`Checkpointer.load_latest` tries the newest first and falls back, with a warning naming the
bad file, to the previous good one.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.validation import check_positive_int

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointWarning",
    "Checkpointer",
    "atomic_write_bytes",
    "capture_rng_state",
    "capture_training_state",
    "check_plain",
    "check_rng_state",
    "load_checkpoint",
    "restore_rng_state",
    "restore_training_state",
    "save_checkpoint",
    "training_run_config",
]

#: Value of the payload's ``"format"`` entry.
CHECKPOINT_FORMAT = "droid-rl-checkpoint/1"
_MAGIC = b"DROID-RL-CHECKPOINT/1\n"
_HEADER = re.compile(rb"sha256=([0-9a-f]{64}) size=([0-9]+)\n")
_NAME = re.compile(r"ckpt-(\d+)\.pt")
_TMP_PREFIX = ".tmp-"


class CheckpointWarning(UserWarning):
    """A checkpoint was skipped (corrupt, truncated, foreign) and an older good one was used."""


# --------------------------------------------------------------------------------------------------
# plain data
# --------------------------------------------------------------------------------------------------


def check_plain(value: Any, name: str = "config") -> Any:
    """Check that ``value`` is plain data that ``torch.load(weights_only=True)`` can read back.

    Allowed: ``None``, ``bool``, ``int``, finite or not ``float``, ``str``, tensors, and lists,
    tuples and dicts (``str`` or ``int`` keys) of those. Anything else (a path, a numpy array, a function, a
    custom object) would either need pickled code to load or fail only at load time, so it is
    refused now.

    Raises:
        ConfigError: naming the offending entry, e.g. ``config['extra']['out']``.
    """
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return value
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_plain(v, f"{name}[{i}]")
        return value
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)) or isinstance(k, bool):
                raise ConfigError(f"{name}: keys must be strings or integers, got {k!r} ({type(k).__name__})")
            check_plain(v, f"{name}[{k!r}]")
        return value
    raise ConfigError(
        f"{name}: expected plain data (numbers, strings, lists, dicts, tensors), got "
        f"{type(value).__name__}; convert it (e.g. str(path), array.tolist()) before saving"
    )


# --------------------------------------------------------------------------------------------------
# atomic files
# --------------------------------------------------------------------------------------------------


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable (POSIX); not possible on every platform / filesystem.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: temp file in the same folder, fsync, ``os.replace``.

    On any failure the temporary file is removed and whatever was at ``path`` before is untouched.

    Raises:
        CheckpointError: ``path`` is a folder or cannot be written.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"path: {path} is a folder; expected a file path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise CheckpointError(f"path: cannot create the folder of {path} ({err})") from err
    tmp = path.with_name(f"{_TMP_PREFIX}{path.name}.{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        raise CheckpointError(f"path: could not write {path} ({type(err).__name__}: {err})") from err
    finally:
        if tmp.exists():
            tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)
    return path


# --------------------------------------------------------------------------------------------------
# checkpoint files
# --------------------------------------------------------------------------------------------------


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Write one checkpoint file (see the module docstring for the layout), atomically.

    Args:
        path: destination file.
        state: plain data and tensors (checked with :func:`check_plain`); ``"format"`` is added.

    Raises:
        ConfigError: ``state`` holds something that is not plain data.
        CheckpointError: the file cannot be written.
    """
    payload = {"format": CHECKPOINT_FORMAT, **state}
    check_plain(payload, "state")
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    header = _MAGIC + b"sha256=%s size=%d\n" % (hashlib.sha256(body).hexdigest().encode(), len(body))
    return atomic_write_bytes(path, header + body)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, verifying it before unpickling.

    Returns:
        The stored dict (tensors on CPU).

    Raises:
        CheckpointError: missing file, not a droid-rl checkpoint, truncated, checksum mismatch,
            or a payload that is not plain data. Nothing is returned half-read.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"path: no checkpoint file at {path}")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"path: cannot read {path} ({err})") from err
    if not raw.startswith(_MAGIC):
        raise CheckpointError(f"path: {path} is not a droid-rl checkpoint (bad magic line)")
    match = _HEADER.match(raw, len(_MAGIC))
    if match is None:
        raise CheckpointError(f"path: {path} has a damaged checkpoint header")
    digest, size = match.group(1).decode(), int(match.group(2))
    body = raw[match.end():]
    if len(body) != size:
        raise CheckpointError(
            f"path: {path} is truncated or padded: payload has {len(body)} bytes, header says {size}"
        )
    if hashlib.sha256(body).hexdigest() != digest:
        raise CheckpointError(f"path: {path} is corrupt: SHA-256 of the payload does not match")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for unreadable or unsafe payloads
        raise CheckpointError(f"path: {path} holds an unreadable payload ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"path: {path} is not a droid-rl checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    return payload


class Checkpointer:
    """A folder of numbered checkpoints: save every ``interval`` iterations, resume from the latest.

    Args:
        directory: the checkpoint folder (created on first save).
        interval: save after every ``interval`` completed iterations (and at the end of training).
        keep: how many of the newest checkpoints to keep (>= 2 keeps a previous good one).

    Files are named ``ckpt-<iteration, 9 digits>.pt``; ``iteration`` counts *completed* steps, so
    resuming from ``ckpt-000000040.pt`` runs step 40 next.
    """

    def __init__(self, directory: str | os.PathLike, *, interval: int = 100, keep: int = 2) -> None:
        interval = check_positive_int("checkpoint_interval", interval)
        keep = check_positive_int("keep", keep)
        if not isinstance(directory, (str, os.PathLike)):
            raise ConfigError(f"checkpoint_dir: expected a folder path, got {type(directory).__name__}")
        self.directory = Path(directory)
        if self.directory.exists() and not self.directory.is_dir():
            raise CheckpointError(f"checkpoint_dir: {self.directory} exists and is not a folder")
        self.interval, self.keep = interval, keep
        #: ``(path, error message)`` of every checkpoint :meth:`load_latest` had to skip.
        self.skipped: list[tuple[Path, str]] = []

    def path_for(self, iteration: int) -> Path:
        """The file of the checkpoint after ``iteration`` completed steps."""
        return self.directory / f"ckpt-{int(iteration):09d}.pt"

    def checkpoints(self) -> list[tuple[int, Path]]:
        """``(iteration, path)`` of the checkpoint files present, oldest first (valid or not)."""
        if not self.directory.is_dir():
            return []
        found = []
        for p in self.directory.iterdir():
            m = _NAME.fullmatch(p.name)
            if m and p.is_file():
                found.append((int(m.group(1)), p))
        return sorted(found)

    def due(self, iteration: int, final: int) -> bool:
        """Whether to save after ``iteration`` completed steps of a run of ``final`` steps."""
        return iteration > 0 and (iteration % self.interval == 0 or iteration == final)

    def save(self, iteration: int, state: Mapping[str, Any]) -> Path:
        """Write the checkpoint of ``iteration`` and prune old ones, keeping the ``keep`` newest.

        Pruning only ever looks at checkpoints at or before ``iteration``: files from beyond it
        can only be ones that failed to load when this run resumed, and are overwritten as the run
        reaches them.
        """
        path = save_checkpoint(self.path_for(iteration), {**state, "iteration": int(iteration)})
        older = [p for it, p in self.checkpoints() if it <= iteration]
        for p in older[: max(len(older) - self.keep, 0)]:
            p.unlink(missing_ok=True)
        # temporary files left by runs killed mid-write (never a file this process is writing)
        mine = f".{os.getpid()}"
        for p in self.directory.iterdir():
            if p.name.startswith(_TMP_PREFIX + "ckpt-") and not p.name.endswith(mine):
                p.unlink(missing_ok=True)
        return path

    def load_latest(self) -> dict[str, Any] | None:
        """The newest checkpoint that verifies, or ``None`` when the folder holds none.

        A checkpoint that fails to verify is skipped with a :class:`CheckpointWarning` (and
        recorded in :attr:`skipped`); the one before it is tried next.

        Raises:
            CheckpointError: there are checkpoint files but none of them verifies (starting over
                silently would throw the run away).
        """
        self.skipped = []
        for _, path in reversed(self.checkpoints()):
            try:
                state = load_checkpoint(path)
                if not isinstance(state.get("iteration"), int):
                    raise CheckpointError(f"path: {path} has no iteration count")
                return state
            except CheckpointError as err:
                self.skipped.append((path, str(err)))
                warnings.warn(f"skipping checkpoint: {err}; trying the previous one", CheckpointWarning, stacklevel=2)
        if self.skipped:
            listing = "; ".join(msg for _, msg in self.skipped)
            raise CheckpointError(f"checkpoint_dir: no valid checkpoint in {self.directory} ({listing})")
        return None


# --------------------------------------------------------------------------------------------------
# RNG states as tensors
# --------------------------------------------------------------------------------------------------


def _generator_of(replay_buffer: Any) -> torch.Generator | None:
    # TorchRL sets a buffer's generator with the public ReplayBuffer.set_rng but has no getter;
    # the attribute set_rng writes is the one place to read it back
    gen = getattr(replay_buffer, "_rng", None)
    return gen if isinstance(gen, torch.Generator) else None


def capture_rng_state(replay_buffer: Any = None) -> dict[str, Any]:
    """Every random state a training step can consume, as tensors (``weights_only``-loadable).

    Captured: torch's global CPU generator (and CUDA's when available), the replay buffer's own
    generator (TorchRL's ``ReplayBuffer._rng``, shared by its storage, sampler and writer through
    ``set_rng``), numpy's and Python's global generators.
    """
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64).copy()),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": {
            "version": int(py_version),
            "internal": torch.tensor(py_internal, dtype=torch.int64),
            "gauss_next": py_gauss,
        },
    }
    if torch.cuda.is_available():
        state["cuda"] = list(torch.cuda.get_rng_state_all())
    gen = _generator_of(replay_buffer)
    if gen is not None:
        state["replay_buffer"] = gen.get_state()
    return state


def check_rng_state(state: Any, replay_buffer: Any = None) -> None:
    """Validate a captured RNG state against this process and buffer *before* restoring anything.

    Raises:
        CheckpointError: a missing or malformed entry, or a buffer generator mismatch.
    """
    if not isinstance(state, dict):
        raise CheckpointError("rng: expected a dict of RNG states")
    torch_state = state.get("torch")
    current = torch.get_rng_state()
    if not isinstance(torch_state, torch.Tensor) or torch_state.dtype != torch.uint8 or torch_state.shape != current.shape:
        raise CheckpointError("rng['torch']: expected torch's uint8 generator state")
    npst = state.get("numpy")
    if not (isinstance(npst, dict) and isinstance(npst.get("keys"), torch.Tensor) and npst["keys"].numel() == 624
            and isinstance(npst.get("pos"), int) and isinstance(npst.get("cached_gaussian"), float)):
        raise CheckpointError("rng['numpy']: expected an MT19937 state (624 keys, pos, gaussian cache)")
    pyst = state.get("python")
    if not (isinstance(pyst, dict) and isinstance(pyst.get("internal"), torch.Tensor) and pyst["internal"].numel() == 625):
        raise CheckpointError("rng['python']: expected Python's random state (625 integers)")
    gen = _generator_of(replay_buffer)
    stored = state.get("replay_buffer")
    if (gen is None) != (stored is None):
        raise CheckpointError(
            "rng['replay_buffer']: the checkpoint and the replay buffer disagree on whether the buffer "
            "has its own generator (build the buffer the same way, e.g. the same make_replay_buffer seed=)"
        )
    if gen is not None and (not isinstance(stored, torch.Tensor) or stored.shape != gen.get_state().shape):
        raise CheckpointError("rng['replay_buffer']: expected the buffer generator's uint8 state")


def restore_rng_state(state: dict[str, Any], replay_buffer: Any = None) -> None:
    """Restore what :func:`capture_rng_state` captured (validated with :func:`check_rng_state`)."""
    check_rng_state(state, replay_buffer)
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    npst = state["numpy"]
    keys = npst["keys"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, npst["pos"], npst["has_gauss"], npst["cached_gaussian"]))
    pyst = state["python"]
    gauss = pyst["gauss_next"]
    random.setstate((pyst["version"], tuple(int(v) for v in pyst["internal"].tolist()), gauss))
    gen = _generator_of(replay_buffer)
    if gen is not None:
        gen.set_state(state["replay_buffer"])


# --------------------------------------------------------------------------------------------------
# a training run's state: what train_offline checkpoints and restores
# --------------------------------------------------------------------------------------------------


def training_run_config(loss_module: nn.Module, optimizer: torch.optim.Optimizer,
                        config: dict | None, training: Mapping[str, Any] | None = None
                        ) -> dict[str, Any]:
    """What must not change between a training run and its resumption (compared on resume): the
    loss and optimiser types, the optimiser's hyperparameters, the loss's ``build_config``, the
    user's ``config`` and ``training`` (a ``TrainingConfig.to_dict()``), as plain lists/dicts.

    Raises:
        ConfigError: something in it is not plain data.
    """
    groups = [{k: v for k, v in g.items() if k != "params"}
              for g in optimizer.state_dict()["param_groups"]]
    run = {
        "loss": type(loss_module).__name__,
        "optimizer": type(optimizer).__name__,
        "param_groups": groups,
        "build": getattr(loss_module, "build_config", None),
        "user": config,
    }
    if training is not None:  # only then: checkpoints of runs without it still resume
        # all but the length: a run may be resumed to go on for longer (checked on restore)
        run["training"] = {k: v for k, v in training.items() if k != "iterations"}
    check_plain(run, "config")
    # tuples come back from torch.load as tuples and from JSON-ish configs as lists: compare as
    # lists
    return _listify(run)


def _listify(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [_listify(v) for v in value]
    if isinstance(value, dict):
        return {k: _listify(v) for k, v in value.items()}
    return value


def _first_difference(a: Any, b: Any, where: str = "") -> tuple[str, Any, Any]:
    """The first place where two nested configs differ: ``(path, a's value, b's value)``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if a.get(k, "<missing>") != b.get(k, "<missing>"):
                return _first_difference(a.get(k, "<missing>"), b.get(k, "<missing>"),
                                         f"{where}[{k!r}]")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{where}[{i}]")
    return where, a, b


def _state_objects_dicts(state_objects: dict[str, Any]) -> dict[str, Any]:
    return {name: obj.state_dict() for name, obj in state_objects.items()}


def capture_training_state(history: list, loss_module: nn.Module,
                           optimizer: torch.optim.Optimizer, replay_buffer: Any,
                           state_objects: dict[str, Any], run_config: dict) -> dict[str, Any]:
    """A training run's whole state, as :meth:`Checkpointer.save` stores it: the run's config
    (:func:`training_run_config`), the loss module's and the optimiser's state dicts, every RNG
    state, the ``state_objects``' state dicts and the logged ``history``."""
    return {
        "config": run_config,
        "model": loss_module.state_dict(),
        "optimizer": optimizer.state_dict(),
        "rng": capture_rng_state(replay_buffer),
        "state_objects": _state_objects_dicts(state_objects),
        "history": history,
    }


def _check_state_dict(name: str, stored: Any, current: dict[str, torch.Tensor]) -> None:
    if not isinstance(stored, dict):
        raise CheckpointError(f"{name}: expected a state dict")
    if set(stored) != set(current):
        missing, extra = sorted(set(current) - set(stored)), sorted(set(stored) - set(current))
        raise CheckpointError(f"{name}: keys differ from the module's (missing {missing[:5]}, "
                              f"unexpected {extra[:5]})")
    for k, v in current.items():
        s = stored[k]
        if not isinstance(s, torch.Tensor) or s.shape != v.shape or s.dtype != v.dtype:
            got = (f"{type(s).__name__} {tuple(s.shape)} {s.dtype}"
                   if isinstance(s, torch.Tensor) else type(s).__name__)
            raise CheckpointError(f"{name}[{k!r}]: expected {tuple(v.shape)} {v.dtype}, got {got}")


def _check_optimizer_state(stored: Any, optimizer: torch.optim.Optimizer) -> None:
    current = optimizer.state_dict()
    if (not isinstance(stored, dict) or not isinstance(stored.get("param_groups"), list)
            or not isinstance(stored.get("state"), dict)):
        raise CheckpointError("optimizer: expected an optimiser state dict")
    if ([len(g.get("params", [])) for g in stored["param_groups"]]
            != [len(g["params"]) for g in current["param_groups"]]):
        raise CheckpointError("optimizer: parameter groups differ from the optimiser's")
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for idx, st in stored["state"].items():
        if not isinstance(idx, int) or not 0 <= idx < len(params) or not isinstance(st, dict):
            raise CheckpointError(
                f"optimizer['state'][{idx!r}]: not a state of this optimiser's parameters")
        for key, v in st.items():
            if isinstance(v, torch.Tensor) and v.ndim > 0 and v.shape != params[idx].shape:
                raise CheckpointError(f"optimizer['state'][{idx}][{key!r}]: shape "
                                      f"{tuple(v.shape)}, expected {tuple(params[idx].shape)}")


def restore_training_state(state: dict[str, Any], loss_module: nn.Module,
                           optimizer: torch.optim.Optimizer, replay_buffer: Any,
                           state_objects: dict[str, Any], run_config: dict,
                           iterations: int) -> tuple[int, list]:
    """Validate everything in a loaded checkpoint (:func:`capture_training_state`'s dict), then
    restore it into the run's objects; never restores half of it.

    Returns:
        ``(iteration, history)``: the step to go on from and the history logged so far.

    Raises:
        CheckpointError: a checkpoint of another run configuration, past ``iterations``, or whose
            tensors, optimiser state, RNG states or state objects do not fit this run's.
    """
    stored_config = state.get("config")
    if stored_config != run_config:
        where, was, now = _first_difference(stored_config, run_config)
        raise CheckpointError(
            f"config: the checkpoint was written by a run with a different configuration (at "
            f"config{where}: stored {was!r}, now {now!r}); resume with the same settings or use "
            "another checkpoint_dir"
        )
    iteration = state["iteration"]
    if not 0 <= iteration <= iterations:
        raise CheckpointError(f"iterations: the checkpoint is at iteration {iteration}, past "
                              f"iterations={iterations}")
    _check_state_dict("model", state.get("model"), loss_module.state_dict())
    _check_optimizer_state(state.get("optimizer"), optimizer)
    check_rng_state(state.get("rng"), replay_buffer)
    stored_objects = state.get("state_objects")
    if not isinstance(stored_objects, dict) or set(stored_objects) != set(state_objects):
        raise CheckpointError(f"state_objects: the checkpoint holds {sorted(stored_objects or {})}, "
                              f"this run has {sorted(state_objects)}")
    history = state.get("history")
    if not isinstance(history, list) or not all(isinstance(r, dict) for r in history):
        raise CheckpointError("history: expected a list of logged rows")

    # Everything checked; keep a copy so that an unexpected failure mid-restore rolls back.
    backup_model = {k: v.clone() for k, v in loss_module.state_dict().items()}
    backup_optim = optimizer.state_dict()
    try:
        loss_module.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        for name, obj in state_objects.items():
            obj.load_state_dict(stored_objects[name])
        restore_rng_state(state["rng"], replay_buffer)
    except Exception as err:
        loss_module.load_state_dict(backup_model)
        optimizer.load_state_dict(backup_optim)
        raise CheckpointError(
            f"checkpoint: could not be restored ({type(err).__name__}: {err})") from err
    return iteration, history
