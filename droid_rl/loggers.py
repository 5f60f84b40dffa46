"""Training loggers: TorchRL's CSV and W&B loggers, made from one name."""

from __future__ import annotations

import os
from pathlib import Path

from droid_rl.errors import ConfigError

__all__ = ["make_logger"]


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
