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

import contextlib
import math
from collections.abc import Iterator, Sequence

import torch
from torch import nn

__all__ = ["GATHER_MIN_ROWS", "SKINNY_MAX_OUT", "EnsembleLinear", "EnsembleMLP", "host_checks",
           "reference_kernels"]

# From this many rows per sample on, gathering each sample's weights is cheaper than padding.
GATHER_MIN_ROWS = 64


# An output layer this narrow (a reward head's 2 numbers, a Q head's 1) runs as matrix-vector
# products: BLAS treats ``[M, 64] @ [64, k]`` with k = 1 or 2 about as slowly as a 64-wide layer
# (docs/speed.md), ``[k, 64] @ [64, M]`` fast.
SKINNY_MAX_OUT = 4


@contextlib.contextmanager
def reference_kernels(module: nn.Module) -> Iterator[None]:
    """Run the ensemble layers inside ``module`` as they ran before the fast path: plain matmul +
    bias add, and BLAS for the narrow output layer (same function, other rounding; which kernels
    are faster depends on the CPU, docs/speed.md). Sets the ``reference_kernels`` attribute of
    every :class:`EnsembleLinear` and :class:`EnsembleMLP` in ``module`` for the duration, and
    restores it after: the choice belongs to the modules (no global switch), so modules outside
    ``module`` keep theirs. The tests' AVRIL oracle (``tests/avril_reference.py``), the reference
    step ``benchmarks/mars_step.py`` times, runs inside it."""
    layers = [m for m in module.modules() if isinstance(m, (EnsembleLinear, EnsembleMLP))]
    previous = [m.reference_kernels for m in layers]
    for m in layers:
        m.reference_kernels = True
    try:
        yield
    finally:
        for m, value in zip(layers, previous):
            m.reference_kernels = value


class _NarrowLinear(torch.autograd.Function):
    """``x [G, M, H] @ w [G, H, k] + b [G, 1, k]`` for a small ``k``, one output column at a time:
    forward as ``w^T x^T`` (``k`` rows), backward as broadcast products (``dx``) and ``g^T x``
    (``dw``), never as an ``[M, H] @ [H, k]`` or ``[M, k] @ [k, H]`` BLAS call."""

    @staticmethod
    def forward(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        xt = x.transpose(1, 2)  # [G, H, M], a view
        cols = [torch.baddbmm(b[:, :, j:j + 1].transpose(1, 2), w[:, :, j:j + 1].transpose(1, 2),
                              xt) for j in range(w.shape[-1])]  # each [G, 1, M]
        return torch.cat(cols, 1).transpose(1, 2)  # [G, M, k]

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, w, _ = inputs
        ctx.save_for_backward(x, w)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, w = ctx.saved_tensors
        gt = grad.transpose(1, 2).contiguous()  # [G, k, M], small
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = gt[:, 0].unsqueeze(-1) * w[:, :, 0].unsqueeze(1)  # [G, M, H]
            for j in range(1, w.shape[-1]):
                gx = torch.addcmul(gx, gt[:, j].unsqueeze(-1), w[:, :, j].unsqueeze(1))
        if ctx.needs_input_grad[1]:
            gw = torch.bmm(gt, x).transpose(1, 2)  # [G, H, k]
        if ctx.needs_input_grad[2]:
            gb = gt.sum(-1).unsqueeze(1)  # [G, 1, k]
        return gx, gw, gb


def host_checks(tensor: torch.Tensor) -> bool:
    """Whether value-dependent work on ``tensor`` (range checks, data-dependent shapes) is cheap.

    True in eager mode on the CPU, where reading a value costs nothing. False while
    :func:`torch.compile` traces (a read would break the graph) and on an accelerator (a read waits
    for the device). Where it is False, inputs are trusted to be in range:
    :func:`~droid_rl.data.make_demonstrations` checks every action and demonstrator id of a data
    set once, at the data boundary.
    """
    return tensor.device.type == "cpu" and not torch.compiler.is_compiling()


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers with weights stacked as ``[E, in, out]``.

    Initialised like :class:`torch.nn.Linear` (uniform in ``±1/sqrt(in)``), member by member.

    Attributes:
        reference_kernels: ``False`` (default): the fast kernels; ``True``: the kernels used
            before them (see :func:`reference_kernels`).
    """

    def __init__(self, n_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.n_members, self.in_features, self.out_features = n_members, in_features, out_features
        self.reference_kernels = False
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
        narrow = self.out_features <= SKINNY_MAX_OUT and x.ndim == 3 and not self.reference_kernels
        if member is None or self.n_members == 1:
            if self.reference_kernels:
                return torch.matmul(x, self.weight[0]) + self.bias[0]
            if narrow:  # every row as one group
                out = _NarrowLinear.apply(x.reshape(1, -1, x.shape[-1]), self.weight[:1],
                                          self.bias[:1, None])
                return out.reshape(*x.shape[:-1], self.out_features)
            # one fused bias-add matmul over the flattened rows (matmul + add is two passes)
            return torch.addmm(self.bias[0], x.reshape(-1, x.shape[-1]), self.weight[0]).view(
                *x.shape[:-1], self.out_features)
        if narrow:
            return _NarrowLinear.apply(x, self.weight[member], self.bias[member].unsqueeze(1))
        if self.reference_kernels:
            return torch.baddbmm(self.bias[member].unsqueeze(1), x, self.weight[member])
        # baddbmm first copies the broadcast bias into the output, as slowly as the matmul itself
        # (docs/speed.md); an in-place add after bmm costs one pass (bmm saves its inputs only)
        return torch.bmm(x, self.weight[member]).add_(self.bias[member].unsqueeze(1))

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in_features={self.in_features}, out_features={self.out_features}"


class EnsembleMLP(nn.Module):
    """An MLP of :class:`EnsembleLinear` layers with GELU between them (docs/method.md#droid: 2 x 64, GELU).

    Args:
        n_members: number of members ``E`` (1 gives an ordinary MLP).
        in_features: input width.
        out_features: output width.
        hidden: widths of the hidden layers.

    Attributes:
        reference_kernels: as :class:`EnsembleLinear`'s, for :meth:`forward_shared`'s first
            layer (see :func:`reference_kernels`).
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
        self.reference_kernels = False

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
            if self.reference_kernels:
                h = torch.matmul(rows, w_rows[0]) + (shared @ w_shared[0] + bias[0]).unsqueeze(-2)
            else:  # one matmul over every row, the state part added in place
                base = torch.addmm(bias[0], shared, w_shared[0]).unsqueeze(-2)  # [B, 1, H]
                h = rows.reshape(-1, rows.shape[-1]) @ w_rows[0]
                h = h.view(*rows.shape[:-1], -1).add_(base)
        else:
            base = torch.bmm(shared.unsqueeze(1), w_shared[member]) + bias[member].unsqueeze(1)
            if self.reference_kernels:
                h = torch.baddbmm(base, rows, w_rows[member])
            else:
                h = torch.bmm(rows, w_rows[member]).add_(base)
        if len(self.layers) == 1:
            return h
        return self._layers(self.activation(h), member, grouped=False, start=1)

    def forward(self, x: torch.Tensor, member: torch.Tensor | None = None) -> torch.Tensor:
        """``x``: ``[B, M, in]``, ``member``: ``[B]`` int64 or ``None`` -> ``[B, M, out]``."""
        # padding needs the largest group's size on the host
        if (member is None or self.n_members == 1 or x.shape[1] >= GATHER_MIN_ROWS
                or x.shape[0] == 0 or not host_checks(member)):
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
