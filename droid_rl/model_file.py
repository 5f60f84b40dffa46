"""The model file: a trained model's weights and the plain config that rebuilds it.

One ``torch.save`` payload ``{"format": "droid-rl-model/1", "config": ..., "state_dict": ...}``
holding only tensors, numbers, strings, lists and dicts, so it loads with ``weights_only=True``
(no pickled code runs). :func:`droid_rl.methods.save_method` / ``load_method`` write and read the
methods' files through it.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from droid_rl.checkpoint import atomic_write_bytes, check_plain
from droid_rl.errors import CheckpointError, ConfigError

__all__ = ["load_model", "save_model"]

_MODEL_FORMAT = "droid-rl-model/1"


def save_model(path: str | os.PathLike, loss_module: nn.Module, config: dict[str, Any]) -> Path:
    """Save a model's weights and the plain config needed to rebuild it.

    The file holds only tensors, numbers, strings, lists and dicts, so it loads with
    ``torch.load(path, weights_only=True)``. It is written to a temporary file, fsync-ed and renamed,
    so a crash never leaves a truncated model at ``path``, and a save that fails (bad config, bad
    path, full disk) leaves the file already at ``path`` untouched.

    Raises:
        ConfigError: ``config`` is not a dict of plain data (the message names the entry), or
            ``loss_module`` is not a module.
        CheckpointError: ``path`` is a folder or cannot be written.
    """
    if not isinstance(loss_module, nn.Module):
        raise ConfigError(f"loss_module: expected a torch.nn.Module, got {type(loss_module).__name__}")
    if not isinstance(config, dict):
        raise ConfigError(f"config: expected a dict of plain data, got {type(config).__name__}")
    check_plain(config, "config")
    payload = {"format": _MODEL_FORMAT, "config": config, "state_dict": loss_module.state_dict()}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_model(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Read a file written by :func:`save_model` without executing pickled code.

    Returns:
        ``(config, state_dict)``.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"path: no model file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt or unsafe files
        raise CheckpointError(f"path: {path} is not a readable droid-rl model ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != _MODEL_FORMAT:
        raise CheckpointError(f"path: {path} is not a droid-rl model (expected format {_MODEL_FORMAT!r})")
    config, state_dict = payload.get("config"), payload.get("state_dict")
    if not isinstance(config, dict) or not isinstance(state_dict, dict) or not all(
        isinstance(v, torch.Tensor) for v in state_dict.values()
    ):
        raise CheckpointError(f"path: {path} is a damaged droid-rl model (config or state_dict missing)")
    return config, state_dict
