"""Rollouts of a discrete-action policy in a user's Gymnasium environment, scored against held-out
demonstrations (docs/own_data.md#rollouts-in-your-environment).

Two modes, picked by what the data knows:

- **paired** (every held-out episode has a reset seed): each held-out demonstration is replayed
  from its own initial state (``env.reset(seed=its seed)``, checked against its first
  observation), the policy acts as the demonstration's demonstrator, and the rollout is compared
  with that demonstration step by step: Fréchet, Hausdorff, and KL(demonstration || rollout) of
  their state sets (the metrics of the built-in CartPole evaluation, docs/protocol.md);
- **distribution** (no reset seeds): the initial states of the demonstrations cannot be
  reproduced, so no rollout has a demonstration to be compared with step by step. Each
  demonstrator's policy is rolled out from seeded resets, and only the pooled states are compared.
  The per-episode metrics are ``None`` and named, with the reason, in ``not_computable``.

In both modes each demonstrator gets one pooled score, KL(its held-out states || the pooled states
of its rollouts), and every rollout its environment return (sum of the env's rewards).

Rollouts are as deterministic as the policy: the module takes the action ``act`` returns and
samples nothing. The benchmark's policies are greedy (``argmax_a Q_i(s, a)``,
:meth:`droid_rl.evaluation.LearnedModel.act`), so a rollout is fixed by the env and its reset
seed; a sampling policy has to seed its own generator.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import gymnasium as gym
import numpy as np
from tensordict import TensorDictBase

from droid_rl.data import DemonstrationSet, check_env, make_demonstrations
from droid_rl.errors import ConfigError, DemonstrationError, DroidInputError
from droid_rl.evaluation.metrics import (
    frechet_distance,
    hausdorff_distance,
    kde_kl_divergence,
)
from droid_rl.evaluation.rollout import Rollout

__all__ = [
    "POOLED_STATES_CAP",
    "TRAJECTORY_METRICS",
    "ActFn",
    "DemonstratorScore",
    "EpisodeScore",
    "RolloutScores",
    "rollout_episode",
    "score_rollouts",
]

#: ``act(observations [k, obs_dim] float32, demonstrators [k] int64) -> actions [k]`` (integers in
#: ``0..n_actions-1``; a numpy array, a tensor or a list): the CartPole domain's convention, so a
#: method's per-demonstrator policy, a reference policy or a downstream one plugs in unchanged. Here
#: ``k`` is always 1 (episodes run one after another, in the one env).
ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
Mode = Literal["paired", "distribution"]
#: The per-episode metrics of the paired mode.
TRAJECTORY_METRICS = ("frechet", "hausdorff", "kl")
#: Largest pooled state set compared by KDE-KL: above it a seeded subsample of this many states
#: stands in (the KDE costs memory quadratic in the number of states).
POOLED_STATES_CAP = 5000

_NO_SEEDS = (
    "no reset seeds: the rollout does not start from a demonstration's initial state, so no "
    "demonstration is paired with it"
)
_FORCED = (
    "distribution mode was asked for: the rollout starts from a seeded reset, not from a "
    "demonstration's initial state, so no demonstration is paired with it"
)
_NO_REWARDS = "the demonstrations carry no rewards"
# the first observation after a reset with the demonstration's seed must equal the recorded one;
# a tolerance only for float32 storage of a float64 env's observations
_FIRST_OBS_ATOL = 1e-6


@dataclass(frozen=True)
class EpisodeScore:
    """One rollout and, in paired mode, the held-out demonstration it replays.

    Attributes:
        demonstrator: whose policy acted (the demonstrator id of the data).
        mode: ``"paired"`` or ``"distribution"``.
        reset_seed: the seed of ``env.reset``.
        episode: the paired demonstration's episode id; ``None`` in distribution mode.
        env_return: the rollout's return, the sum of the env's rewards (the env's reward unit).
        length: the rollout's steps.
        terminated: the rollout ended in a terminal state (not by truncation or ``max_steps``).
        frechet: discrete Fréchet distance between the rollout's and the demonstration's state
            sequences (state units); ``None`` where not computable.
        hausdorff: undirected Hausdorff distance between the two state sets (state units).
        kl: KL(demonstration || rollout) of the two state sets, Gaussian KDE (nats).
        demonstration_return: the paired demonstration's return (sum of its ``("next",
            "reward")``); ``None`` without rewards or without a paired demonstration.
        not_computable: ``{field: why}`` for every field above that is ``None``.
    """

    demonstrator: int
    mode: Mode
    reset_seed: int
    episode: int | None
    env_return: float
    length: int
    terminated: bool
    frechet: float | None
    hausdorff: float | None
    kl: float | None
    demonstration_return: float | None
    not_computable: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class DemonstratorScore:
    """The rollouts of one demonstrator's policy against its held-out states, pooled.

    Attributes:
        demonstrator: the demonstrator id.
        kl: KL(held-out states || rollout states), Gaussian KDE over the pooled sets (nats); each
            set at most :data:`POOLED_STATES_CAP` states (a seeded subsample beyond).
        n_rollouts: rollouts pooled.
        n_rollout_states, n_demonstration_states: states in the two pooled sets, before any
            subsampling (an episode of ``T`` steps visits ``T + 1`` states).
        mean_env_return: mean of the rollouts' env returns.
        mean_demonstration_return: mean return of its held-out demonstrations (sum of their
            ``("next", "reward")``); ``None`` where the data carries no rewards.
    """

    demonstrator: int
    kl: float
    n_rollouts: int
    n_rollout_states: int
    n_demonstration_states: int
    mean_env_return: float
    mean_demonstration_return: float | None


@dataclass(frozen=True, eq=False)  # it holds the rollouts' arrays, which have no truth value
class RolloutScores:
    """What :func:`score_rollouts` measured.

    Attributes:
        mode: ``"paired"`` or ``"distribution"``.
        episodes: one :class:`EpisodeScore` per rollout, in the order they ran (paired: the
            held-out episodes in storage order; distribution: demonstrator by demonstrator).
        demonstrators: one :class:`DemonstratorScore` per demonstrator scored, in id order.
        rollouts: the rollouts themselves, aligned with ``episodes``.
        max_steps: the rollouts' step cap.
        seed: the seed given (distribution mode's resets derive from it).
    """

    mode: Mode
    episodes: tuple[EpisodeScore, ...]
    demonstrators: tuple[DemonstratorScore, ...]
    rollouts: tuple[Rollout, ...]
    max_steps: int
    seed: int

    @property
    def not_computable(self) -> dict[str, str]:
        """``{field: why}`` of the per-episode fields that no rollout could compute."""
        out: dict[str, str] = {}
        for row in self.episodes:
            for name, why in row.not_computable.items():
                out.setdefault(name, why)
        return {k: v for k, v in out.items() if all(k in r.not_computable for r in self.episodes)}


# ---- the environment and the policy ------------------------------------------------------------


def _make_env(env) -> tuple[gym.Env, bool]:
    """``env`` made, and whether this module made it (and closes it): an id or spec is made with
    ``gym.make``, a zero-argument callable is called once, an Env is taken as it is."""
    if isinstance(env, gym.Env):
        return env, False
    if isinstance(env, (str, gym.envs.registration.EnvSpec)):
        try:
            return gym.make(env), True
        except gym.error.Error as err:
            name = env if isinstance(env, str) else env.id
            raise ConfigError(
                f"env: {name!r} is not a Gymnasium environment that can be made here ({err})"
            ) from None
    if callable(env):
        made = env()
        if not isinstance(made, gym.Env):
            raise ConfigError(
                f"env: the callable returned {type(made).__name__}; expected a gymnasium.Env"
            )
        return made, True
    raise ConfigError(
        "env: expected a Gymnasium env id, EnvSpec, gymnasium.Env or a callable making one, got "
        f"{type(env).__name__}"
    )


def _action(act: ActFn, obs: np.ndarray, demonstrator: int, n_actions: int) -> int:
    """The one action ``act`` takes at ``obs`` [obs_dim], checked."""
    # a copy, so that a policy writing into its input cannot change the recorded states
    raw = act(obs[None].copy(), np.array([demonstrator], dtype=np.int64))
    try:
        out = np.asarray(raw).reshape(-1)
    except (TypeError, ValueError) as err:
        raise DroidInputError(
            f"act: expected an array of 1 action for 1 observation, got {type(raw).__name__}"
        ) from err
    if out.shape != (1,):
        raise DroidInputError(
            f"act: expected 1 action for 1 observation (shape [1]), got shape {out.shape}"
        )
    a = out[0]
    integral = out.dtype.kind in "iub" or (out.dtype.kind == "f" and float(a).is_integer())
    if not integral or not 0 <= int(a) < n_actions:
        raise DroidInputError(
            f"act: expected an integer action in 0..{n_actions - 1}, got {a.item()!r}"
        )
    return int(a)


def _observation(obs, obs_dim: int) -> np.ndarray:
    arr = np.asarray(obs, dtype=np.float32)
    if arr.shape != (obs_dim,):
        raise DemonstrationError(
            f"env: returned an observation of shape {arr.shape}; the data has ({obs_dim},)"
        )
    return arr


def rollout_episode(
    act: ActFn,
    env: gym.Env,
    *,
    demonstrator: int,
    reset_seed: int,
    max_steps: int,
    n_actions: int | None = None,
) -> Rollout:
    """One episode of ``act`` acting as ``demonstrator``, from ``env.reset(seed=reset_seed)``.

    Args:
        act: the policy, :data:`ActFn`.
        env: a Gymnasium env with a ``Discrete`` action space and ``Box`` observations.
        demonstrator: the demonstrator id passed to ``act``.
        reset_seed: the seed of ``env.reset``.
        max_steps: cut the episode after this many steps (it also ends at termination and at
            the env's own truncation).
        n_actions: the action set size (default: the env's ``action_space.n``).

    Returns:
        The :class:`~droid_rl.evaluation.Rollout`: ``observations`` float32 ``[T + 1, obs_dim]``
        (the reset observation first), ``actions`` ``[T]``, ``rewards`` ``[T]``;
        ``info["reset_seed"]`` is the seed.

    Raises:
        DroidInputError: ``act: ...`` for an output that is not one action in the action set.
        DemonstrationError: ``env: ...`` for an observation that is not a vector of the first
            one's shape.
    """
    n = int(env.action_space.n) if n_actions is None else int(n_actions)
    first, _ = env.reset(seed=int(reset_seed))
    obs = np.asarray(first, dtype=np.float32)
    if obs.ndim != 1:
        raise DemonstrationError(
            f"env: returned an observation of shape {obs.shape}; expected a vector [obs_dim]"
        )
    states, actions, rewards, terminated = [obs], [], [], False
    for _ in range(int(max_steps)):
        a = _action(act, obs, demonstrator, n)
        raw, reward, terminated, truncated, _ = env.step(a)
        obs = _observation(raw, len(states[0]))
        states.append(obs)
        actions.append(a)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return Rollout(
        np.stack(states),
        np.asarray(actions, dtype=np.int64),
        np.asarray(rewards, dtype=np.float64),
        bool(terminated),
        {"reset_seed": int(reset_seed)},
    )


# ---- the demonstrations ------------------------------------------------------------------------


def _as_set(heldout, reset_seeds, n_actions: int) -> DemonstrationSet:
    if isinstance(heldout, DemonstrationSet):
        if reset_seeds is not None:
            raise ConfigError(
                "reset_seeds: a DemonstrationSet carries its own (heldout.reset_seeds); give "
                "reset_seeds only with a TensorDict"
            )
        return heldout
    if not isinstance(heldout, TensorDictBase):
        raise DemonstrationError(
            "heldout: expected a DemonstrationSet or a TensorDict in the schema layout "
            f"(docs/schema.md), got {type(heldout).__name__}"
        )
    demos = make_demonstrations(heldout, n_actions=n_actions)
    episodes = {int(e) for e in np.unique(demos["episode"].numpy())}
    seeds = None
    if reset_seeds is not None:
        try:
            seeds = {int(k): int(v) for k, v in dict(reset_seeds).items()}
        except (TypeError, ValueError):
            raise DemonstrationError(
                f"reset_seeds: expected {{episode id: integer seed}}, got {reset_seeds!r}"
            ) from None
        missing = sorted(episodes - set(seeds))
        if missing:
            raise DemonstrationError(
                f"reset_seeds: no seed for episodes {missing[:5]}; expected one per held-out "
                "episode (or None for the distribution mode)"
            )
        seeds = {e: seeds[e] for e in episodes}
    n_demo = int(demos["demonstrator"].max()) + 1
    return DemonstrationSet(
        demos=demos,
        n_actions=n_actions,
        obs_dim=int(demos["observation"].shape[1]),
        demonstrators=tuple(str(i) for i in range(n_demo)),
        reset_seeds=seeds,
        has_rewards=("next", "reward") in demos.keys(True),
    )


@dataclass
class _Demo:
    episode: int
    demonstrator: int
    states: np.ndarray  # [T + 1, obs_dim]
    ret: float | None


def _demonstrations(dset: DemonstrationSet, wanted: set[int] | None) -> list[_Demo]:
    """The held-out episodes, in storage order, each with its ``T + 1`` states."""
    d = dset.demos
    episode, who, step = d["episode"].numpy(), d["demonstrator"].numpy(), d["step"].numpy()
    obs, nxt = d["observation"].numpy(), d["next", "observation"].numpy()
    reward = d["next", "reward"].numpy().reshape(-1) if dset.has_rewards else None
    out = []
    for e in dset.episodes():
        sel = np.flatnonzero(episode == e)
        sel = sel[np.argsort(step[sel], kind="stable")]
        w = int(who[sel[0]])
        if wanted is not None and w not in wanted:
            continue
        states = np.concatenate([obs[sel], nxt[sel[-1:]]])
        out.append(_Demo(int(e), w, states, None if reward is None else float(reward[sel].sum())))
    return out


def _cap(states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if len(states) <= POOLED_STATES_CAP:
        return states
    return states[np.sort(rng.choice(len(states), POOLED_STATES_CAP, replace=False))]


# ---- scoring -----------------------------------------------------------------------------------


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def score_rollouts(
    act: ActFn,
    env,
    heldout: DemonstrationSet | TensorDictBase,
    *,
    max_steps: int,
    seed: int = 0,
    reset_seeds: Mapping[int, int] | None = None,
    mode: Literal["auto", "paired", "distribution"] = "auto",
    rollouts_per_demonstrator: int | None = None,
    demonstrators: Sequence[int] | None = None,
) -> RolloutScores:
    """Roll ``act`` out in ``env`` and score it against the held-out demonstrations.

    Args:
        act: the policy, :data:`ActFn`: ``act(observations [1, obs_dim], demonstrators [1]) ->
            actions [1]``; it acts as demonstrator ``i`` when given ``i``.
        env: a Gymnasium env id (``"CartPole-v1"``), an ``EnvSpec``, a ``gymnasium.Env``, or a
            zero-argument callable making one; checked against the data by
            :func:`~droid_rl.data.check_env`. An env made here is closed at the end; one given is
            left open.
        heldout: the held-out demonstrations: a :class:`~droid_rl.data.DemonstrationSet` (a
            split's ``heldout``; its ``reset_seeds`` are used), or a TensorDict in the schema
            layout (docs/schema.md; its action set is the env's).
        max_steps: rollout step cap, the demonstrations' own cap (a rollout also ends at
            termination or the env's truncation).
        seed: distribution mode's ``j``-th rollout of every demonstrator resets with ``seed + j``
            (the same initial states for every demonstrator, so their rows differ by the policy
            only). Paired mode resets with the demonstrations' seeds and does not use it, but for
            the subsample of a pooled set beyond :data:`POOLED_STATES_CAP`.
        reset_seeds: ``{episode id: seed}`` for every episode of a TensorDict ``heldout`` (``None``:
            not known).
        mode: ``"auto"`` is paired where the reset seeds are known, distribution otherwise;
            ``"distribution"`` forces it; ``"paired"`` refuses data without seeds.
        rollouts_per_demonstrator: distribution mode's rollouts per demonstrator (default: as many
            as it has held-out episodes).
        demonstrators: score only these demonstrator ids (default: all).

    Returns:
        The :class:`RolloutScores`.

    Raises:
        ConfigError: a bad ``env``, ``mode``, ``max_steps``, ``seed`` or
            ``rollouts_per_demonstrator``; ``mode="paired"`` without reset seeds.
        DemonstrationError: ``env: ...`` where its spaces or bounds do not fit the data;
            ``reset_seeds: ...`` where a seed does not reset the env to its demonstration's first
            ``observation``; a TensorDict not in the schema.
        DroidInputError: ``act: ...`` for an output that is not one action in the action set.
    """
    max_steps = _check_int(max_steps, "max_steps", 1)
    seed = _check_int(seed, "seed", 0)
    if mode not in ("auto", "paired", "distribution"):
        raise ConfigError(f"mode: expected 'auto', 'paired' or 'distribution', got {mode!r}")
    if rollouts_per_demonstrator is not None:
        rollouts_per_demonstrator = _check_int(
            rollouts_per_demonstrator, "rollouts_per_demonstrator", 1
        )
    made, owned = _make_env(env)
    try:
        if isinstance(heldout, DemonstrationSet):
            n_actions = heldout.n_actions
        elif isinstance(made.action_space, gym.spaces.Discrete):
            n_actions = int(made.action_space.n)  # a TensorDict's action set is the env's
        else:
            raise DemonstrationError(
                f"env: its action space is {made.action_space}; expected Discrete actions"
            )
        dset = _as_set(heldout, reset_seeds, n_actions)
        if dset.feature_shape is not None:
            raise DemonstrationError(
                "action_features: rollouts take Box observations only; the data has per-action "
                "features"
            )
        check_env(dset, made)
        wanted = None if demonstrators is None else {int(d) for d in demonstrators}
        if wanted is not None and not wanted <= set(range(dset.n_demonstrators)):
            raise ConfigError(
                f"demonstrators: expected ids in 0..{dset.n_demonstrators - 1}, got "
                f"{sorted(wanted)}"
            )
        demos = _demonstrations(dset, wanted)
        if mode == "paired" and dset.reset_seeds is None:
            raise ConfigError(
                "mode: 'paired' needs every held-out episode's reset seed; the data has none"
            )
        chosen: Mode = (
            "paired" if mode != "distribution" and dset.reset_seeds is not None else "distribution"
        )
        if chosen == "paired":
            rows, rollouts = _paired(act, made, dset, demos, max_steps)
        else:
            rows, rollouts = _distribution(
                act, made, dset, demos, max_steps, seed, rollouts_per_demonstrator
            )
    finally:
        if owned:
            made.close()
    pooled = _pooled(demos, rows, rollouts, np.random.default_rng(seed))
    return RolloutScores(chosen, tuple(rows), pooled, tuple(rollouts), max_steps, seed)


def _paired(act, env, dset, demos, max_steps):
    rows, rollouts = [], []
    for demo in demos:
        s = int(dset.reset_seeds[demo.episode])
        r = rollout_episode(
            act, env, demonstrator=demo.demonstrator, reset_seed=s, max_steps=max_steps,
            n_actions=dset.n_actions,
        )
        first = demo.states[0]
        if not np.allclose(r.observations[0], first, rtol=0.0, atol=_FIRST_OBS_ATOL):
            raise DemonstrationError(
                f"reset_seeds: episode {demo.episode}'s seed {s} resets the env to "
                f"{np.array2string(r.observations[0], precision=4)}, but the demonstration's first "
                f"observation is {np.array2string(first, precision=4)}; the seeds or the env are "
                "not the ones the data was recorded with"
            )
        missing = {} if demo.ret is not None else {"demonstration_return": _NO_REWARDS}
        rows.append(EpisodeScore(
            demonstrator=demo.demonstrator,
            mode="paired",
            reset_seed=s,
            episode=demo.episode,
            env_return=r.total_reward,
            length=r.length,
            terminated=r.terminated,
            frechet=frechet_distance(r.observations, demo.states),
            hausdorff=hausdorff_distance(r.observations, demo.states),
            kl=kde_kl_divergence(demo.states, r.observations),
            demonstration_return=demo.ret,
            not_computable=missing,
        ))
        rollouts.append(r)
    return rows, rollouts


def _distribution(act, env, dset, demos, max_steps, seed, per_demonstrator):
    count: dict[int, int] = {}
    for demo in demos:
        count[demo.demonstrator] = count.get(demo.demonstrator, 0) + 1
    why = _NO_SEEDS if dset.reset_seeds is None else _FORCED
    missing = {m: why for m in (*TRAJECTORY_METRICS, "episode", "demonstration_return")}
    rows, rollouts = [], []
    for d in sorted(count):
        for j in range(per_demonstrator or count[d]):
            r = rollout_episode(
                act, env, demonstrator=d, reset_seed=seed + j, max_steps=max_steps,
                n_actions=dset.n_actions,
            )
            rows.append(EpisodeScore(
                demonstrator=d,
                mode="distribution",
                reset_seed=seed + j,
                episode=None,
                env_return=r.total_reward,
                length=r.length,
                terminated=r.terminated,
                frechet=None,
                hausdorff=None,
                kl=None,
                demonstration_return=None,
                not_computable=dict(missing),
            ))
            rollouts.append(r)
    return rows, rollouts


def _pooled(demos, rows, rollouts, rng) -> tuple[DemonstratorScore, ...]:
    out = []
    for d in sorted({demo.demonstrator for demo in demos}):
        own = [demo for demo in demos if demo.demonstrator == d]
        expert = np.concatenate([demo.states for demo in own])
        returns = [demo.ret for demo in own]
        mine = [k for k, row in enumerate(rows) if row.demonstrator == d]
        visited = np.concatenate([rollouts[k].observations for k in mine])
        out.append(DemonstratorScore(
            demonstrator=d,
            kl=kde_kl_divergence(_cap(expert, rng), _cap(visited, rng)),
            n_rollouts=len(mine),
            n_rollout_states=len(visited),
            n_demonstration_states=len(expert),
            mean_env_return=float(np.mean([rows[k].env_return for k in mine])),
            mean_demonstration_return=(
                None if None in returns else float(np.mean(returns))
            ),
        ))
    return tuple(out)
