"""The TorchRL :class:`~torchrl.trainers.Trainer` run offline: the same losses, trained by TorchRL's
own training loop instead of :func:`droid_rl.training.train_offline`.

The Trainer expects a data collector; :class:`OfflineCollector` stands in for one and no
environment is ever stepped: every optimisation batch is a sample of the replay buffer.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from droid_rl.errors import ConfigError
from droid_rl.validation import check_positive_int

__all__ = ["OfflineCollector", "make_offline_trainer"]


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
