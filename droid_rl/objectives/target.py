"""Target-network updates for droid-rl's losses (docs/speed.md "Downstream CQL on CartPole").

:class:`ForeachSoftUpdate` is TorchRL's :class:`~torchrl.objectives.SoftUpdate` with its step done
as one ``torch._foreach_lerp_`` over every target parameter. TorchRL's step walks the parameter
TensorDicts and lerps one tensor at a time; for small networks (CartPole's CQL: 14 tensors) that
walk costs more than the arithmetic. Each element gets the same ``lerp`` with the same weight
``1 - eps``, so the targets are bitwise those of ``SoftUpdate`` (tested).
"""

from __future__ import annotations

import torch
from torchrl.objectives import SoftUpdate

__all__ = ["ForeachSoftUpdate"]


class ForeachSoftUpdate(SoftUpdate):
    """:class:`~torchrl.objectives.SoftUpdate` (``tau`` / ``eps`` alike), one fused lerp per step.

    The state dict, the ``init_`` checks and the parameters updated are TorchRL's; only
    :meth:`step` differs.
    """

    def _pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The source and target parameters, paired in TorchRL's order (found once).

        The one place that reads TorchRL's private ``_sources`` / ``_targets``: TorchRL has no
        public view of the pairs an updater steps, and these are exactly them (``init_`` keeps
        only the trainable sources with a target of their own), so that the fused step updates
        the very tensors, in the very order, that ``SoftUpdate.step`` does.
        """
        pairs = self.__dict__.get("_foreach_pairs")
        if pairs is None:
            sources, targets = [], []
            for key, source in self._sources.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                target = self._targets.get(("target_" + key[0], *key[1:]))
                if target.requires_grad:  # TorchRL's guard, checked once rather than every step
                    raise RuntimeError("the target parameter is part of a graph.")
                sources.append(source)
                targets.append(target)
            pairs = self.__dict__["_foreach_pairs"] = (sources, targets)
        return pairs

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError(f"{type(self).__name__} must be initialized (init_()) before step()")
        sources, targets = self._pairs()
        # ``.data`` read at every step, as TorchRL's step does, so that a later move of the loss
        # (``loss.to(dtype or device)`` swaps each parameter's data) is followed
        torch._foreach_lerp_([t.data for t in targets], [s.data for s in sources], 1 - self.eps)
