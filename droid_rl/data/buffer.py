"""TorchRL replay buffers over a fixed set of demonstrations."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from droid_rl.errors import ConfigError

__all__ = ["BalancedSampler", "make_replay_buffer"]


class BalancedSampler(Sampler):
    """Samples with replacement so that every demonstrator is equally likely.

    A transition of demonstrator ``i`` with ``n_i`` transitions is drawn with probability
    ``1 / (N * n_i)``: demonstrators with few demonstrations are not drowned out by prolific ones
    (the Mars planners have very uneven numbers of sols).

    Args:
        demonstrator: ``[T]`` int64 demonstrator ids of the stored transitions, in storage order.
    """

    def __init__(self, demonstrator: torch.Tensor) -> None:
        super().__init__()
        counts = torch.bincount(demonstrator)
        self._weights = (1.0 / counts.to(torch.float64))[demonstrator]

    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        if len(storage) != self._weights.numel():
            raise RuntimeError("BalancedSampler: the storage no longer matches the demonstrator ids")
        # The buffer's generator, which ReplayBuffer.set_rng hands to its storage, sampler and
        # writer alike: TorchRL's own samplers read it as ``self._rng`` too (no public accessor).
        index = torch.multinomial(self._weights, batch_size, replacement=True, generator=self._rng)
        return index, {}

    def _empty(self) -> None:
        pass

    def dumps(self, path: Any) -> None:  # the weights are derived from the data; nothing to save
        pass

    def loads(self, path: Any) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass


def make_replay_buffer(
    demos: TensorDictBase,
    *,
    batch_size: int = 256,
    sampling: str = "uniform",
    seed: int | None = None,
) -> TensorDictReplayBuffer:
    """A :class:`~torchrl.data.TensorDictReplayBuffer` holding ``demos``.

    Args:
        demos: validated demonstrations, batch ``[T]``.
        batch_size: transitions per ``buffer.sample()``.
        sampling: ``"uniform"`` over transitions, or ``"balanced"`` (each demonstrator equally likely,
            see :class:`BalancedSampler`).
        seed: seeds the buffer's own generator, so sampling is reproducible and independent of the
            global torch RNG.
    """
    if sampling not in ("uniform", "balanced"):
        raise ConfigError(f"sampling: expected 'uniform' or 'balanced', got {sampling!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size: expected a positive integer, got {batch_size!r}")
    if not isinstance(demos, TensorDictBase) or demos.batch_dims != 1:
        raise ConfigError(f"demos: expected a validated TensorDict of batch [T] (see make_demonstrations), "
                          f"got {type(demos).__name__}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int,)) or seed < 0):
        raise ConfigError(f"seed: expected an integer >= 0 or None, got {seed!r}")
    sampler = BalancedSampler(demos.get("demonstrator")) if sampling == "balanced" else None
    generator = None
    if seed is not None:
        generator = torch.Generator().manual_seed(int(seed))
    kwargs = {"sampler": sampler} if sampler is not None else {}
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(demos.shape[0]),
        batch_size=batch_size,
        generator=generator,
        **kwargs,
    )
    buffer.extend(demos)
    return buffer
