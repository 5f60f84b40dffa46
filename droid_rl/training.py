"""Offline training: a plain loop, a TorchRL ``Trainer`` adapter, loggers and saved models.

Nothing here queries an environment: every batch comes from a replay buffer of demonstrations.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from droid_rl.errors import CheckpointError, ConfigError

__all__ = [
    "total_loss",
    "train_offline",
    "OfflineCollector",
    "make_offline_trainer",
    "make_logger",
    "save_model",
    "load_model",
]


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of the ``loss_*`` entries, as TorchRL's trainers do."""
    return sum(v for k, v in losses.items() if isinstance(k, str) and k.startswith("loss_"))


def make_logger(kind: str | None = "csv", *, log_dir: str | os.PathLike = "runs", exp_name: str = "droid"):
    """A TorchRL logger that needs no account.

    Args:
        kind: ``"csv"`` (default), ``"wandb"`` (offline unless ``WANDB_MODE`` says otherwise;
            needs the ``wandb`` extra) or ``None`` / ``"none"`` for no logging.
        log_dir: folder for the logs.
        exp_name: experiment (run) name.
    """
    if kind in (None, "none"):
        return None
    if kind == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    if kind == "wandb":
        try:
            import wandb  # noqa: F401
        except ImportError as err:
            raise ConfigError("logger: 'wandb' needs the wandb extra (pip install 'droid-rl[wandb]')") from err
        from torchrl.record.loggers import WandbLogger

        offline = os.environ.get("WANDB_MODE", "offline") in ("offline", "disabled", "dryrun")
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        return WandbLogger(exp_name=exp_name, offline=offline, save_dir=str(log_dir), project="droid-rl")
    raise ConfigError(f"logger: expected 'csv', 'wandb' or 'none', got {kind!r}")


def train_offline(
    loss_module: nn.Module,
    replay_buffer: Any,
    *,
    iterations: int = 1000,
    lr: float = 1e-4,
    optimizer: torch.optim.Optimizer | None = None,
    logger: Any | None = None,
    log_interval: int = 50,
    progress: bool = True,
    desc: str = "train",
    callback: Callable[[int, TensorDictBase], None] | None = None,
) -> list[dict[str, float]]:
    """Train ``loss_module`` on batches sampled from ``replay_buffer`` (supplement Table 1 defaults).

    Args:
        loss_module: a TorchRL loss returning ``loss_*`` entries (summed) and diagnostics.
        replay_buffer: anything with ``sample()`` returning a TensorDict batch.
        iterations: optimisation steps (Table 1: 1000).
        lr: Adam learning rate (Table 1: 1e-4); ignored when ``optimizer`` is given.
        optimizer: an optimiser over ``loss_module``'s parameters (default Adam).
        logger: a TorchRL logger (see :func:`make_logger`), or ``None``.
        log_interval: log every this many steps.
        progress: show a tqdm progress bar.
        desc: progress-bar label (also the logger's scalar prefix).
        callback: called as ``callback(step, losses)`` after every step (e.g. target updates).

    Returns:
        The logged history: one ``{"step": .., "loss": .., <entries>}`` dict per logging step.
    """
    if not isinstance(iterations, int) or iterations < 0:
        raise ConfigError(f"iterations: expected an integer >= 0, got {iterations!r}")
    if optimizer is None:
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=lr)
    history: list[dict[str, float]] = []
    bar = tqdm(range(iterations), desc=desc, disable=not progress, leave=False)
    for step in bar:
        batch = replay_buffer.sample()
        losses = loss_module(batch)
        loss = total_loss(losses)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if callback is not None:
            callback(step, losses)
        if step % log_interval == 0 or step == iterations - 1:
            row = {"step": step, "loss": float(loss.detach())}
            row.update({k: float(v.detach()) for k, v in losses.items() if v.numel() == 1})
            history.append(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}")
            if logger is not None:
                for k, v in row.items():
                    if k != "step":
                        logger.log_scalar(f"{desc}/{k}", v, step=step)
    return history


class OfflineCollector:
    """Stands in for a data collector so :class:`torchrl.trainers.Trainer` runs offline.

    It yields ``n_batches`` placeholder batches of one frame each; the trainer's
    ``process_optim_batch`` hook then replaces each with a sample of the replay buffer
    (see :func:`make_offline_trainer`). No environment is ever stepped.
    """

    init_random_frames = 0

    def __init__(self, n_batches: int) -> None:
        self.n_batches = int(n_batches)

    def __iter__(self):
        for _ in range(self.n_batches):
            yield TensorDict({}, batch_size=[1])

    def __len__(self) -> int:
        return self.n_batches

    def update_policy_weights_(self, *args, **kwargs) -> None:
        pass

    def shutdown(self) -> None:
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        pass


def make_offline_trainer(
    loss_module: nn.Module,
    replay_buffer: Any,
    *,
    iterations: int = 1000,
    lr: float = 1e-4,
    logger: Any | None = None,
    progress: bool = False,
):
    """A :class:`torchrl.trainers.Trainer` that trains ``loss_module`` on ``replay_buffer`` offline.

    One optimisation step per placeholder batch of :class:`OfflineCollector`, each on a fresh
    sample of the buffer; losses are summed over the ``loss_*`` entries by the trainer itself.
    """
    from torchrl.trainers import Trainer

    trainer = Trainer(
        collector=OfflineCollector(iterations),
        total_frames=iterations,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=loss_module,
        optimizer=torch.optim.Adam(loss_module.parameters(), lr=lr),
        logger=logger,
        clip_grad_norm=False,
        progress_bar=progress,
        save_trainer_interval=iterations + 1,
        log_interval=max(iterations, 1),
    )
    trainer.register_op("process_optim_batch", lambda _batch: replay_buffer.sample())
    return trainer


_MODEL_FORMAT = "droid-rl-model/1"


def save_model(path: str | os.PathLike, loss_module: nn.Module, config: dict[str, Any]) -> Path:
    """Save a model's weights and the plain config needed to rebuild it.

    The file holds only tensors, numbers, strings, lists and dicts, so it loads with
    ``torch.load(path, weights_only=True)``. It is written to a temporary file and renamed, so a
    crash never leaves a truncated model at ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": _MODEL_FORMAT, "config": config, "state_dict": loss_module.state_dict()}
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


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
    return payload["config"], payload["state_dict"]
