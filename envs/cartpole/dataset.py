"""Offline heterogeneous CartPole demonstrations in the schema of ``docs/schema.md``.

All episodes (train and held-out, every demonstrator) are simulated in lockstep so that the planner
runs once per time step over every live episode; the default data set (60 episodes of up to 500
steps) takes a few seconds on one core.
"""

from __future__ import annotations

import numpy as np

from envs.cartpole import dynamics
from envs.cartpole.experts import (
    DEFAULT_BETA,
    DEFAULT_GAMMA,
    DEFAULT_HORIZON,
    action_probabilities,
    sample_actions,
)
from envs.errors import EnvInputError

SCHEMA_KEYS: tuple[str, ...] = (
    "observation",
    "action",
    "next/observation",
    "next/action",
    "next/terminated",
    "next/done",
    "demonstrator",
    "episode",
    "step",
)


def _check_count(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise EnvInputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def sample_initial_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """``[n, 4]`` float64 initial states, CartPole's reset distribution ``U(-0.05, 0.05)^4``.

    The draws are rounded to float32 (then kept as float64) so that the float32 ``observation`` at
    step 0 of an episode *is* its exact initial state: a rollout reset with
    ``options={"initial_state": observation[0]}`` starts exactly where the expert started.
    """
    return rng.uniform(-0.05, 0.05, size=(n, dynamics.STATE_DIM)).astype(np.float32).astype(
        np.float64
    )


def rollout_experts(
    initial_states: np.ndarray,
    demonstrators: np.ndarray,
    rng: np.random.Generator,
    max_steps: int = 500,
    beta: float = DEFAULT_BETA,
    horizon: int = DEFAULT_HORIZON,
    gamma: float = DEFAULT_GAMMA,
    random_action_share: float = 0.0,
    perturb_rng: np.random.Generator | None = None,
) -> list[dict[str, np.ndarray]]:
    """Run one Boltzmann expert episode from each initial state, all episodes in lockstep.

    Args:
        initial_states: ``[E, 4]`` float64 initial states.
        demonstrators: ``[E]`` int demonstrator id of each episode.
        rng: generator for the action draws (one uniform per live episode per step).
        max_steps: truncation length (CartPole-v1: 500).
        random_action_share: probability that an action is replaced by a uniformly random one
            (perturbed rollouts, so that some episodes fail); 0 gives the experts' own episodes.
        perturb_rng: generator of the perturbation draws (required when the share is > 0; a
            stream apart from ``rng``, so the expert draws do not depend on the share).

    Returns:
        One dict per episode with ``states [T+1, 4]`` float64 (``s_0..s_T``), ``actions [T+1]``
        int64 (``a_0..a_T``; ``a_T`` is the expert's action at the final state), ``terminated``
        bool.
    """
    e = initial_states.shape[0]
    states = np.zeros((e, max_steps + 1, dynamics.STATE_DIM))
    actions = np.zeros((e, max_steps + 1), dtype=np.int64)
    length = np.full(e, max_steps, dtype=np.int64)
    terminated = np.zeros(e, dtype=bool)
    states[:, 0] = initial_states
    live = np.arange(e)  # episodes whose state at time t exists and needs an action
    for t in range(max_steps + 1):
        probs = action_probabilities(states[live, t], demonstrators[live], beta, horizon, gamma)
        actions[live, t] = sample_actions(probs, rng)
        if random_action_share > 0:
            swap = perturb_rng.random(live.size) < random_action_share
            random = perturb_rng.integers(0, dynamics.N_ACTIONS, size=live.size)
            actions[live, t] = np.where(swap, random, actions[live, t])
        # The expert also acts at the final state (for next/action), but the episode stops there.
        final = terminated[live] | (t == max_steps)
        live = live[~final]
        if live.size == 0:
            break
        nxt, term = dynamics.step(states[live, t], actions[live, t])
        states[live, t + 1] = nxt
        terminated[live[term]] = True
        length[live[term]] = t + 1
    return [
        {
            "states": states[k, : length[k] + 1],
            "actions": actions[k, : length[k] + 1],
            "terminated": np.bool_(terminated[k]),
        }
        for k in range(e)
    ]


def _episode_arrays(
    episode: dict[str, np.ndarray], episode_id: int, demonstrator: int
) -> dict[str, np.ndarray]:
    """Schema arrays of one episode of ``T`` transitions."""
    states, actions = episode["states"], episode["actions"]
    t = states.shape[0] - 1
    terminated = np.zeros((t, 1), dtype=bool)
    terminated[-1, 0] = bool(episode["terminated"])
    done = np.zeros((t, 1), dtype=bool)
    done[-1, 0] = True
    return {
        "observation": states[:-1].astype(np.float32),
        "action": actions[:-1].astype(np.int64),
        "next/observation": states[1:].astype(np.float32),
        "next/action": actions[1:].astype(np.int64),
        "next/terminated": terminated,
        "next/done": done,
        "demonstrator": np.full(t, demonstrator, dtype=np.int64),
        "episode": np.full(t, episode_id, dtype=np.int64),
        "step": np.arange(t, dtype=np.int64),
    }


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in SCHEMA_KEYS}


