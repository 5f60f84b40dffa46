"""Offline conservative Q-learning with Rainbow parts (docs/method.md#cql): distributional,
dueling, double.

:class:`DistributionalCQLLoss` is a TorchRL :class:`~torchrl.objectives.LossModule` in the style
of :class:`~torchrl.objectives.DiscreteCQLLoss` and
:class:`~torchrl.objectives.DistributionalDQNLoss`:
``_AcceptedKeys`` + ``set_keys``, ``in_keys``/``out_keys``, a target network made with
``convert_to_functional(..., create_target_params=True)`` (so TorchRL's ``SoftUpdate`` and
``HardUpdate`` drive it), and ``forward(tensordict)`` returning ``loss_qvalue``, ``loss_cql`` and
diagnostics. The objective to minimise is ``loss_qvalue + loss_cql`` (the CQL weight is already
inside ``loss_cql``). As in ``DiscreteCQLLoss``, each term has its public method:
:meth:`~DistributionalCQLLoss.value_loss` (which also writes the expected values ``pred_val``) and
:meth:`~DistributionalCQLLoss.cql_loss` (which reads them); ``forward`` calls the two in turn.

The loss calls its :class:`~droid_rl.modules.distributional.DuelingDistributionalQNet` directly, so
that each evaluation reads only what a term needs (docs/speed.md "What each term reads"): the
target network at the double-Q picked next action only, the log-probabilities at the data action
only, and no network on a terminal next state. ``tests/cql_reference.py`` is the plain version the
tests hold it to: every network at every action through the TorchRL actor.

Reduction to TorchRL's ``DiscreteCQLLoss`` (checked in ``tests/test_cql.py``): with a 1-atom,
non-dueling network and ``double=False`` the two losses are the same function of the batch:

- ``loss_qvalue = mean_b 0.5 * (Q(s, a) - y)^2``: TorchRL's ``0.5 * distance_loss(..., "l2")``,
  i.e. ``F.mse_loss(reduction="none")``, then the mean over the batch; the TD(0)
  target is ``y = r + gamma * (1 - terminated) * max_a' Q_bootstrap(s', a')`` with no gradient
  through ``y`` and ``gamma = 0.99`` (TorchRL's TD0 default);
- ``loss_cql = mean_b [logsumexp_a Q(s, a) - Q(s, a_data)]``: TorchRL has no weight (weight 1,
  which is our default ``cql_weight``); the gradient flows through both terms.

One subtlety of TorchRL 0.14: ``DiscreteCQLLoss`` bootstraps from the *online* parameters (its TD0
estimator holds a copy of the network sharing the online parameters, and the target parameters it
passes are not used by ``TD0Estimator.value_estimate``). Ours bootstraps from the target network,
as the target-update machinery intends, so the two agree whenever target == online: at
construction, after a hard update and at every step with ``delay_value=False``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, distance_loss

from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.modules.distributional import DuelingDistributionalQNet
from droid_rl.modules.ensemble import host_checks
from droid_rl.validation import removed_keywords

__all__ = ["DistributionalCQLLoss", "categorical_projection", "project_onto_support"]


def categorical_projection(
    next_probs: torch.Tensor,
    reward: torch.Tensor,
    not_terminal: torch.Tensor,
    gamma: float | torch.Tensor,
    support: torch.Tensor,
) -> torch.Tensor:
    """C51 projection of the Bellman-updated distribution onto the fixed support.

    Each atom ``z_i`` of the next-state distribution moves to
    ``Tz_i = r + gamma * not_terminal * z_i``, clipped to ``[v_min, v_max] = [support[0],
    support[-1]]``; its probability is split between the two neighbouring atoms
    ``z_l <= Tz_i <= z_u`` in proportion to closeness
    (``(z_u - Tz_i) / dz`` to ``l``, ``(Tz_i - z_l) / dz`` to ``u``). A terminal transition
    (``not_terminal = 0``) puts all mass at ``clip(r)``.

    Args:
        next_probs: ``[B, n_atoms]`` probabilities of the next-state return distribution.
        reward: ``[B]`` rewards.
        not_terminal: ``[B]`` 1 (or True) where ``s'`` is not terminal, 0 where it is.
        gamma: discount factor (float or scalar tensor).
        support: ``[n_atoms]`` evenly spaced, increasing atom values (return units).

    Returns:
        ``[B, n_atoms]`` projected probabilities (rows sum to the rows of ``next_probs``).

    Raises:
        DroidInputError: shapes that do not match the above.
    """
    if support.ndim != 1 or support.numel() < 2:
        raise DroidInputError(f"support: expected shape [n_atoms >= 2], got {list(support.shape)}")
    n_atoms = support.numel()
    if next_probs.ndim != 2 or next_probs.shape[-1] != n_atoms:
        raise DroidInputError(
            f"next_probs: expected shape [B, {n_atoms}], got {list(next_probs.shape)}"
        )
    batch = next_probs.shape[0]
    for name, t in (("reward", reward), ("not_terminal", not_terminal)):
        if tuple(t.shape) != (batch,):
            raise DroidInputError(f"{name}: expected shape [{batch}], got {list(t.shape)}")
    return project_onto_support(next_probs, reward, not_terminal, gamma, support, support[0],
                                support[-1])


def project_onto_support(
    next_probs: torch.Tensor,
    reward: torch.Tensor,
    not_terminal: torch.Tensor,
    gamma: float | torch.Tensor,
    support: torch.Tensor,
    v_min: torch.Tensor,
    v_max: torch.Tensor,
) -> torch.Tensor:
    """:func:`categorical_projection`'s arithmetic, unchecked, for any shapes that broadcast:
    ``next_probs [..., B, n_atoms]``, ``reward [..., B]``, ``not_terminal [B]``, ``support``,
    ``v_min``, ``v_max`` broadcasting against ``[..., B, n_atoms]`` (e.g. ``[K, 1, n_atoms]`` and
    ``[K, 1, 1]`` for ``K`` runs with supports of their own, each projected bit for bit as alone:
    the arithmetic is elementwise and exactly rounded)."""
    n_atoms = next_probs.shape[-1]
    dtype = next_probs.dtype
    delta_z = (v_max - v_min) / (n_atoms - 1)
    discount = gamma * not_terminal.to(dtype)
    tz = (reward.to(dtype).unsqueeze(-1) + discount.unsqueeze(-1) * support).clamp(v_min, v_max)
    b = (tz - v_min) / delta_z  # fractional atom index in [0, n_atoms - 1]
    lower = b.floor()
    frac = b - lower
    lower = lower.long().clamp(0, n_atoms - 1)
    # At b = n_atoms - 1 frac is 0, so clamping the upper index keeps all the mass in range; an
    # integer b gives frac = 0 and puts everything on that atom (no "l == u" special case needed).
    upper = (lower + 1).clamp(max=n_atoms - 1)
    m = torch.zeros_like(next_probs)
    m = m.scatter_add(-1, lower, next_probs * (1.0 - frac))
    return m.scatter_add(-1, upper, next_probs * frac)


class DistributionalCQLLoss(LossModule):
    """Discrete CQL with a distributional (C51), dueling, double-Q value network.

    Args:
        value_network: a TorchRL Q-value actor around a
            :class:`~droid_rl.modules.distributional.DuelingDistributionalQNet`, as
            :func:`droid_rl.modules.distributional.make_cql_actor` builds it: a
            :class:`~torchrl.modules.DistributionalQValueActor` (log-probs ``[B, n_atoms, A]``,
            buffer ``support``) for the distributional loss, or a
            :class:`~torchrl.modules.QValueActor` (Q ``[B, A]``) for the scalar one. Actions are
            categorical indices.

    Keyword Args:
        gamma: discount factor in ``[0, 1]``, default 0.99 (also settable through
            ``make_value_estimator(ValueEstimators.TD0, gamma=...)`` as in TorchRL).
        cql_weight: ``alpha >= 0`` multiplying the CQL regulariser, default 1.0 (TorchRL's
            ``DiscreteCQLLoss`` adds its regulariser unweighted, i.e. weight 1).
        distributional: ``None`` (default) infers it from the network (whether it has a
            ``support``); an explicit value must agree with the network.
        double: double Q-learning: the online network picks
            ``a* = argmax_a E[Z_online(s', a)]`` and the target network evaluates it.
            ``False``: the target network does both (plain C51 / DQN).
        delay_value: keep a separate target network (``True``, default). ``False`` bootstraps
            from the (detached) online network, which also makes ``double`` moot.
        loss_function: ``"l2"`` (default), ``"l1"`` or ``"smooth_l1"`` for the scalar TD loss;
            the distributional loss is always the cross-entropy
            ``-sum_z m(z) log p(s, a_data, z)`` to the projected target ``m``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.

    Input (batch ``[B]``): the network's in-keys (``"observation"``, and ``"action_features"``
    ``[B, A, F]`` for Mars) at the root and under ``"next"``; ``"action"`` int64 ``[B]``
    (``[B, 1]`` accepted); ``("next", "reward")`` ``[B, 1]``; ``("next", "terminated")`` and
    ``("next", "done")`` bool ``[B, 1]`` (only ``terminated`` stops bootstrapping).

    Output (batch ``[]``): ``loss_qvalue`` and ``loss_cql`` (scalars for ``reduction != "none"``),
    ``td_error`` ``[1]`` (mean squared TD error of the expected values, as in ``DiscreteCQLLoss``),
    ``pred_value`` (mean expected Q over the batch and all actions), ``target_value`` (mean expected
    target). Written into the input tensordict: the per-sample priority (key ``td_error``,
    ``[B, 1]``, detached: the squared TD error, or for the distributional loss the cross-entropy,
    as ``DistributionalDQNLoss`` does) and the expected values ``pred_val`` ``[B, A]``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(name=key)``).

        Attributes:
            action_value: network output, ``[B, n_atoms, A]`` log-probs or ``[B, A]`` Q values.
                Defaults to ``"action_value"``.
            action: the data action, int64 index ``[B]``. Defaults to ``"action"``.
            priority: where the per-sample priority ``[B, 1]`` is written. Defaults to
                ``"td_error"``.
            pred_val: where :meth:`value_loss` writes the expected values ``[B, A]`` (with
                gradient) that :meth:`cql_loss` reads. Defaults to ``"pred_val"``.
            reward: reward, read under ``"next"``. Defaults to ``"reward"``.
            done: episode end, read under ``"next"``. Defaults to ``"done"``.
            terminated: terminal ``s'`` (no bootstrap), read under ``"next"``.
                Defaults to ``"terminated"``.
        """

        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        priority: NestedKey = "td_error"
        pred_val: NestedKey = "pred_val"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    out_keys = ["loss_qvalue", "loss_cql"]

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    @removed_keywords(fast="leaving it out: one path remains, the former fast=True")
    def __init__(
        self,
        value_network: TensorDictModuleBase,
        *,
        gamma: float = 0.99,
        cql_weight: float = 1.0,
        distributional: bool | None = None,
        double: bool = True,
        delay_value: bool = True,
        loss_function: str = "l2",
        reduction: str = "mean",
    ) -> None:
        self._in_keys = None
        super().__init__()
        if not isinstance(value_network, TensorDictModuleBase) or "action_value" not in [
            unravel_key(k) for k in value_network.out_keys
        ]:
            raise ConfigError(
                "value_network: expected a TorchRL QValueActor / DistributionalQValueActor "
                "(a TensorDictModule writing 'action_value')"
            )
        found = [(name, m) for name, m in value_network.named_modules() if
                 isinstance(m, TensorDictModule) and isinstance(m.module, DuelingDistributionalQNet)]
        if len(found) != 1:
            raise ConfigError(
                "value_network: expected an actor around one DuelingDistributionalQNet "
                "(droid_rl.modules.distributional.make_cql_actor), got "
                f"a {type(value_network).__name__} holding {len(found)}"
            )
        _check_real("gamma", gamma, 0.0, 1.0)
        _check_real("cql_weight", cql_weight, 0.0, math.inf)
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ConfigError(
                f"loss_function: expected 'l2', 'l1' or 'smooth_l1', got {loss_function!r}"
            )
        if reduction not in ("mean", "sum", "none"):
            raise ConfigError(f"reduction: expected 'mean', 'sum' or 'none', got {reduction!r}")

        support = getattr(value_network, "support", None)
        has_support = isinstance(support, torch.Tensor)
        if distributional is None:
            distributional = has_support
        elif bool(distributional) != has_support:
            raise ConfigError(
                f"distributional: {distributional} does not match the value network "
                f"({'a DistributionalQValueActor' if has_support else 'a 1-atom QValueActor'}); "
                "build it with make_cql_actor(n_atoms>=2) for distributional=True, "
                "n_atoms=1 otherwise"
            )
        if distributional:
            support = support.detach().clone()
            n = support.numel()
            spacing = support.diff() if support.ndim == 1 else None
            if (
                support.ndim != 1
                or n < 2
                or not bool((spacing > 0).all())
                or not torch.allclose(
                    spacing, spacing.mean().expand_as(spacing), rtol=1e-4, atol=1e-6
                )
            ):
                raise ConfigError(
                    "value_network.support: expected an evenly spaced increasing 1-D support "
                    f"(linspace(v_min, v_max, n_atoms >= 2)), got shape {list(support.shape)}"
                )
            self.register_buffer("support", support)
        else:
            self.register_buffer("support", None)

        self.distributional = bool(distributional)
        self.double = bool(double)
        self.delay_value = bool(delay_value)
        self.loss_function = loss_function
        self.reduction = reduction
        self.register_buffer("gamma", torch.tensor(float(gamma)))
        self.register_buffer("cql_weight", torch.tensor(float(cql_weight)))
        self.convert_to_functional(
            value_network, "value_network", create_target_params=self.delay_value
        )
        # where the network sits in the actor, and its inputs, in the order it takes them
        (path, wrapper), = found
        self._q_network_path = f"{path}.module" if path else "module"
        self._q_network_in_keys = list(wrapper.in_keys)

    @property
    def q_network(self) -> DuelingDistributionalQNet:
        """The network inside ``value_network``. The loss calls it directly, with the online or
        the target parameters swapped in (``to_module``), as TorchRL's losses run their actors."""
        return self.value_network.get_submodule(self._q_network_path)

    @property
    def dueling(self) -> bool:
        """Whether the value network combines value and advantage streams (a network property)."""
        return self.q_network.dueling

    # --- TorchRL plumbing ----------------------------------------------------------------------

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = {
            unravel_key(self.tensor_keys.action),
            unravel_key(("next", self.tensor_keys.reward)),
            # done is required as in TorchRL's DiscreteCQLLoss, though only terminated stops
            # bootstrapping
            unravel_key(("next", self.tensor_keys.done)),
            unravel_key(("next", self.tensor_keys.terminated)),
            *[unravel_key(k) for k in self.value_network.in_keys],
            *[unravel_key(("next", k)) for k in self.value_network.in_keys],
        }
        self._in_keys = sorted(keys, key=str)

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """Only TD(0), one-step bootstrapping as in ``DistributionalDQNLoss``; sets ``gamma``."""
        if value_type is None:
            value_type = self.default_value_estimator
        if value_type != ValueEstimators.TD0:
            raise NotImplementedError(
                f"{type(self).__name__} supports only ValueEstimators.TD0, got {value_type}"
            )
        unknown = set(hyperparams) - {"gamma", "device", "differentiable"}
        if unknown:
            raise ConfigError(f"make_value_estimator: unknown hyperparameters {sorted(unknown)}")
        if "gamma" in hyperparams:
            _check_real("gamma", hyperparams["gamma"], 0.0, 1.0)
            self.gamma.fill_(float(hyperparams["gamma"]))
        self.value_type = value_type
        return self

    def _default_value_estimator(self) -> None:
        self.make_value_estimator(ValueEstimators.TD0)

    # --- input checking ------------------------------------------------------------------------

    def _read_inputs(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(action [B] int64, reward [B], terminated [B])``, checked."""
        if tensordict.batch_dims != 1:
            raise DroidInputError(
                f"tensordict: expected a batch of transitions with batch size [B], "
                f"got batch size {list(tensordict.batch_size)}"
            )
        for key in self.in_keys:
            if tensordict.get(key, None) is None:
                raise DroidInputError(
                    f"{key}: missing from the input tensordict (required keys: {self.in_keys})"
                )
        batch = tensordict.batch_size[0]
        action = tensordict.get(self.tensor_keys.action)
        if action.ndim == 2 and action.shape[-1] == 1:
            action = action.squeeze(-1)
        if action.shape != (batch,) or action.dtype.is_floating_point or action.dtype == torch.bool:
            raise DroidInputError(
                f"{self.tensor_keys.action}: expected int64 action indices of shape [{batch}], "
                f"got {action.dtype} {list(action.shape)}"
            )
        reward = tensordict.get(("next", self.tensor_keys.reward))
        terminated = tensordict.get(("next", self.tensor_keys.terminated))
        out = []
        for key, t in (("reward", reward), ("terminated", terminated)):
            if t.shape not in ((batch, 1), (batch,)):
                raise DroidInputError(
                    f"('next', '{key}'): expected shape [{batch}, 1], got {list(t.shape)}"
                )
            out.append(t.reshape(batch))
        reward, terminated = out
        return action.long(), reward, terminated

    def _check_action_range(self, action: torch.Tensor, n_actions: int) -> None:
        if not host_checks(action):  # make_demonstrations checked every action of the data set
            return
        lo, hi = torch.aminmax(action)
        if lo < 0 or hi >= n_actions:
            raise DroidInputError(
                f"{self.tensor_keys.action}: expected indices in 0..{n_actions - 1}, "
                f"got values in {int(lo)}..{int(hi)}"
            )

    # --- the network ---------------------------------------------------------------------------

    def _inputs(self, tensordict: TensorDictBase, *, at_next: bool,
                rows: torch.Tensor | None = None) -> list[torch.Tensor]:
        """The network's inputs at ``s`` or ``s'`` (``rows``: a bool selection of the batch)."""
        inputs = [tensordict.get(("next", k) if at_next else k) for k in self._q_network_in_keys]
        return inputs if rows is None else [t[rows] for t in inputs]

    def _logits(self, inputs: list[torch.Tensor], params: TensorDictBase) -> torch.Tensor:
        """The network's combined logits ``[B, A, n_atoms]`` (``n_atoms = 1``: Q values) with
        ``params``."""
        with params.to_module(self.value_network, preserve_module_state=False):
            return self.q_network.logits(*inputs)

    def _expected(self, logits: torch.Tensor) -> torch.Tensor:
        """Expected values ``[B, A]`` for the greedy pick, as ``exp(log_softmax) @ support``: the
        arithmetic of the actor's own greedy action (its log-probabilities exponentiated), so that
        the two pick alike, ties included."""
        if not self.distributional:
            return logits.squeeze(-1)
        return torch.log_softmax(logits, dim=-1).exp() @ self.support

    def _picked_next(self, tensordict: TensorDictBase,
                     rows: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(a* [L], the target network's output at a*)`` at the next states of ``rows`` (every
        row for ``None``): log-probs ``[L, n_atoms]`` or Q values ``[L]``. No gradient."""
        inputs = self._inputs(tensordict, at_next=True, rows=rows)
        target_params = self.target_value_network_params
        double = self.double and self.delay_value
        pick_logits = self._logits(inputs, self.value_network_params if double else target_params)
        picked = self._expected(pick_logits).argmax(-1)
        if double:  # the target network at a* only (docs/speed.md "What each term reads")
            with target_params.to_module(self.value_network, preserve_module_state=False):
                return picked, self.q_network.at_action(*inputs, action=picked)
        at = pick_logits[torch.arange(picked.shape[0], device=picked.device), picked]
        return picked, torch.log_softmax(at, -1) if self.distributional else at.squeeze(-1)

    # --- the target ----------------------------------------------------------------------------

    def value_target(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The bootstrapped target and the next action it uses (no gradient).

        Returns:
            ``(target, next_action)``: ``target`` is the projected distribution ``[B, n_atoms]``
            (distributional) or the scalar TD(0) target ``[B]``; ``next_action`` ``[B]`` is ``a*``
            (picked by the online network when ``double`` and ``delay_value``, else by the target;
            0 where ``s'`` is terminal).
        """
        _, reward, terminated = self._read_inputs(tensordict)
        return self._value_target(tensordict, reward, terminated)

    def _value_target(self, tensordict: TensorDictBase, reward: torch.Tensor,
                      terminated: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        live = ~terminated.bool()
        not_terminal = live.to(reward.dtype)
        batch = live.shape[0]
        # A terminal s' contributes nothing to the target, so in eager mode on the CPU the
        # networks run on the live rows only (half of every Mars batch, each row 4096 actions
        # wide). Elsewhere a data-dependent shape would cost a host read: every row runs, and a
        # terminal row's distribution projects onto clip(r) whatever it is.
        rows = live if host_checks(live) and not bool(live.all()) else None
        with torch.no_grad():
            if self.distributional:
                n_atoms = self.support.numel()
                bootstrap = torch.full((batch, n_atoms), 1.0 / n_atoms, dtype=reward.dtype,
                                       device=reward.device)
            else:
                bootstrap = torch.zeros_like(reward)
            next_action = torch.zeros(batch, dtype=torch.long, device=reward.device)
            if rows is None or bool(rows.any()):
                picked, at = self._picked_next(tensordict, rows)
                at = at.to(reward.dtype)  # the target in the reward's dtype under autocast too
                at = at.exp() if self.distributional else at
                if rows is None:
                    bootstrap, next_action = at, picked.masked_fill(~live, 0)
                else:
                    bootstrap[rows], next_action[rows] = at, picked
            if self.distributional:
                target = categorical_projection(bootstrap, reward, not_terminal, self.gamma,
                                                self.support)
            else:
                target = reward + self.gamma * not_terminal * bootstrap
        return target, next_action

    # --- the two terms -------------------------------------------------------------------------

    def _reduce(self, per_sample: torch.Tensor) -> torch.Tensor:
        # (TorchRL's LossModule._reduce_loss does this and is not public; the three reductions
        # are one line each)
        if self.reduction == "none":
            return per_sample
        return per_sample.mean() if self.reduction == "mean" else per_sample.sum()

    def value_loss(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The TD term ``loss_qvalue``: the cross-entropy to the projected target (distributional)
        or ``0.5 * distance(Q(s, a), y)`` (scalar), reduced over the batch.

        Writes into ``tensordict`` the per-sample priority ``[B, 1]`` (detached) and the expected
        values ``pred_val`` ``[B, A]`` (with gradient), which :meth:`cql_loss` reads.

        Returns:
            ``(loss_qvalue, metadata)``, metadata holding the diagnostics ``td_error`` ``[1]``,
            ``pred_value`` and ``target_value`` (scalars, detached), as ``DiscreteCQLLoss``'s.
        """
        action, reward, terminated = self._read_inputs(tensordict)
        logits = self._logits(self._inputs(tensordict, at_next=False), self.value_network_params)
        self._check_action_range(action, logits.shape[-2])
        target, _ = self._value_target(tensordict, reward, terminated)
        rows = torch.arange(action.shape[0], device=action.device)
        if self.distributional:
            # the log-probabilities at the data action only; the expected values everywhere from
            # one softmax over the atoms (no log_softmax + exp over [B, A, n_atoms])
            per_sample = -(target * torch.log_softmax(logits[rows, action], dim=-1)).sum(-1)
            q_all = torch.softmax(logits, dim=-1) @ self.support  # [B, A]
            target_value = target @ self.support  # expected value of the projected target [B]
        else:
            q_all, target_value = logits.squeeze(-1), target
        q_a = q_all[rows, action]
        td_error = (q_a.detach() - target_value).pow(2).unsqueeze(-1)  # [B, 1]
        if self.distributional:
            priority = per_sample.detach().unsqueeze(-1)
        else:
            per_sample = 0.5 * distance_loss(q_a, target_value, self.loss_function)
            priority = td_error
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)
        tensordict.set(self.tensor_keys.pred_val, q_all)
        metadata = {"td_error": td_error.mean(0), "pred_value": q_all.detach().mean(),
                    "target_value": target_value.mean()}
        return self._reduce(per_sample), metadata

    def cql_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The conservative term ``loss_cql = cql_weight * (logsumexp_a Q(s, a) - Q(s, a_data))``
        on the expected values, reduced over the batch: it pushes every action's value down (a
        soft maximum) and the data action's up.

        Reads the expected values ``pred_val`` ``[B, A]`` that :meth:`value_loss` wrote.

        Returns:
            ``(loss_cql, {})``.

        Raises:
            DroidInputError: ``pred_val`` is missing (:meth:`value_loss` has not run on this
                tensordict).
        """
        q_all = tensordict.get(self.tensor_keys.pred_val, None)
        if q_all is None:
            raise DroidInputError(
                f"{self.tensor_keys.pred_val}: missing from the input tensordict; call "
                "value_loss(tensordict) first, which writes it")
        action = tensordict.get(self.tensor_keys.action).reshape(-1).long()
        gap = torch.logsumexp(q_all, dim=-1) - q_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        return self.cql_weight * self._reduce(gap), {}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute ``loss_qvalue``, ``loss_cql`` and diagnostics on a batch of transitions ``[B]``.

        Also writes the per-sample priority ``[B, 1]`` under ``tensor_keys.priority`` and the
        expected values under ``tensor_keys.pred_val`` in the input.
        """
        loss_qvalue, metadata = self.value_loss(tensordict)
        loss_cql, _ = self.cql_loss(tensordict)
        return TensorDict({"loss_qvalue": loss_qvalue, "loss_cql": loss_cql, **metadata},
                          batch_size=[])


def _check_real(name: str, value: object, lo: float, hi: float) -> None:
    ok = not isinstance(value, bool) and isinstance(value, Real) and math.isfinite(float(value))
    if not ok or not lo <= float(value) <= hi:
        interval = f"[{lo}, {hi}]" if hi != math.inf else f"[{lo}, inf)"
        raise ConfigError(f"{name}: expected a finite real number in {interval}, got {value!r}")
