"""Saving and loading demonstrations as TensorDict memory-mapped folders (no pickle)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from tensordict import TensorDict, TensorDictBase

from droid_rl.data.demonstrations import make_demonstrations
from droid_rl.errors import DemonstrationError

__all__ = ["load_demonstrations", "save_demonstrations"]

_META = "droid_rl.json"
_FORMAT = "droid-rl-demonstrations/1"


def save_demonstrations(
    demos: TensorDictBase,
    path: str | os.PathLike,
    *,
    n_actions: int,
    overwrite: bool = False,
    metadata: dict | None = None,
) -> Path:
    """Write validated demonstrations to the folder ``path``.

    The folder is written next to its destination and renamed into place, so an interrupted save
    never leaves a half-written set where a good one was. An existing folder is replaced only with
    ``overwrite=True``.

    Args:
        demos: demonstrations, batch ``[T]`` (validated again here).
        path: destination folder.
        n_actions: size of the action set, stored with the data.
        overwrite: replace an existing folder.
        metadata: extra JSON-serialisable information to keep beside the data (e.g. generator seed).
    """
    path = Path(path)
    demos = make_demonstrations(demos, n_actions=n_actions)
    if path.exists() and not overwrite:
        raise DemonstrationError(f"path: {path} already exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        demos.memmap(tmp / "data")
        meta = {"format": _FORMAT, "n_actions": int(n_actions), "metadata": metadata or {},
                "files": _digests(tmp / "data")}
        (tmp / _META).write_text(json.dumps(meta, indent=1))
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def _digests(folder: Path) -> dict[str, list]:
    """``relative path -> [size in bytes, sha256]`` of every file under ``folder``."""
    out = {}
    for f in sorted(p for p in folder.rglob("*") if p.is_file()):
        h = hashlib.sha256()
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        out[f.relative_to(folder).as_posix()] = [f.stat().st_size, h.hexdigest()]
    return out


def load_demonstrations(path: str | os.PathLike) -> tuple[TensorDict, dict]:
    """Load (and validate) a folder written by :func:`save_demonstrations`.

    Returns:
        ``(demos, meta)``: the demonstrations in memory and the stored metadata
        (``meta["n_actions"]``, ``meta["metadata"]``).
    """
    path = Path(path)
    meta_file = path / _META
    if not meta_file.is_file():
        raise DemonstrationError(f"path: {path} is not a droid-rl demonstration folder (no {_META})")
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DemonstrationError(f"path: {meta_file} is not valid JSON") from err
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise DemonstrationError(f"path: {meta_file} has format {found!r}, expected {_FORMAT!r}")
    n_actions = meta.get("n_actions")
    if not isinstance(n_actions, int) or isinstance(n_actions, bool) or n_actions < 1:
        raise DemonstrationError(f"n_actions: {meta_file} must give a positive integer n_actions, got {n_actions!r}")
    # Check every file before tensordict opens it: a truncated memmap would otherwise be padded
    # with zeros (on disk) and load as plausible-looking data.
    expected = meta.get("files")
    if not isinstance(expected, dict) or not (path / "data").is_dir():
        raise DemonstrationError(f"path: {path} has no file manifest or data folder; not a complete save")
    found = _digests(path / "data")
    if found != expected:
        bad = sorted(k for k in set(found) | set(expected) if found.get(k) != expected.get(k))
        raise DemonstrationError(f"path: {path} is damaged: files {bad} are missing, changed or truncated")
    try:
        td = TensorDict.load_memmap(path / "data")
    except Exception as err:  # tensordict raises a variety of errors on damaged folders
        raise DemonstrationError(f"path: {path / 'data'} could not be read ({err})") from err
    demos = make_demonstrations(td.to_tensordict(), n_actions=n_actions)
    return demos, meta
