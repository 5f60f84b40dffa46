"""An MLP with stacked weights for ``E`` members, evaluated in one batched computation.

Each sample of a batch is routed to its own member (its demonstrator) without a Python loop over
members, in one of two ways, both costing about the arithmetic of a single MLP whatever ``E`` is:

- *grouped* (few rows per sample, e.g. CartPole's one observation): samples are sorted by member
  into a zero-padded ``[E, capacity, in]`` block and every layer is one ``torch.baddbmm`` against
  the stacked ``[E, in, out]`` weights. Weights are read once; the padding costs at most the
  imbalance of the batch.
- *gathered* (many rows per sample, e.g. Mars' 4096 per-action feature rows): each sample gathers
  its member's weights (``[B, in, out]``, small next to ``[B, 4096, in]`` activations) and runs
  one batched matmul.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["EnsembleLinear", "EnsembleMLP", "GATHER_MIN_ROWS", "host_checks"]

# From this many rows per sample on, gathering each sample's weights is cheaper than padding.
GATHER_MIN_ROWS = 64


def host_checks(tensor: torch.Tensor) -> bool:
    """Whether value-dependent work on ``tensor`` (range checks, data-dependent shapes) is cheap.

    True in eager mode on the CPU, where reading a value costs nothing. False while
    :func:`torch.compile` traces (a read would break the graph) and on an accelerator (a read waits
    for the device). Where it is False, inputs are trusted to be in range: :func:`make_demonstrations`
    checks every action and demonstrator id of a data set once, at the data boundary.
    """
    return tensor.device.type == "cpu" and not torch.compiler.is_compiling()


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers with weights stacked as ``[E, in, out]``.

    Initialised like :class:`torch.nn.Linear` (uniform in ``±1/sqrt(in)``), member by member.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.n_members, self.in_features, self.out_features = n_members, in_features, out_features
        self.weight = nn.Parameter(torch.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n_members, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor, member: torch.Tensor | None = None) -> torch.Tensor:
        """Apply each sample's member.

        Args:
            x: ``[B, M, in]`` (``M`` rows per sample, e.g. one per action for per-action features).
            member: ``[B]`` int64 member index per sample; ``None`` (or a one-member layer) applies
                member 0 to every sample.

        Returns:
            ``[B, M, out]``.
        """
        if member is None or self.n_members == 1:
            # one fused bias-add matmul over the flattened rows (matmul + add is two passes)
            return torch.addmm(self.bias[0], x.reshape(-1, x.shape[-1]), self.weight[0]).view(
                *x.shape[:-1], self.out_features)
        return torch.baddbmm(self.bias[member].unsqueeze(1), x, self.weight[member])

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}"


class EnsembleMLP(nn.Module):
    """An MLP of :class:`EnsembleLinear` layers with GELU between them (docs/method.md#droid: 2 x 64, GELU).

    Args:
        n_members: number of members ``E`` (1 gives an ordinary MLP).
        in_features: input width.
        out_features: output width.
        hidden: widths of the hidden layers.
    """

    def __init__(
        self,
        n_members: int,
        in_features: int,
        out_features: int,
        hidden: Sequence[int] = (64, 64),
    ) -> None:
        super().__init__()
        widths = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(
            EnsembleLinear(n_members, a, b) for a, b in zip(widths[:-1], widths[1:])
        )
        self.activation = nn.GELU()
        self.n_members = n_members

    def _layers(self, x: torch.Tensor, member: torch.Tensor | None, grouped: bool, start: int = 0) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            if i < start:
                continue
            if grouped:
                x = torch.baddbmm(layer.bias.unsqueeze(1), x, layer.weight)
            else:
                x = layer(x, member)
            if i < len(self.layers) - 1:
                x = self.activation(x)
        return x

    def forward_shared(
        self,
        shared: torch.Tensor,
        rows: torch.Tensor,
        member: torch.Tensor | None = None,
        rows_loc: torch.Tensor | None = None,
        rows_scale: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The MLP on ``cat([shared broadcast over rows, (rows - rows_loc) / rows_scale])``.

        Same function as :meth:`forward` on the concatenation, but the first layer is split into its
        shared and per-row parts and the standardisation of the rows is folded into the weights, so
        neither the ``[B, M, d + F]`` concatenation nor a standardised copy of the rows is built
        (Mars: ``M = 4096`` candidate waypoints per state). Uses the gathered routing.

        Args:
            shared: ``[B, d]`` inputs common to all rows (the state).
            rows: ``[B, M, F]`` per-row inputs (the per-action features).
            member: ``[B]`` member per sample, or ``None``.
            rows_loc, rows_scale: ``[F]`` standardisation of ``rows`` (optional).

        Returns:
            ``[B, M, out]``.
        """
        first, d = self.layers[0], shared.shape[-1]
        w_shared, w_rows, bias = first.weight[:, :d], first.weight[:, d:], first.bias
        if rows_scale is not None:
            # (r - loc) / scale @ W  ==  r @ (W / scale) - (loc / scale) @ W
            bias = bias - torch.einsum("f,efh->eh", rows_loc / rows_scale, w_rows)
            w_rows = w_rows / rows_scale[:, None]
        if member is None or self.n_members == 1:
            base = torch.addmm(bias[0], shared, w_shared[0]).unsqueeze(-2)  # [B, 1, H]
            h = torch.baddbmm(base, rows, w_rows[0].expand(rows.shape[0], *w_rows.shape[1:]))
        else:
            base = torch.bmm(shared.unsqueeze(1), w_shared[member]) + bias[member].unsqueeze(1)
            h = torch.baddbmm(base, rows, w_rows[member])
        if len(self.layers) == 1:
            return h
        return self._layers(self.activation(h), member, grouped=False, start=1)

    def forward(self, x: torch.Tensor, member: torch.Tensor | None = None) -> torch.Tensor:
        """``x``: ``[B, M, in]``, ``member``: ``[B]`` int64 or ``None`` -> ``[B, M, out]``."""
        if (member is None or self.n_members == 1 or x.shape[1] >= GATHER_MIN_ROWS or x.shape[0] == 0
                or not host_checks(member)):  # padding needs the largest group's size on the host
            return self._layers(x, member, grouped=False)
        n, rows = x.shape[0], x.shape[1]
        counts = torch.bincount(member, minlength=self.n_members)
        capacity = int(counts.max())
        order = torch.argsort(member, stable=True)
        sorted_member = member[order]
        first = torch.cumsum(counts, 0) - counts
        slot = torch.empty_like(member)
        slot[order] = sorted_member * capacity + torch.arange(n, device=x.device) - first[sorted_member]
        padded = x.new_zeros(self.n_members * capacity, rows, x.shape[-1]).index_copy(0, slot, x)
        out = self._layers(padded.view(self.n_members, capacity * rows, -1), None, grouped=True)
        return out.view(self.n_members * capacity, rows, -1).index_select(0, slot)
