"""Offline training: the loop (:func:`train_offline`) and its settings (:class:`TrainingConfig`).

Nothing here queries an environment: every batch comes from a replay buffer of demonstrations.
Beside it: checkpoints and their restore (:mod:`droid_rl.checkpoint`), the TorchRL ``Trainer``
adapter (:mod:`droid_rl.trainer`), the loggers (:mod:`droid_rl.loggers`; :func:`make_logger` is
importable from here too) and the model file (:mod:`droid_rl.model_file`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from droid_rl.checkpoint import (
    Checkpointer,
    capture_training_state,
    restore_training_state,
    training_run_config,
)
from droid_rl.data.buffer import make_replay_buffer
from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.loggers import make_logger
from droid_rl.validation import (
    check_choice,
    check_int,
    check_number,
    check_positive_int,
    move_to_device,
    removed_keywords,
)

__all__ = ["TrainingConfig", "make_logger", "total_loss", "train_offline"]


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """Sum of the ``loss_*`` entries, as TorchRL's trainers do."""
    return sum(v for k, v in losses.items() if isinstance(k, str) and k.startswith("loss_"))


#: How a replay buffer draws its batches (:func:`droid_rl.data.make_replay_buffer`).
SAMPLINGS = ("uniform", "balanced")


@dataclass(frozen=True)
class TrainingConfig:
    """How a method is trained: the optimiser's settings and how batches are drawn.

    Validated at construction (a :class:`~droid_rl.errors.ConfigError` names the field); frozen,
    so a variant is ``dataclasses.replace(config, lr=1e-3)``.

    Attributes:
        iterations: optimisation steps (Table 1: 1000).
        lr: Adam learning rate (Table 1: 1e-4).
        batch_size: transitions per step.
        sampling: ``"uniform"`` over transitions, or ``"balanced"`` (each demonstrator equally
            likely), see :func:`droid_rl.data.make_replay_buffer`.
        seed: seeds the replay buffer's own generator (``None``: the global torch RNG).
    """

    iterations: int = 1000
    lr: float = 1e-4
    batch_size: int = 256
    sampling: str = "uniform"
    seed: int | None = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "iterations", check_int("iterations", self.iterations, minimum=0))
        object.__setattr__(self, "lr", check_number("lr", self.lr, minimum=0.0, min_open=True))
        object.__setattr__(self, "batch_size", check_positive_int("batch_size", self.batch_size))
        check_choice("sampling", self.sampling, SAMPLINGS)
        if self.seed is not None:
            object.__setattr__(self, "seed", check_int("seed", self.seed, minimum=0))

    def to_dict(self) -> dict[str, Any]:
        """Plain data; ``TrainingConfig(**d)`` gives back an equal config."""
        return dataclasses.asdict(self)

    def replay_buffer(self, demonstrations: TensorDictBase):
        """A replay buffer over ``demonstrations`` drawing ``batch_size`` transitions by
        ``sampling``, seeded with ``seed`` (:func:`droid_rl.data.make_replay_buffer`)."""
        return make_replay_buffer(demonstrations, batch_size=self.batch_size,
                                  sampling=self.sampling, seed=self.seed)


# removed in 5e44a4a: the settings have one place, the TrainingConfig
@removed_keywords(iterations="training=TrainingConfig(iterations=...)",
                  lr="training=TrainingConfig(lr=...)")