def generate_demonstrations(
    n_train: int = 40,
    n_heldout: int = 20,
    n_demonstrators: int = 4,
    seed: int = 0,
    max_steps: int = 500,
    *,
    beta: float = DEFAULT_BETA,
    horizon: int = DEFAULT_HORIZON,
) -> dict:
    """Expert demonstrations of ``n_demonstrators`` heterogeneous CartPole demonstrators.

    Episodes are dealt to demonstrators round-robin (``demonstrator = k % n_demonstrators`` for the
    ``k``-th episode of a split), so each split is shared out evenly and every demonstrator has at
    least one train and one held-out episode. Train episodes have ids ``0..n_train-1``, held-out
    ones ``n_train..n_train+n_heldout-1``. Initial states are CartPole's ``U(-0.05, 0.05)^4`` reset,
    rounded to float32 (see :func:`sample_initial_states`); actions are sampled from the Boltzmann
    planner experts (:mod:`envs.cartpole.experts`). The same arguments give identical arrays.

    Args:
        n_train, n_heldout: numbers of episodes, each ``>= n_demonstrators``.
        n_demonstrators: number of demonstrators ``N`` (ids ``0..N-1``, see
            :func:`envs.cartpole.demonstrators.get_demonstrator`).
        seed: seed of the initial states and the experts' action draws.
        max_steps: truncation length of an episode (CartPole-v1: 500).
        beta, horizon: rationality and lookahead depth of the experts.

    Returns:
        ``{"train": arrays, "heldout": arrays, "initial_state": {episode_id: float64 [4]}}`` where
        each ``arrays`` is a ``dict[str, np.ndarray]`` of ``T`` transitions in the schema of
        ``docs/schema.md`` (keys :data:`SCHEMA_KEYS`; ``observation`` / ``next/observation`` float32
        ``[T, 4]``; ``action``, ``next/action``, ``demonstrator``, ``episode``, ``step`` int64
        ``[T]``;
        ``next/terminated``, ``next/done`` bool ``[T, 1]``), sorted by episode then step.
        ``initial_state[e]`` equals ``observation`` at step 0 of episode ``e``.
    """
    n_demonstrators = _check_count("n_demonstrators", n_demonstrators, 1)
    n_train = _check_count("n_train", n_train, n_demonstrators)
    n_heldout = _check_count("n_heldout", n_heldout, n_demonstrators)
    seed = _check_count("seed", seed, 0)
    max_steps = _check_count("max_steps", max_steps, 1)

    # Separate streams, so that e.g. changing beta does not change the initial states.
    init_rng, action_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    n_total = n_train + n_heldout
    episode_ids = np.arange(n_total)
    demonstrators = np.concatenate(
        [np.arange(n_train) % n_demonstrators, np.arange(n_heldout) % n_demonstrators]
    ).astype(np.int64)
    initial = sample_initial_states(n_total, init_rng)
    episodes = rollout_experts(
        initial, demonstrators, action_rng, max_steps=max_steps, beta=beta, horizon=horizon
    )
    parts = [
        _episode_arrays(ep, int(k), int(d))
        for ep, k, d in zip(episodes, episode_ids, demonstrators)
    ]
    return {
        "train": _concat(parts[:n_train]),
        "heldout": _concat(parts[n_train:]),
        "initial_state": {int(k): initial[k].copy() for k in episode_ids},
    }


