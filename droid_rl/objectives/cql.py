"""Offline conservative Q-learning with Rainbow parts (docs/method.md#cql): distributional, dueling, double.

:class:`DistributionalCQLLoss` is a TorchRL :class:`~torchrl.objectives.LossModule` in the style
of :class:`~torchrl.objectives.DiscreteCQLLoss` and
:class:`~torchrl.objectives.DistributionalDQNLoss`:
``_AcceptedKeys`` + ``set_keys``, ``in_keys``/``out_keys``, a target network made with
``convert_to_functional(..., create_target_params=True)`` (so TorchRL's ``SoftUpdate`` and
``HardUpdate`` drive it), and ``forward(tensordict)`` returning ``loss_qvalue``, ``loss_cql`` and
diagnostics. The objective to minimise is ``loss_qvalue + loss_cql`` (the CQL weight is already
inside ``loss_cql``).

Reduction to TorchRL's ``DiscreteCQLLoss`` (checked in ``tests/test_cql.py``): with a 1-atom,
non-dueling network and ``double=False`` the two losses are the same function of the batch:

- ``loss_qvalue = mean_b 0.5 * (Q(s, a) - y)^2``: TorchRL's ``0.5 * distance_loss(..., "l2")``,
  i.e. ``F.mse_loss(reduction="none")``, then ``_reduce_loss`` with ``reduction="mean"``; the TD(0)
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
from torch import nn
from torchrl.modules.models.models import DuelingCnnDQNet, DuelingMlpDQNet
from torchrl.modules.tensordict_module.actors import (
    DistributionalQValueModule,
    QValueModule,
)
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _cache_values, distance_loss

from droid_rl.errors import ConfigError, DroidInputError
from droid_rl.modules.distributional import DuelingDistributionalQNet
from droid_rl.modules.ensemble import host_checks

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
    return project_onto_support(next_probs, reward, not_terminal, gamma, support, support[0], support[-1])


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


def _is_dueling(module: nn.Module) -> bool:
    for sub in module.modules():
        if isinstance(sub, DuelingDistributionalQNet):
            return sub.dueling
        if isinstance(sub, (DuelingMlpDQNet, DuelingCnnDQNet)):
            return True
    return False


class DistributionalCQLLoss(LossModule):
    """Discrete CQL with a distributional (C51), dueling, double-Q value network.

    Args:
        value_network: a TorchRL Q-value actor writing ``"action_value"``: a
            :class:`~torchrl.modules.DistributionalQValueActor` (log-probs ``[B, n_atoms, A]``,
            buffer ``support``) for the distributional loss, or a
            :class:`~torchrl.modules.QValueActor` (Q ``[B, A]``) for the scalar one, e.g. from
            :func:`droid_rl.modules.distributional.make_cql_actor`. Actions are categorical indices.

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
        fast: the fast path (default): with a :class:`DuelingDistributionalQNet` the target
            network is evaluated at the double-Q picked next action only
            (:meth:`DuelingDistributionalQNet.at_action`), and the expected values come from one
            softmax over the atoms. ``False`` is the reference path: every network at every
            action through the actor. Both give the same losses and gradients
            (``tests/test_speed.py``).

    Input (batch ``[B]``): the network's in-keys (``"observation"``, and ``"action_features"``
    ``[B, A, F]`` for Mars) at the root and under ``"next"``; ``"action"`` int64 ``[B]``
    (``[B, 1]`` accepted); ``("next", "reward")`` ``[B, 1]``; ``("next", "terminated")`` and
    ``("next", "done")`` bool ``[B, 1]`` (only ``terminated`` stops bootstrapping).

    Output (batch ``[]``): ``loss_qvalue`` and ``loss_cql`` (scalars for ``reduction != "none"``),
    ``td_error`` ``[1]`` (mean squared TD error of the expected values, as in ``DiscreteCQLLoss``),
    ``pred_value`` (mean expected Q over the batch and all actions), ``target_value`` (mean expected
    target). The per-sample priority (key ``td_error``, ``[B, 1]``: the squared TD error, or for
    the distributional loss the cross-entropy, as ``DistributionalDQNLoss`` does) is written into
    the input tensordict, detached.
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
            reward: reward, read under ``"next"``. Defaults to ``"reward"``.
            done: episode end, read under ``"next"``. Defaults to ``"done"``.
            terminated: terminal ``s'`` (no bootstrap), read under ``"next"``.
                Defaults to ``"terminated"``.
        """

        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        priority: NestedKey = "td_error"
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
        fast: bool = True,
    ) -> None:
        self._in_keys = None
        super().__init__()
        self.fast = bool(fast)
        if not isinstance(value_network, TensorDictModuleBase) or "action_value" not in [
            unravel_key(k) for k in value_network.out_keys
        ]:
            raise ConfigError(
                "value_network: expected a TorchRL QValueActor / DistributionalQValueActor "
                "(a TensorDictModule writing 'action_value')"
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
        self._dueling = _is_dueling(value_network)
        self.register_buffer("gamma", torch.tensor(float(gamma)))
        self.register_buffer("cql_weight", torch.tensor(float(cql_weight)))

        # The loss only needs "action_value": run the actor's modules up to (not including) its
        # QValueModule, which would compute argmax/greedy actions (and, for the distributional
        # module, a host-syncing sanity check) that the loss recomputes from the values anyway.
        self.convert_to_functional(
            value_network, "value_network", create_target_params=self.delay_value
        )
        subs = list(getattr(value_network, "module", []))
        cut = next(
            (
                i
                for i, m in enumerate(subs)
                if isinstance(m, (QValueModule, DistributionalQValueModule))
            ),
            None,
        )
        # a plain list (or None), so nn.Module registers nothing twice: the modules' parameters are
        # the functional "value_network" params above
        self._value_head = subs[:cut] if cut else None
        # the fast path calls the network itself. It must stay out of nn.Module's registry (its
        # parameters are the functional ones swapped in by to_module), and nn.Module offers no
        # public way to hold an unregistered module but a __dict__ entry
        wrapper = next((m for m in value_network.modules() if isinstance(m, TensorDictModule)
                        and isinstance(m.module, DuelingDistributionalQNet)), None)
        self.__dict__["_qnet"] = None if wrapper is None else wrapper.module
        self._qnet_in_keys = None if wrapper is None else list(wrapper.in_keys)

    @property
    def dueling(self) -> bool:
        """Whether the value network combines value and advantage streams (a network property)."""
        return self._dueling

    # --- TorchRL plumbing ----------------------------------------------------------------------

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = {
            unravel_key(self.tensor_keys.action),
            unravel_key(("next", self.tensor_keys.reward)),
            # done is required as in TorchRL's DiscreteCQLLoss, though only terminated stops bootstrapping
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

    # _cache_values: TorchRL's own losses (DQNLoss, CQLLoss) cache their detached parameter views
    # with it; it is not public, and LossModule clears that cache (_erase_cache) whenever the
    # parameters move (.to, .cuda), which a functools cache would not know to do.
    @property
    @_cache_values
    def _cached_detached_target_value_params(self) -> TensorDictBase:
        return self.target_value_network_params.detach()

    @property
    @_cache_values
    def _cached_detached_value_params(self) -> TensorDictBase:
        # shares storage with the online parameters, so optimiser steps are seen through it
        return self.value_network_params.detach()

    @property
    @_cache_values
    def _online_slots(self) -> list[tuple[nn.Module, str, torch.Tensor]]:
        """``(module, attribute, tensor)`` for every online parameter and buffer: where the
        network holds it and the tensor the loss's parameter TensorDict holds."""
        slots = []
        for key, value in self.value_network_params.items(include_nested=True, leaves_only=True):
            *path, name = (key,) if isinstance(key, str) else key
            slots.append((self.value_network.get_submodule(".".join(path)), name, value))
        return slots

    def _online_in_place(self) -> bool:
        """Whether the network holds the online parameters themselves (the very tensors the
        optimiser steps): then it runs on them as it is, without :meth:`to_module`'s swap in and
        out (about a tenth of a CartPole step; same tensors, same numbers).
        ``convert_to_functional`` leaves the parameters in place, and the buffers as other tensor
        objects on the same memory; where anything else does not (a module changed by hand), the
        swap runs."""
        return all(_same_tensor(getattr(owner, name, None), value) for owner, name, value in self._online_slots)

    def _action_values(self, td: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        """Run the network with ``params`` on ``td`` (in place); return its ``action_value``."""
        with params.to_module(self.value_network, preserve_module_state=False):
            if self._value_head is None:
                self.value_network(td)
            else:
                for module in self._value_head:
                    td = module(td)
        return td.get(self.tensor_keys.action_value)

    # --- input checking ------------------------------------------------------------------------

    def _read_inputs(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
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

    # --- the loss ------------------------------------------------------------------------------

    def _online_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Online action values at ``s``, with gradient."""
        current = tensordict.select(*self.value_network.in_keys)
        return self._action_values(current, self.value_network_params)

    def _next_values(self, next_td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(target-network action values at s', online ones or None)``, no grad."""
        in_keys = self.value_network.in_keys
        with torch.no_grad():
            target = self._action_values(next_td.select(*in_keys), self._cached_detached_target_value_params)
            online_next = None
            if self.double and self.delay_value:
                online_next = self._action_values(next_td.select(*in_keys), self._cached_detached_value_params)
        return target, online_next

    @staticmethod
    def _actions_first(action_value: torch.Tensor) -> torch.Tensor:
        """``[B, n_atoms, A]`` -> ``[B, A, n_atoms]`` view (contiguous for our networks)."""
        return action_value.transpose(-1, -2)

    def value_target(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The bootstrapped target and the next action it uses (no gradient).

        Returns:
            ``(target, next_action)``: ``target`` is the projected distribution ``[B, n_atoms]``
            (distributional) or the scalar TD(0) target ``[B]``; ``next_action`` ``[B]`` is ``a*``
            (picked by the online network when ``double`` and ``delay_value``, else by the target;
            0 where ``s'`` is terminal, which is not evaluated).
        """
        _, reward, terminated = self._read_inputs(tensordict)
        return self._value_target(tensordict, reward, terminated)

    def _value_target(
        self,
        tensordict: TensorDictBase,
        reward: torch.Tensor,
        terminated: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        not_terminal = (~terminated.bool()).to(reward.dtype)
        # A terminal s' contributes nothing to the target, so the networks run on the live rows
        # only: half of every Mars batch (2-step episodes), where each row is 4096 actions wide.
        # Terminal rows get a = 0 and, distributionally, any distribution (all its atoms project
        # onto clip(r)).
        live = not_terminal.bool()
        batch = live.shape[0]
        next_action = torch.zeros(batch, dtype=torch.long, device=reward.device)
        with torch.no_grad():
            if self.distributional:
                n_atoms = self.support.numel()
                next_probs = torch.full((batch, n_atoms), 1.0 / n_atoms, dtype=reward.dtype, device=reward.device)
            else:
                next_value = torch.zeros_like(reward)
            if live.any():
                next_td = tensordict.get("next")
                all_live = bool(live.all())
                target_av, online_av = self._next_values(next_td if all_live else next_td[live])
                # the target in the reward's dtype under autocast too (a no-op in float32)
                target_av = target_av.to(reward.dtype)
                if self.distributional:
                    target_log_p = self._actions_first(target_av)  # [L, A, n_atoms]
                    target_q = target_log_p.exp() @ self.support  # [L, A]
                    if online_av is None:
                        pick_from = target_q
                    else:
                        pick_from = self._actions_first(online_av).exp() @ self.support
                    picked = pick_from.argmax(-1)
                    rows = torch.arange(picked.shape[0], device=picked.device)
                    next_probs[live] = target_log_p[rows, picked].exp()  # [L, n_atoms]
                else:
                    pick_from = online_av if online_av is not None else target_av
                    picked = pick_from.argmax(-1)
                    next_value[live] = target_av.gather(-1, picked.unsqueeze(-1)).squeeze(-1)
                next_action[live] = picked
            if self.distributional:
                target = categorical_projection(next_probs, reward, not_terminal, self.gamma, self.support)
            else:
                target = reward + self.gamma * not_terminal * next_value
        return target, next_action

    # --- the fast path ------------------------------------------------------------------------

    def _logits(self, tensordict: TensorDictBase, params: TensorDictBase, *, at_next: bool = False,
                rows: torch.Tensor | None = None) -> torch.Tensor:
        """The network's combined logits ``[B, A, n_atoms]`` with ``params`` (``rows``: a bool
        selection of the batch)."""
        inputs = [tensordict.get(("next", k) if at_next else k) for k in self._qnet_in_keys]
        if rows is not None:
            inputs = [t[rows] for t in inputs]
        # the detached online parameters are only ever used without gradient, where the
        # parameters themselves give the same numbers
        online = params is self.value_network_params or (
            params is self._cached_detached_value_params and not torch.is_grad_enabled())
        # (a traced step keeps the swap: Dynamo cannot trace the storage comparison)
        if online and not torch.compiler.is_compiling() and self._online_in_place():
            return self._qnet.logits(*inputs)
        with params.to_module(self.value_network, preserve_module_state=False):
            return self._qnet.logits(*inputs)

    def _expected(self, logits: torch.Tensor) -> torch.Tensor:
        """Expected values ``[B, A]`` from logits, computed as the reference path does
        (``exp(log_softmax) @ support``) so that the greedy pick is the same bit for bit."""
        if not self.distributional:
            return logits.squeeze(-1)
        return torch.log_softmax(logits, dim=-1).exp() @ self.support

    def _fast_value_target(self, tensordict: TensorDictBase, reward: torch.Tensor,
                           terminated: torch.Tensor) -> torch.Tensor:
        """:meth:`_value_target` with the target network at the picked action only."""
        not_terminal = (~terminated.bool()).to(reward.dtype)
        live = not_terminal.bool()
        batch = live.shape[0]
        # eager CPU: evaluate the live rows only (a data-dependent shape); elsewhere every row
        # (a terminal row's distribution projects onto clip(r) whatever it is)
        select = host_checks(live) and not bool(live.all())
        with torch.no_grad():
            if self.distributional:
                n_atoms = self.support.numel()
                next_probs = torch.full((batch, n_atoms), 1.0 / n_atoms, dtype=reward.dtype,
                                        device=reward.device)
            else:
                next_value = torch.zeros_like(reward)
            if not select or bool(live.any()):
                rows = live if select else None
                double = self.double and self.delay_value
                pick_params = (self._cached_detached_value_params if double
                               else self._cached_detached_target_value_params)
                pick_logits = self._logits(tensordict, pick_params, at_next=True, rows=rows)
                picked = self._expected(pick_logits).argmax(-1)
                if double:
                    inputs = [tensordict.get(("next", k)) for k in self._qnet_in_keys]
                    if rows is not None:
                        inputs = [t[rows] for t in inputs]
                    with self._cached_detached_target_value_params.to_module(
                            self.value_network, preserve_module_state=False):
                        at = self._qnet.at_action(*inputs, action=picked)  # [L, n_atoms] or [L]
                else:
                    at = pick_logits[torch.arange(picked.shape[0], device=picked.device), picked]
                    at = torch.log_softmax(at, -1) if self.distributional else at.squeeze(-1)
                at = at.to(reward.dtype)  # the target in the reward's dtype under autocast too
                if self.distributional:
                    if rows is None:
                        next_probs = at.exp()
                    else:
                        next_probs[rows] = at.exp()
                elif rows is None:
                    next_value = at
                else:
                    next_value[rows] = at
            if self.distributional:
                return categorical_projection(next_probs, reward, not_terminal, self.gamma,
                                              self.support)
            return reward + self.gamma * not_terminal * next_value

    def _fast_forward(self, tensordict: TensorDictBase) -> TensorDict:
        action, reward, terminated = self._read_inputs(tensordict)
        batch = action.shape[0]
        logits = self._logits(tensordict, self.value_network_params)  # [B, A, n_atoms]
        self._check_action_range(action, logits.shape[-2])
        target = self._fast_value_target(tensordict, reward, terminated)
        rows = torch.arange(batch, device=action.device)
        if self.distributional:
            # the cross-entropy reads the log-probabilities at the data action only; the CQL term
            # the expected values everywhere: one softmax over the atoms, no log_softmax + exp
            log_p_a = torch.log_softmax(logits[rows, action], dim=-1)  # [B, n_atoms]
            per_sample = -(target * log_p_a).sum(-1)
            q_all = torch.softmax(logits, dim=-1) @ self.support  # [B, A]
            return self._finish(tensordict, q_all, rows, action, target, per_sample)
        return self._finish(tensordict, logits.squeeze(-1), rows, action, target, None)

    def _finish(self, tensordict: TensorDictBase, q_all: torch.Tensor, rows: torch.Tensor,
                action: torch.Tensor, target: torch.Tensor,
                per_sample: torch.Tensor | None) -> TensorDict:
        """The losses and diagnostics from the expected values ``[B, A]`` and the target."""
        if self.distributional:
            target_value = target @ self.support  # expected value of the projected target [B]
            priority = per_sample.detach().unsqueeze(-1)
        else:
            target_value = target
        q_a = q_all[rows, action]
        td_error = (q_a.detach() - target_value).pow(2).unsqueeze(-1)  # [B, 1]
        if not self.distributional:
            per_sample = 0.5 * distance_loss(q_a, target_value, self.loss_function)
            priority = td_error
        tensordict.set(self.tensor_keys.priority, priority, inplace=True)

        loss_qvalue = self._reduce_loss(per_sample, tensordict=tensordict)
        # CQL regulariser on expected values: push all actions down (soft max), the data's up.
        gap = torch.logsumexp(q_all, dim=-1) - q_a
        loss_cql = self.cql_weight * self._reduce_loss(gap, tensordict=tensordict)
        return TensorDict(
            {
                "loss_qvalue": loss_qvalue,
                "loss_cql": loss_cql,
                "td_error": td_error.mean(0),
                "pred_value": q_all.detach().mean(),
                "target_value": target_value.mean(),
            },
            batch_size=[],
        )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute ``loss_qvalue``, ``loss_cql`` and diagnostics on a batch of transitions ``[B]``.

        Also writes the per-sample priority ``[B, 1]`` under ``tensor_keys.priority`` in the input.
        """
        if self.fast and self._qnet is not None:
            return self._fast_forward(tensordict)
        action, reward, terminated = self._read_inputs(tensordict)
        batch = action.shape[0]
        av = self._online_values(tensordict)
        self._check_action_range(action, av.shape[-1])
        target, _ = self._value_target(tensordict, reward, terminated)
        rows = torch.arange(batch, device=action.device)
        if not self.distributional:
            return self._finish(tensordict, av, rows, action, target, None)
        log_p = self._actions_first(av)  # [B, A, n_atoms]
        # cross-entropy to the projected target
        per_sample = -(target * log_p[rows, action]).sum(-1)
        q_all = log_p.exp() @ self.support  # [B, A] expected values, differentiable (CQL)
        return self._finish(tensordict, q_all, rows, action, target, per_sample)


def _same_tensor(held: object, wanted: torch.Tensor) -> bool:
    """Whether running a module that holds ``held`` is running it on ``wanted``: the very object for
    a parameter (its gradient must land on the tensor the optimiser steps), the same memory seen the
    same way for a buffer."""
    if held is wanted:
        return True
    if isinstance(wanted, nn.Parameter) or not isinstance(held, torch.Tensor) or isinstance(held, nn.Parameter):
        return False
    # is_set_to: the same storage, offset, sizes and strides
    return held.dtype == wanted.dtype and held.is_set_to(wanted)


def _check_real(name: str, value: object, lo: float, hi: float) -> None:
    ok = not isinstance(value, bool) and isinstance(value, Real) and math.isfinite(float(value))
    if not ok or not lo <= float(value) <= hi:
        interval = f"[{lo}, {hi}]" if hi != math.inf else f"[{lo}, inf)"
        raise ConfigError(f"{name}: expected a finite real number in {interval}, got {value!r}")
