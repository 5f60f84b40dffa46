"""Several CQL learners on the same transitions, trained as one stacked computation
(docs/speed.md "Stacked CartPole CQL runs").

Experiment 3 trains one CQL policy per (method, demonstrator) on the same relabelled transitions:
the runs differ in their rewards only, and share their seed, hence their initial networks and
their sampled batches. On CartPole a step is small (256 transitions, 2 actions) and mostly
dispatch around small kernels, so ``K`` runs cost about ``K`` times that overhead.
:class:`StackedCQL` holds ``K`` copies of :class:`~droid_rl.objectives.DistributionalCQLLoss`'s
vector-input dueling network with their weights stacked ``[K, ...]`` and computes the ``K``
losses of one batch at once, with batched matrix products.

Each run's losses, gradients and Adam steps are bitwise those of its own
:class:`~droid_rl.objectives.DistributionalCQLLoss` trained alone, on the CPU. Three
rules keep them so, each checked by ``tests/test_stacked_cql.py`` (where breaking it fails a test):

- a batched product is one matrix product per run, laid out as that run's own: torch's CPU
  ``bmm`` computes one BLAS ``gemm`` per run, and :class:`_StackedLinear` takes the backward
  products in ``F.linear``'s layout (a transposed product rounds differently);
- CPU elementwise kernels treat the last few elements of a tensor with scalar code, whose
  transcendental functions (``exp``, ``erf``) round differently from the vector code. An
  elementwise op therefore runs on the stack only where each run's block is a whole number of
  vector lengths (:data:`ALIGN` elements), so that every element takes the path it takes alone;
  otherwise it runs run by run. Parameters follow the same rule: a stacked parameter for blocks of
  whole vector lengths, one parameter per run otherwise (for Adam and the target update, which are
  elementwise);
- the expected values (``probabilities @ support``) are BLAS matrix-vector products, whose
  summation order follows the memory alignment of their operands (unlike ``gemm``, which packs
  its operands first): they are taken run by run, on fresh copies, as a run alone takes them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from droid_rl.errors import ConfigError
from droid_rl.modules.distributional import DuelingDistributionalQNet
from droid_rl.objectives.cql import DistributionalCQLLoss, project_onto_support

__all__ = ["ALIGN", "StackedCQL", "stacked_projection"]

#: Elements per run's block for an elementwise op to run on the stack: a multiple of twice the
#: widest CPU vector (2 x 16 float32 with AVX-512, the unrolling of torch's elementwise loops),
#: with room for a wider one.
ALIGN = 64


def _aligned(block: int) -> bool:
    return block % ALIGN == 0


def _per_run(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """``fn`` of ``x [K, ...]``: on the stack where each run's block is aligned, else run by run."""
    if _aligned(x[0].numel()):
        return fn(x)
    return torch.stack([fn(part) for part in x.unbind(0)])


def stacked_projection(
    next_probs: torch.Tensor,
    reward: torch.Tensor,
    not_terminal: torch.Tensor,
    gamma: torch.Tensor,
    support: torch.Tensor,
) -> torch.Tensor:
    """:func:`~droid_rl.objectives.cql.categorical_projection` for ``K`` runs at once, op for op.

    Args:
        next_probs: ``[K, B, n_atoms]``; reward: ``[K, B]``; not_terminal: ``[B]`` (shared);
        gamma: a scalar tensor; support: ``[K, n_atoms]``, each run's own.

    Returns:
        ``[K, B, n_atoms]`` projected probabilities, each run's bit for bit.
    """
    return project_onto_support(next_probs, reward, not_terminal, gamma, support.unsqueeze(1),
                                support[:, :1].unsqueeze(1), support[:, -1:].unsqueeze(1))