def generate_coverage(
    n_episodes: int,
    n_demonstrators: int = 4,
    seed: int = 0,
    max_steps: int = 500,
    *,
    random_action_share: float = 0.3,
    first_episode: int = 0,
    beta: float = DEFAULT_BETA,
    horizon: int = DEFAULT_HORIZON,
) -> dict[str, np.ndarray]:
    """Perturbed rollouts of the same experts, for offline RL data that shows failure.

    The experts of :func:`generate_demonstrations` never let the pole fall, so a learner trained
    on their episodes alone never sees what failing costs. These episodes start from CartPole's
    reset distribution, are dealt round-robin to the demonstrators, and replace each action with a
    uniformly random one with probability ``random_action_share``, so a share of them terminates
    early. The same arguments give identical arrays.

    Args:
        n_episodes: number of perturbed episodes (``>= n_demonstrators``).
        n_demonstrators, max_steps, beta, horizon: as in :func:`generate_demonstrations`.
        seed: seed of the initial states and of every draw (use a seed apart from the
            demonstrations' own).
        random_action_share: per-step probability of a random action, in ``[0, 1]``.
        first_episode: id of the first episode (ids must not collide with the demonstrations').

    Returns:
        Schema arrays (keys :data:`SCHEMA_KEYS`) of the episodes, sorted by episode then step.
    """
    n_demonstrators = _check_count("n_demonstrators", n_demonstrators, 1)
    n_episodes = _check_count("n_episodes", n_episodes, n_demonstrators)
    seed = _check_count("seed", seed, 0)
    max_steps = _check_count("max_steps", max_steps, 1)
    first_episode = _check_count("first_episode", first_episode, 0)
    if isinstance(random_action_share, bool) or not (
            isinstance(random_action_share, (int, float, np.floating)) and 0 <= random_action_share <= 1):
        raise EnvInputError(f"random_action_share must be a number in [0, 1], got {random_action_share!r}")
    init_rng, action_rng, perturb_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence([seed, 1]).spawn(3))
    demonstrators = (np.arange(n_episodes) % n_demonstrators).astype(np.int64)
    initial = sample_initial_states(n_episodes, init_rng)
    episodes = rollout_experts(initial, demonstrators, action_rng, max_steps=max_steps, beta=beta,
                               horizon=horizon, random_action_share=float(random_action_share),
                               perturb_rng=perturb_rng)
    return _concat([_episode_arrays(ep, first_episode + k, int(d))
                    for k, (ep, d) in enumerate(zip(episodes, demonstrators))])


def coverage_dataset(
    demonstrations: dict[str, np.ndarray],
    n_episodes: int,
    n_demonstrators: int,
    seed: int,
    max_steps: int = 500,
    *,
    random_action_share: float = 0.3,
) -> dict[str, np.ndarray]:
    """The downstream data set: ``demonstrations`` followed by :func:`generate_coverage` episodes.

    The perturbed episodes get ids after the demonstrations' largest one and keep their
    demonstrator ids, so a per-demonstrator reward relabels them like the demonstrations.
    """
    extra = generate_coverage(n_episodes, n_demonstrators, seed, max_steps,
                              random_action_share=random_action_share,
                              first_episode=int(np.max(demonstrations["episode"])) + 1)
    return {k: np.concatenate([np.asarray(demonstrations[k]), extra[k]], axis=0) for k in SCHEMA_KEYS}


def initial_states(arrays: dict[str, np.ndarray]) -> dict[int, np.ndarray]:
    """Initial state of each episode of a split: ``{episode_id: float64 [4]}``.

    Read from ``observation`` at ``step == 0``; exact for data from :func:`generate_demonstrations`,
    whose initial states are float32-representable.
    """
    first = np.asarray(arrays["step"]) == 0
    return {
        int(e): np.asarray(o, dtype=np.float64)
        for e, o in zip(arrays["episode"][first], arrays["observation"][first])
    }
