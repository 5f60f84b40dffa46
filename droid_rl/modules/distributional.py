"""Dueling, distributional (C51) Q networks for offline CQL, wrapped as TorchRL actors (docs/method.md#cql).

Layout of the network output (``"action_value"``), following the convention of TorchRL's
:class:`~torchrl.modules.DistributionalQValueActor` and
:class:`~torchrl.objectives.DistributionalDQNLoss`:

- ``n_atoms > 1``: **log**-probabilities ``[*B, n_atoms, n_actions]`` (atoms on dim ``-2``,
  actions last; ``log_softmax`` over the atoms), so ``exp()`` summed over the atoms is 1 for every
  action. The actor is built with ``make_log_softmax=False``: the network already normalises.
- ``n_atoms == 1``: plain Q values ``[*B, n_actions]`` (the :class:`~torchrl.modules.QValueActor`
  convention), i.e. an ordinary (dueling or plain) DQN head.

Value/advantage combination (Wang et al. 2016; per atom as in Rainbow, Hessel et al. 2018), on the
*logits* before the softmax over atoms::

    logits[b, z, a] = V[b, z] + A[b, z, a] - mean_a' A[b, z, a']

Two input variants:

- *vector* input (CartPole): ``observation [*B, obs_dim]`` -> a shared MLP torso (``hidden``
  layers, GELU) -> a value head (``n_atoms`` outputs) and an advantage head
  (``n_atoms * n_actions``) when dueling, or a single Q head (``n_atoms * n_actions``) when not.
  With ``n_atoms=1, dueling=False`` the network *is*
  ``torchrl.modules.MLP(obs_dim, n_actions, num_cells=hidden, activation_class=nn.GELU)``.
- *per-action features* (Mars): ``observation [*B, obs_dim]`` and ``action_features [*B, A, F]``.
  The value stream is an MLP of the state alone; the advantage stream is one MLP applied to
  ``concat[observation, action_features[..., a, :]]`` for all ``A`` actions at once, with weights
  shared across actions (so it works for any ``A``, e.g. 4096).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Integral, Real

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import MLP, DistributionalQValueActor, QValueActor

from droid_rl.errors import ConfigError, DroidInputError

__all__ = [
    "DuelingDistributionalQNet",
    "dueling_combine",
    "make_cql_actor",
    "make_support",
]


def dueling_combine(
    value: torch.Tensor | None, advantage: torch.Tensor, action_dim: int = -1
) -> torch.Tensor:
    """Combine value and advantage streams: ``value + advantage - mean_a(advantage)``.

    Args:
        value: ``[*B, n_atoms]`` state-value logits, or ``None`` for a plain (non-dueling) head, in
            which case ``advantage`` is returned unchanged.
        advantage: advantage logits, ``[*B, n_atoms, A]`` (TorchRL layout, ``action_dim=-1``) or
            ``[*B, A, n_atoms]`` (``action_dim=-2``).
        action_dim: the dimension of ``advantage`` that indexes actions (``-1`` or ``-2``).

    Returns:
        logits shaped like ``advantage``. The mean over actions is subtracted so that V and A are
        identifiable: adding any constant (per atom) to all advantages leaves the result unchanged.
    """
    if value is None:
        return advantage
    return value.unsqueeze(action_dim) + advantage - advantage.mean(dim=action_dim, keepdim=True)


def make_support(v_min: float, v_max: float, n_atoms: int) -> torch.Tensor:
    """Evenly spaced C51 support ``linspace(v_min, v_max, n_atoms)``, shape ``[n_atoms]``.

    The atoms are in return units (discounted sums of rewards).

    Raises:
        ConfigError: ``n_atoms`` not an integer >= 2, or ``v_min >= v_max`` / non-finite bounds.
    """
    _check_n_atoms(n_atoms)
    if n_atoms < 2:
        raise ConfigError(f"n_atoms: a support needs an integer >= 2 atoms, got {n_atoms!r}")
    _check_bounds(v_min, v_max)
    return torch.linspace(float(v_min), float(v_max), int(n_atoms))


def _check_n_atoms(n_atoms: object) -> None:
    if isinstance(n_atoms, bool) or not isinstance(n_atoms, Integral) or n_atoms < 1:
        raise ConfigError(
            f"n_atoms: expected an integer >= 1 (1 = plain Q head, >= 2 = C51), got {n_atoms!r}"
        )


def _check_bounds(v_min: object, v_max: object) -> None:
    for name, v in (("v_min", v_min), ("v_max", v_max)):
        if isinstance(v, bool) or not isinstance(v, Real) or not math.isfinite(v):
            raise ConfigError(f"{name}: expected a finite real number, got {v!r}")
    if not v_min < v_max:
        raise ConfigError(f"v_min, v_max: expected v_min < v_max, got v_min={v_min}, v_max={v_max}")


def _check_pos_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
        raise ConfigError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


class DuelingDistributionalQNet(nn.Module):
    """Dueling C51 Q network for vector observations or ``[state, per-action features]`` input.

    Args:
        obs_dim: size of ``observation`` (CartPole 4, Mars 9).
        n_actions: number of discrete actions ``A``. With ``feature_dim`` set the weights do not
            depend on it and any ``A`` of ``action_features`` is accepted (e.g. one action at a
            time); the actor's spec still uses ``n_actions``.

    Keyword Args:
        feature_dim: ``F`` of ``action_features [*B, A, F]``; ``None`` (default) for vector input.
        n_atoms: atoms of the return distribution; ``1`` gives a plain scalar Q head.
        dueling: separate value and advantage streams (``True``) or a single Q head.
        hidden: hidden layer sizes (``MLP`` num_cells), default two layers of 64.
        activation: activation class, default :class:`torch.nn.GELU`.

    Forward:
        ``observation [*B, obs_dim]`` (and ``action_features [*B, A, F]``) ->
        ``n_atoms > 1``: log-probabilities ``[*B, n_atoms, A]``; ``n_atoms == 1``: Q ``[*B, A]``.
    """

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        *,
        feature_dim: int | None = None,
        n_atoms: int = 51,
        dueling: bool = True,
        hidden: Sequence[int] = (64, 64),
        activation: type[nn.Module] = nn.GELU,
    ) -> None:
        super().__init__()
        obs_dim = _check_pos_int("obs_dim", obs_dim)
        n_actions = _check_pos_int("n_actions", n_actions)
        _check_n_atoms(n_atoms)
        if feature_dim is not None:
            feature_dim = _check_pos_int("feature_dim", feature_dim)
        if isinstance(hidden, (str, bytes)) or not isinstance(hidden, Sequence) or not hidden:
            raise ConfigError(
                f"hidden: expected a non-empty sequence of positive ints, got {hidden!r}"
            )
        hidden = tuple(_check_pos_int("hidden", h) for h in hidden)
        self.obs_dim, self.n_actions, self.n_atoms = obs_dim, n_actions, int(n_atoms)
        self.feature_dim, self.dueling, self.hidden = feature_dim, bool(dueling), hidden
        n_atoms = self.n_atoms

        if feature_dim is None:
            # Shared torso for both streams (the dueling architecture's common feature layer); the
            # streams are linear heads on it, so the 1-atom plain head is exactly torchrl's MLP.
            self.torso = MLP(
                in_features=obs_dim,
                out_features=hidden[-1],
                num_cells=list(hidden[:-1]),
                activation_class=activation,
                activate_last_layer=True,
            )
            # outputs laid out [A, n_atoms] (action-major), see _streams_actions_first
            self.advantage_head = nn.Linear(hidden[-1], n_atoms * n_actions)
            self.value_head = nn.Linear(hidden[-1], n_atoms) if self.dueling else None
        else:
            # Per-action stream on concat[state, features(s, a)]. Its first Linear is split into a
            # state part and a feature part (W [s; f] + b = W_s s + W_f f + b): the same function as
            # one Linear on the concatenation, without materialising the state repeated A times.
            self.adv_state_in = nn.Linear(obs_dim, hidden[0])
            self.adv_feature_in = nn.Linear(feature_dim, hidden[0], bias=False)
            self.adv_act = activation()
            self.adv_rest = MLP(
                in_features=hidden[0],
                out_features=n_atoms,
                num_cells=list(hidden[1:]),
                activation_class=activation,
            )
            # Value from the state alone (the advantages carry all action dependence).
            self.value_net = (
                MLP(
                    in_features=obs_dim,
                    out_features=n_atoms,
                    num_cells=list(hidden),
                    activation_class=activation,
                )
                if self.dueling
                else None
            )

    @property
    def advantage_output_layer(self) -> nn.Linear:
        """The last Linear of the advantage (or plain Q) stream; its bias shifts every advantage."""
        if self.feature_dim is None:
            return self.advantage_head
        return self.adv_rest[-1]

    def _check_inputs(
        self, observation: torch.Tensor, action_features: torch.Tensor | None
    ) -> None:
        if observation.ndim < 1 or observation.shape[-1] != self.obs_dim:
            raise DroidInputError(
                f"observation: expected shape [*B, {self.obs_dim}], got {tuple(observation.shape)}"
            )
        if self.feature_dim is None:
            if action_features is not None:
                raise DroidInputError(
                    "action_features: this network takes vector observations only "
                    "(feature_dim=None)"
                )
            return
        if action_features is None:
            raise DroidInputError(f"action_features: required, shape [*B, A, {self.feature_dim}]")
        # A is free (the weights are shared across actions), only *B and F must match.
        batch = tuple(observation.shape[:-1])
        shape = tuple(action_features.shape)
        if (
            len(shape) != len(batch) + 2
            or shape[: len(batch)] != batch
            or shape[-1] != self.feature_dim
        ):
            raise DroidInputError(
                f"action_features: expected shape [{', '.join(map(str, batch))}, A, "
                f"{self.feature_dim}] ([*B, A, F]), got {list(shape)}"
            )

    def _streams_actions_first(
        self, observation: torch.Tensor, action_features: torch.Tensor | None
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        # Internally the advantages are [*B, A, n_atoms]: the softmax then runs over the
        # contiguous last dimension, about 3x faster (forward and backward) than over dim -2
        # of [*B, n_atoms, A].
        self._check_inputs(observation, action_features)
        if self.feature_dim is None:
            h = self.torso(observation)
            adv = self.advantage_head(h).unflatten(-1, (self.n_actions, self.n_atoms))
            value = self.value_head(h) if self.value_head is not None else None
            return value, adv
        # [*B, 1, H] + [*B, A, H]: the state part is broadcast over the A actions.
        h = self.adv_state_in(observation).unsqueeze(-2) + self.adv_feature_in(action_features)
        adv = self.adv_rest(self.adv_act(h))  # [*B, A, n_atoms]
        value = self.value_net(observation) if self.value_net is not None else None
        return value, adv

    def streams(
        self, observation: torch.Tensor, action_features: torch.Tensor | None = None
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """The two streams before combination (logits, not normalised).

        Returns:
            ``(value [*B, n_atoms] or None when not dueling, advantage [*B, n_atoms, A])``.
        """
        value, adv = self._streams_actions_first(observation, action_features)
        return value, adv.transpose(-1, -2)

    def forward(
        self, observation: torch.Tensor, action_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``n_atoms > 1``: log-probs ``[*B, n_atoms, A]``; ``n_atoms == 1``: Q ``[*B, A]``.

        The distributional output is a transposed view of a contiguous ``[*B, A, n_atoms]`` tensor.
        """
        value, adv = self._streams_actions_first(observation, action_features)
        logits = dueling_combine(value, adv, action_dim=-2)  # [*B, A, n_atoms]
        if self.n_atoms == 1:
            return logits.squeeze(-1)
        return torch.log_softmax(logits, dim=-1).transpose(-1, -2)


    def logits(
        self, observation: torch.Tensor, action_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Combined logits before the softmax over atoms, ``[*B, A, n_atoms]`` (actions first).

        ``log_softmax(logits, -1)`` is :meth:`forward`'s output (transposed); a loss that needs the
        log-probabilities at one action and the expected values everywhere saves a pass over the
        ``[*B, A, n_atoms]`` block by taking ``softmax`` here instead of ``exp(log_softmax)``.
        """
        if self.feature_dim is None or not self.dueling:
            value, adv = self._streams_actions_first(observation, action_features)
            return dueling_combine(value, adv, action_dim=-2)
        # V + A - mean_a A with A = last(h) affine, so mean_a A = last(mean_a h): the logits are
        # A plus a per-state shift [B, n_atoms], added in place in one pass (no separate mean and
        # combination passes over [B, A, n_atoms])
        h, last = self._last_hidden(observation, action_features)
        shift = self.value_net(observation) - last(h.mean(-2))
        return last(h).add_(shift.unsqueeze(-2))

    def _last_hidden(self, observation: torch.Tensor, action_features: torch.Tensor):
        """The advantage stream's last hidden layer at every action ``[B, A, H]`` and its output
        layer."""
        self._check_inputs(observation, action_features)
        # the state part added in place to the feature part (a Linear keeps its input, not output)
        h = self.adv_feature_in(action_features).add_(self.adv_state_in(observation).unsqueeze(-2))
        h = self.adv_act(h)
        layers = list(self.adv_rest)
        for layer in layers[:-1]:
            h = layer(h)
        return h, layers[-1]

    def at_action(
        self,
        observation: torch.Tensor,
        action_features: torch.Tensor | None = None,
        *,
        action: torch.Tensor,
    ) -> torch.Tensor:
        """The output at one action per state: ``action [B]`` -> log-probs ``[B, n_atoms]``
        (``n_atoms > 1``) or Q ``[B]`` (``n_atoms == 1``); equal to gathering :meth:`forward`.

        With per-action features the last advantage layer and the softmax run at that action
        only. Dueling needs ``mean_a A(s, a)``: the last layer is affine, so it is that layer
        applied to the mean of its inputs over the actions, and the hidden layers still see every
        action. Without dueling only the chosen action's feature row is evaluated.
        """
        index = action.reshape(-1, 1)
        if self.feature_dim is None:
            out = self.forward(observation)
            if self.n_atoms == 1:
                return out.gather(-1, index).squeeze(-1)
            return out.gather(-1, index.unsqueeze(-2).expand(-1, self.n_atoms, 1)).squeeze(-1)
        if not self.dueling:
            self._check_inputs(observation, action_features)
            action_features = action_features.gather(
                -2, index.unsqueeze(-1).expand(-1, 1, self.feature_dim))
            logits = self._streams_actions_first(observation, action_features)[1].squeeze(-2)
        else:
            h, last = self._last_hidden(observation, action_features)  # [B, A, H]
            h_a = h.gather(-2, index.unsqueeze(-1).expand(-1, 1, h.shape[-1])).squeeze(-2)
            logits = self.value_net(observation) + last(h_a) - last(h.mean(-2))  # [B, n_atoms]
        if self.n_atoms == 1:
            return logits.squeeze(-1)
        return torch.log_softmax(logits, dim=-1)


def make_cql_actor(
    obs_dim: int,
    n_actions: int,
    *,
    feature_dim: int | None = None,
    n_atoms: int = 51,
    v_min: float = -10.0,
    v_max: float = 10.0,
    dueling: bool = True,
    hidden: Sequence[int] = (64, 64),
    activation: type[nn.Module] = nn.GELU,
    observation_key: str = "observation",
    action_features_key: str = "action_features",
) -> DistributionalQValueActor | QValueActor:
    """Build a :class:`DuelingDistributionalQNet` wrapped as a TorchRL Q-value actor.

    ``n_atoms >= 2`` gives a :class:`~torchrl.modules.DistributionalQValueActor` over the support
    ``linspace(v_min, v_max, n_atoms)`` (buffer ``actor.support``); ``n_atoms == 1`` a
    :class:`~torchrl.modules.QValueActor` (``v_min``/``v_max`` unused but still validated).
    The action spec is ``Categorical(n_actions)``: actions are int64 indices ``[*B]``.

    In keys: ``observation_key`` (and ``action_features_key`` when ``feature_dim`` is set).
    Out keys: ``"action"`` (greedy, argmax of the expected value), ``"action_value"`` (layout in
    the module docstring) and, for ``n_atoms == 1``, ``"chosen_action_value"`` ``[*B, 1]``.

    Raises:
        ConfigError: bad sizes, ``n_atoms`` not an integer >= 1, ``v_min >= v_max``.
    """
    _check_n_atoms(n_atoms)
    _check_bounds(v_min, v_max)
    net = DuelingDistributionalQNet(
        obs_dim,
        n_actions,
        feature_dim=feature_dim,
        n_atoms=n_atoms,
        dueling=dueling,
        hidden=hidden,
        activation=activation,
    )
    in_keys = [observation_key] if feature_dim is None else [observation_key, action_features_key]
    module = TensorDictModule(net, in_keys=in_keys, out_keys=["action_value"])
    spec = Categorical(n_actions)
    if n_atoms == 1:
        return QValueActor(module, in_keys=in_keys, spec=spec)
    return DistributionalQValueActor(
        module,
        support=make_support(v_min, v_max, n_atoms),
        in_keys=in_keys,
        spec=spec,
        make_log_softmax=False,  # the network already returns log_softmax over atoms
    )