class _StackedLinear(torch.autograd.Function):
    """``K`` linear layers, ``x [K, N, in]``, ``weight [K, out, in]``, ``bias [K, out]``, with the
    backward products laid out as autograd lays out each layer's own (``F.linear``'s ``addmm``):
    the weight's gradient is ``grad.T @ x``, not ``bmm``'s default ``(x.T @ grad).T``, a product
    of other shape that rounds differently (e.g. for CartPole's 4 inputs)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad_x = grad.bmm(weight) if ctx.needs_input_grad[0] else None
        grad_weight = grad.transpose(1, 2).bmm(x) if ctx.needs_input_grad[1] else None
        grad_bias = grad.sum(1) if ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


class _Slot:
    """One parameter of the network in all ``K`` runs: a stacked ``[K, ...]`` tensor, or ``K``
    tensors (blocks that are not a whole number of vector lengths)."""

    def __init__(self, tensors: Sequence[torch.Tensor], owner: nn.Module, name: str, target: bool):
        block = tensors[0].numel()
        self.stacked = _aligned(block)
        make = (lambda t: t) if target else (lambda t: nn.Parameter(t))
        if self.stacked:
            value = make(torch.stack([t.detach() for t in tensors]).clone())
            self.parts = [value]
        else:
            self.parts = [make(t.detach().clone()) for t in tensors]
        for i, part in enumerate(self.parts):
            if target:
                owner.register_buffer(f"{name}_{i}", part)
            else:
                owner.register_parameter(f"{name}_{i}", part)

    def value(self) -> torch.Tensor:
        """``[K, ...]`` (a copy for per-run parts: a stack; its gradient goes back to each part)."""
        return self.parts[0] if self.stacked else torch.stack(self.parts)

    def run(self, k: int) -> torch.Tensor:
        return self.parts[0][k] if self.stacked else self.parts[k]


class StackedCQL(nn.Module):
    """``K`` :class:`~droid_rl.objectives.DistributionalCQLLoss` runs (distributional, dueling,
    double Q, vector observations) on one batch of shared transitions with ``K``
    rewards.

    Args:
        losses: the ``K`` losses as :func:`~droid_rl.downstream.train_cql` builds them (same
            network sizes, gamma, CQL weight; each its own support). Their online and target
            parameters are copied in; :meth:`write_back` copies the trained ones out.

    Raises:
        ConfigError: a loss of another kind (named by its index and the setting).
    """

    def __init__(self, losses: Sequence[DistributionalCQLLoss]) -> None:
        super().__init__()
        losses = list(losses)
        if not losses:
            raise ConfigError("losses: expected at least one DistributionalCQLLoss")
        first = losses[0]
        for i, loss in enumerate(losses):
            if not isinstance(loss, DistributionalCQLLoss):
                raise ConfigError(f"losses[{i}]: expected a DistributionalCQLLoss, got {type(loss).__name__}")
            net = loss.q_network
            checks = {
                "vector observations (feature_dim=None)": net.feature_dim is None,
                "dueling": net.dueling,
                "distributional (n_atoms >= 2)": loss.distributional,
                "double Q with a target network": loss.double and loss.delay_value,
                "reduction='mean'": loss.reduction == "mean",
                "float32 parameters on the CPU": all(
                    p.dtype == torch.float32 and p.device.type == "cpu" for p in loss.parameters()),
                "GELU activations": all(
                    isinstance(m, nn.GELU) and m.approximate == "none"
                    for m in net.torso if not isinstance(m, nn.Linear)),
            }
            for what, ok in checks.items():
                if not ok:
                    raise ConfigError(f"losses[{i}]: stacked CQL needs {what}")
            sizes = first.q_network.obs_dim, first.q_network.n_actions, first.q_network.n_atoms
            if i and ((net.obs_dim, net.n_actions, net.n_atoms) != sizes
                      or net.hidden != first.q_network.hidden):
                raise ConfigError(f"losses[{i}]: network sizes differ from losses[0]'s")
            if i and not (torch.equal(loss.gamma, first.gamma) and torch.equal(loss.cql_weight, first.cql_weight)):
                raise ConfigError(f"losses[{i}]: gamma and cql_weight must equal losses[0]'s")
        nets = [loss.q_network for loss in losses]
        self.n_runs, self.n_actions, self.n_atoms = len(losses), nets[0].n_actions, nets[0].n_atoms
        self.register_buffer("gamma", first.gamma.clone())
        self.register_buffer("cql_weight", first.cql_weight.clone())
        self.register_buffer("support", torch.stack([loss.support for loss in losses]))  # [K, Z]
        # and each run's own, in tensors of their own (see _expected)
        self._supports = [loss.support.clone() for loss in losses]
        by_layer = list(zip(*self._layer_lists(nets)))  # per layer, its K runs' Linear modules
        self._online = [self._slots(i, layers, False) for i, layers in enumerate(by_layer)]
        self._target = [self._slots(i, layers, True) for i, layers in enumerate(by_layer)]

    @staticmethod
    def _layer_lists(nets: Sequence[DuelingDistributionalQNet]) -> list[list[nn.Linear]]:
        """Per run: its torso's Linear layers, then its value head, then its advantage head."""
        return [[m for m in net.torso if isinstance(m, nn.Linear)] + [net.value_head, net.advantage_head]
                for net in nets]

    def _slots(self, index: int, layers: Sequence[nn.Linear], target: bool) -> tuple[_Slot, _Slot]:
        prefix = f"{'target' if target else 'online'}{index}"
        return (_Slot([layer.weight for layer in layers], self, f"{prefix}_weight", target),
                _Slot([layer.bias for layer in layers], self, f"{prefix}_bias", target))

    # --- the network ---------------------------------------------------------------------------

    @staticmethod
    def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """``x [K, N, in]`` -> ``[K, N, out]``: each run's ``addmm(bias, x, weight.T)``."""
        return _StackedLinear.apply(x, weight, bias)

    def _logits(self, observation: torch.Tensor, slots: Sequence[tuple[_Slot, _Slot]]) -> torch.Tensor:
        """Combined logits ``[K, N, A, n_atoms]`` of the shared ``observation [N, obs_dim]``."""
        h = observation.expand(self.n_runs, *observation.shape)
        *torso, (value_w, value_b), (adv_w, adv_b) = [(w.value(), b.value()) for w, b in slots]
        for weight, bias in torso:
            h = _per_run(F.gelu, self._linear(h, weight, bias))
        adv = self._linear(h, adv_w, adv_b).unflatten(-1, (self.n_actions, self.n_atoms))
        value = self._linear(h, value_w, value_b)
        return value.unsqueeze(-2) + adv - adv.mean(dim=-2, keepdim=True)

    def _expected(self, probs: torch.Tensor, of=torch.clone) -> torch.Tensor:
        """``of(probs[k]) @ support_k`` run by run -> ``[K, *S]`` for ``probs [K, *S, n_atoms]``.
        Each product is a BLAS matrix-vector product, whose summation order follows its
        operands' memory alignment: a run's block inside the stack starts wherever the runs before
        it end, so each product takes a fresh (aligned) tensor, as its own run's does. ``of``
        makes it: a copy, or an elementwise op that makes one anyway (``torch.exp`` of
        log-probabilities, run by run as :func:`_per_run` would for an unaligned block)."""
        return torch.stack([of(p) @ s for p, s in zip(probs.unbind(0), self._supports)])

    # --- the loss ------------------------------------------------------------------------------

    def _value_target(self, next_observation: torch.Tensor, reward: torch.Tensor,
                      terminated: torch.Tensor) -> torch.Tensor:
        """The projected double-Q targets ``[K, B, n_atoms]`` (no gradient), as the loss computes
        them: the networks on the live rows only."""
        not_terminal = (~terminated.bool()).to(reward.dtype)
        live = not_terminal.bool()
        batch = live.shape[0]
        select = not bool(live.all())
        with torch.no_grad():
            next_probs = torch.full((self.n_runs, batch, self.n_atoms), 1.0 / self.n_atoms,
                                    dtype=reward.dtype, device=reward.device)
            if not select or bool(live.any()):
                obs = next_observation[live] if select else next_observation
                pick = self._logits(obs, self._online)
                picked = self._expected(torch.log_softmax(pick, -1), of=torch.exp).argmax(-1)
                target_log_p = torch.log_softmax(self._logits(obs, self._target), -1)
                index = picked[..., None, None].expand(-1, -1, 1, self.n_atoms)
                at = target_log_p.gather(2, index).squeeze(2)  # [K, L, n_atoms]
                if select:
                    next_probs[:, live] = _per_run(torch.exp, at)
                else:
                    next_probs = _per_run(torch.exp, at)
            return stacked_projection(next_probs, reward, not_terminal, self.gamma, self.support)

    def forward(self, observation: torch.Tensor, action: torch.Tensor, next_observation: torch.Tensor,
                reward: torch.Tensor, terminated: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every run's losses on one batch.

        Args:
            observation, next_observation: ``[B, obs_dim]`` (shared, standardised).
            action: ``[B]`` int64 (shared). reward: ``[K, B]``, each run's. terminated: ``[B]``.

        Returns:
            ``loss_qvalue``, ``loss_cql`` ``[K]`` and the diagnostics ``td_error`` ``[K, 1]``,
            ``pred_value``, ``target_value`` ``[K]``, as each run's loss returns them.
        """
        batch = action.shape[0]
        logits = self._logits(observation, self._online)  # [K, B, A, n_atoms]
        target = self._value_target(next_observation, reward, terminated)
        rows = torch.arange(batch, device=action.device)
        log_p_a = torch.log_softmax(logits[:, rows, action], dim=-1)  # [K, B, n_atoms]
        per_sample = -(target * log_p_a).sum(-1)  # [K, B]
        q_all = self._expected(torch.softmax(logits, dim=-1))  # [K, B, A]
        target_value = self._expected(target)  # [K, B]
        q_a = q_all[:, rows, action]
        td_error = (q_a.detach() - target_value).pow(2).unsqueeze(-1)  # [K, B, 1]
        gap = torch.logsumexp(q_all, dim=-1) - q_a
        return {
            "loss_qvalue": per_sample.mean(-1),
            "loss_cql": self.cql_weight * gap.mean(-1),
            "td_error": td_error.mean(1),
            "pred_value": q_all.detach().flatten(1).mean(-1),
            "target_value": target_value.mean(-1),
        }

    # --- the target network and the runs' own networks -----------------------------------------

    @torch.no_grad()
    def update_targets(self, weight: float) -> None:
        """Every target parameter ``lerp``-ed toward its online one with ``weight`` (each run's
        :class:`~droid_rl.objectives.target.ForeachSoftUpdate` step)."""
        targets = [t for pair in self._target for slot in pair for t in slot.parts]
        sources = [s.data for pair in self._online for slot in pair for s in slot.parts]
        torch._foreach_lerp_(targets, sources, weight)

    @torch.no_grad()
    def write_back(self, nets: Sequence[DuelingDistributionalQNet]) -> None:
        """Copy run ``k``'s trained online parameters into ``nets[k]`` (its own network)."""
        for k, layers in enumerate(self._layer_lists(nets)):
            for layer, (weight, bias) in zip(layers, self._online):
                layer.weight.copy_(weight.run(k))
                layer.bias.copy_(bias.run(k))