def train_offline(
    loss_module: nn.Module,
    replay_buffer: Any,
    *,
    training: TrainingConfig | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    logger: Any | None = None,
    log_interval: int = 50,
    progress: bool = True,
    desc: str = "train",
    callback: Callable[[int, TensorDictBase], None] | None = None,
    checkpoint_dir: str | os.PathLike | Checkpointer | None = None,
    checkpoint_interval: int = 100,
    resume: bool = True,
    config: dict[str, Any] | None = None,
    state_objects: dict[str, Any] | None = None,
    device: torch.device | str | None = None,
) -> list[dict[str, float]]:
    """Train ``loss_module`` on batches sampled from ``replay_buffer`` (supplement Table 1 defaults).

    Args:
        loss_module: a TorchRL loss returning ``loss_*`` entries (summed) and diagnostics.
        replay_buffer: anything with ``sample()`` returning a TensorDict batch, or validated
            demonstrations (a TensorDict, see :func:`~droid_rl.data.make_demonstrations`), drawn
            from by ``training.replay_buffer``.
        training: a :class:`TrainingConfig`, the one place the training settings are given:
            iterations, lr (ignored when ``optimizer`` is given) and, for demonstrations given as
            ``replay_buffer``, the batch size, sampling and seed (a ready buffer has its own; its
            batch size must then be the config's). Default: ``TrainingConfig()``, i.e. Table 1.
        optimizer: an optimiser over ``loss_module``'s parameters (default Adam with
            ``training.lr``).
        logger: a TorchRL logger (see :func:`make_logger`), or ``None``.
        log_interval: log every this many steps.
        progress: show a tqdm progress bar.
        desc: progress-bar label (also the logger's scalar prefix).
        callback: called as ``callback(step, losses)`` after every step (e.g. target updates).
        checkpoint_dir: a folder (or a :class:`~droid_rl.checkpoint.Checkpointer`) to checkpoint
            into; ``None`` (default) for no checkpoints. A checkpoint holds the loss module's
            state dict (target parameters included), the optimiser state, every RNG state (torch,
            the replay buffer's own generator, numpy, Python), the iteration, the logged history,
            ``state_objects`` and the run configuration; see ``docs/reliability.md``.
        checkpoint_interval: checkpoint after every this many completed steps, and at the end.
        resume: continue from the latest valid checkpoint in ``checkpoint_dir`` (a corrupt latest
            one is skipped with a warning for the previous good one). ``False`` requires a folder
            without checkpoints, so that no earlier run is overwritten.
        config: plain data describing the run (method, seed, data ...): stored in each checkpoint
            and required to be equal on resume, with the optimiser's hyperparameters and the
            loss's ``build_config``.
        state_objects: extra objects with ``state_dict()`` / ``load_state_dict()`` whose state
            is checkpointed with the rest, e.g. ``{"target_updater": SoftUpdate(...)}``.
        device: where to train: the loss module is moved there and every batch is copied there
            (the replay buffer stays where it is, e.g. in CPU memory). ``None`` (default): where
            the loss module's parameters already are (the CPU unless moved). Pass the device
            before building ``optimizer`` yourself, or build the optimiser after moving.

    Returns:
        The logged history: one ``{"step": .., "loss": .., <entries>}`` dict per logging step
        (for a resumed run, the whole run's history, as if it had never stopped).

    Raises:
        ConfigError: a bad argument (named in the message).
        CheckpointError: checkpoints that exist but none verifies, a checkpoint of a different
            run configuration, or existing checkpoints with ``resume=False``.
    """
    explicit = training is not None  # a ready buffer must then draw the config's batch size
    if training is None:
        training = TrainingConfig()
    elif not isinstance(training, TrainingConfig):
        raise ConfigError(f"training: expected a TrainingConfig, got {type(training).__name__}")
    iterations = training.iterations
    if not isinstance(loss_module, nn.Module):
        raise ConfigError("loss_module: expected a torch.nn.Module (a TorchRL loss), got "
                          f"{type(loss_module).__name__}")
    if isinstance(replay_buffer, TensorDictBase):
        replay_buffer = training.replay_buffer(replay_buffer)
    elif explicit and getattr(replay_buffer, "batch_size", None) not in (
            None, training.batch_size):
        raise ConfigError(f"training.batch_size: {training.batch_size}, but the replay buffer draws "
                          f"{replay_buffer.batch_size}; pass the demonstrations instead of a buffer")
    if device is not None:
        device = move_to_device(loss_module, device)
    else:
        device = next((p.device for p in loss_module.parameters()), torch.device("cpu"))
    if not callable(getattr(replay_buffer, "sample", None)):
        raise ConfigError(f"replay_buffer: expected an object with sample() (see make_replay_buffer), "
                          f"got {type(replay_buffer).__name__}")
    check_positive_int("log_interval", log_interval)
    if callback is not None and not callable(callback):
        raise ConfigError(f"callback: expected a callable (step, losses), got {type(callback).__name__}")
    if optimizer is None:
        params = list(loss_module.parameters())
        if not params:
            raise ConfigError("loss_module: has no trainable parameters")
        optimizer = torch.optim.Adam(params, lr=training.lr)
    elif not isinstance(optimizer, torch.optim.Optimizer):
        raise ConfigError(f"optimizer: expected a torch.optim.Optimizer, got {type(optimizer).__name__}")
    state_objects = dict(state_objects or {})
    for name, obj in state_objects.items():
        if not (callable(getattr(obj, "state_dict", None)) and callable(getattr(obj, "load_state_dict", None))):
            raise ConfigError(f"state_objects[{name!r}]: expected an object with state_dict() and load_state_dict()")

    history: list[dict[str, float]] = []
    start = 0
    checkpointer = None
    run_config: dict[str, Any] = {}
    if checkpoint_dir is not None:
        if isinstance(checkpoint_dir, Checkpointer):
            checkpointer = checkpoint_dir
        else:
            interval = check_positive_int("checkpoint_interval", checkpoint_interval)
            checkpointer = Checkpointer(checkpoint_dir, interval=interval)
        run_config = training_run_config(loss_module, optimizer, config,
                                         training.to_dict() if explicit else None)
        if resume:
            state = checkpointer.load_latest()
            if state is not None:
                start, history = restore_training_state(state, loss_module, optimizer, replay_buffer, state_objects,
                                          run_config, iterations)
        elif checkpointer.checkpoints():
            raise CheckpointError(
                f"checkpoint_dir: {checkpointer.directory} already holds checkpoints; pass resume=True to continue "
                "that run, or use an empty folder (nothing is overwritten)"
            )

    bar = tqdm(range(start, iterations), desc=desc, disable=not progress, leave=False, initial=start, total=iterations)
    for step in bar:
        batch = replay_buffer.sample()
        # CPU buffers give CPU batches (device None): copy only to another device
        if device.type != "cpu" or (batch.device is not None and batch.device != device):
            batch = batch.to(device, non_blocking=True)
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
        if checkpointer is not None and checkpointer.due(step + 1, iterations):
            checkpointer.save(step + 1, capture_training_state(history, loss_module, optimizer, replay_buffer, state_objects,
                                                 run_config))
    return history
