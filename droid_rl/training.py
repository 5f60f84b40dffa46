"""Offline training: a plain loop, a TorchRL ``Trainer`` adapter, loggers and saved models.

Nothing here queries an environment: every batch comes from a replay buffer of demonstrations.
"""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from droid_rl.checkpoint import (
    Checkpointer,
    atomic_write_bytes,
    capture_rng_state,
    check_plain,
    check_rng_state,
    restore_rng_state,
)
from droid_rl.data.buffer import make_replay_buffer
from droid_rl.errors import CheckpointError, ConfigError
from droid_rl.validation import (
    check_choice,
    check_int,
    check_number,
    check_positive_int,
    move_to_device,
)

__all__ = [
    "OfflineCollector",
    "TrainingConfig",
    "load_model",
    "make_logger",
    "make_offline_trainer",
    "save_model",
    "total_loss",
    "train_offline",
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


def _run_config(loss_module: nn.Module, optimizer: torch.optim.Optimizer, config: dict | None,
                training: TrainingConfig | None = None) -> dict[str, Any]:
    """What must not change between a run and its resumption (compared on resume)."""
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
        run["training"] = {k: v for k, v in training.to_dict().items() if k != "iterations"}
    check_plain(run, "config")
    # tuples come back from torch.load as tuples and from JSON-ish configs as lists: compare as lists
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
                return _first_difference(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{where}[{k!r}]")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{where}[{i}]")
    return where, a, b


def _state_objects_dicts(state_objects: dict[str, Any]) -> dict[str, Any]:
    return {name: obj.state_dict() for name, obj in state_objects.items()}


def _capture(iteration_history: list, loss_module: nn.Module, optimizer: torch.optim.Optimizer,
             replay_buffer: Any, state_objects: dict[str, Any], run_config: dict) -> dict[str, Any]:
    return {
        "config": run_config,
        "model": loss_module.state_dict(),
        "optimizer": optimizer.state_dict(),
        "rng": capture_rng_state(replay_buffer),
        "state_objects": _state_objects_dicts(state_objects),
        "history": iteration_history,
    }


def _check_state_dict(name: str, stored: Any, current: dict[str, torch.Tensor]) -> None:
    if not isinstance(stored, dict):
        raise CheckpointError(f"{name}: expected a state dict")
    if set(stored) != set(current):
        missing, extra = sorted(set(current) - set(stored)), sorted(set(stored) - set(current))
        raise CheckpointError(f"{name}: keys differ from the module's (missing {missing[:5]}, unexpected {extra[:5]})")
    for k, v in current.items():
        s = stored[k]
        if not isinstance(s, torch.Tensor) or s.shape != v.shape or s.dtype != v.dtype:
            got = f"{type(s).__name__} {tuple(s.shape)} {s.dtype}" if isinstance(s, torch.Tensor) else type(s).__name__
            raise CheckpointError(f"{name}[{k!r}]: expected {tuple(v.shape)} {v.dtype}, got {got}")


def _check_optimizer_state(stored: Any, optimizer: torch.optim.Optimizer) -> None:
    current = optimizer.state_dict()
    if not isinstance(stored, dict) or not isinstance(stored.get("param_groups"), list) or not isinstance(stored.get("state"), dict):
        raise CheckpointError("optimizer: expected an optimiser state dict")
    if [len(g.get("params", [])) for g in stored["param_groups"]] != [len(g["params"]) for g in current["param_groups"]]:
        raise CheckpointError("optimizer: parameter groups differ from the optimiser's")
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for idx, st in stored["state"].items():
        if not isinstance(idx, int) or not 0 <= idx < len(params) or not isinstance(st, dict):
            raise CheckpointError(f"optimizer['state'][{idx!r}]: not a state of this optimiser's parameters")
        for key, v in st.items():
            if isinstance(v, torch.Tensor) and v.ndim > 0 and v.shape != params[idx].shape:
                raise CheckpointError(f"optimizer['state'][{idx}][{key!r}]: shape {tuple(v.shape)}, expected {tuple(params[idx].shape)}")


def _restore(state: dict[str, Any], loss_module: nn.Module, optimizer: torch.optim.Optimizer, replay_buffer: Any,
             state_objects: dict[str, Any], run_config: dict, iterations: int) -> tuple[int, list]:
    """Validate everything in a loaded checkpoint, then restore it; never restores half of it."""
    stored_config = state.get("config")
    if stored_config != run_config:
        where, was, now = _first_difference(stored_config, run_config)
        raise CheckpointError(
            f"config: the checkpoint was written by a run with a different configuration (at config{where}: "
            f"stored {was!r}, now {now!r}); resume with the same settings or use another checkpoint_dir"
        )
    iteration = state["iteration"]
    if not 0 <= iteration <= iterations:
        raise CheckpointError(f"iterations: the checkpoint is at iteration {iteration}, past iterations={iterations}")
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
        raise CheckpointError(f"checkpoint: could not be restored ({type(err).__name__}: {err})") from err
    return iteration, history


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
        run_config = _run_config(loss_module, optimizer, config, training if explicit else None)
        if resume:
            state = checkpointer.load_latest()
            if state is not None:
                start, history = _restore(state, loss_module, optimizer, replay_buffer, state_objects,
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
            checkpointer.save(step + 1, _capture(history, loss_module, optimizer, replay_buffer, state_objects,
                                                 run_config))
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

    iterations = check_positive_int("iterations", iterations)
    if not hasattr(replay_buffer, "sample"):
        raise ConfigError(f"replay_buffer: expected an object with sample(), got {type(replay_buffer).__name__}")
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
