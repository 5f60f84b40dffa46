"""Offline heterogeneous Lunar Lander demonstrations in the schema of ``docs/schema.md``.

Every episode runs in its own :class:`~envs.lunarlander.env.HeteroLunarLanderEnv` (Box2D has no
batched world); all episodes step in lockstep, so the pilots' policy is evaluated once per time
step over every live episode. An episode's start is its reset seed: the data keep it per episode
(``reset_seed``), and ``env.reset(seed=reset_seed[e])`` gives ``observation`` at step 0 of episode
``e`` bitwise. The arrays are the same keys and dtypes as CartPole's (:data:`SCHEMA_KEYS`), with an
``[T, 8]`` observation.
"""

from __future__ import annotations

import numpy as np

from envs.errors import EnvInputError
from envs.lunarlander import pilots
from envs.lunarlander.env import MAX_EPISODE_STEPS, HeteroLunarLanderEnv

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

DEFAULT_MAX_STEPS: int = MAX_EPISODE_STEPS
"""Truncation length of generated episodes (steps of 0.02 s): Gymnasium's 1000. The pilots' episodes
last about 320-380 steps on average and almost all end by rest or crash before it, and the default
data set (60 episodes) takes under a second to fly (docs/lunarlander.md)."""

_SEED_HIGH = 2**31 - 1


def _check_count(name: str, value: object, minimum: int, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum \
            or (maximum is not None and value > maximum):
        bound = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
        raise EnvInputError(f"{name} must be an integer {bound}, got {value!r}")
    return int(value)


def _check_share(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not 0 <= value <= 1:
        raise EnvInputError(f"random_action_share must be a number in [0, 1], got {value!r}")
    return float(value)


def rollout_pilots(
    reset_seeds: np.ndarray,
    demonstrators: np.ndarray,
    rng: np.random.Generator,
    max_steps: int = DEFAULT_MAX_STEPS,
    beta: float = pilots.DEFAULT_BETA,
    random_action_share: float = 0.0,
    perturb_rng: np.random.Generator | None = None,
) -> list[dict[str, np.ndarray]]:
    """Run one pilot episode from each reset seed, all episodes in lockstep.

    Args:
        reset_seeds: ``[E]`` int reset seeds (each episode's terrain, initial push and engine
            dispersion).
        demonstrators: ``[E]`` int pilot id of each episode.
        rng: generator of the pilots' action draws (one uniform per live episode per step).
        max_steps: truncation length (``1..1000``).
        beta: the pilots' inverse temperature.
        random_action_share: probability that an action is replaced by a uniformly random one
            (perturbed rollouts); 0 gives the pilots' own episodes.
        perturb_rng: generator of the perturbation draws (required when the share is > 0; a stream
            apart from ``rng``, so the pilots' draws do not depend on the share).

    Returns:
        One dict per episode with ``observations [T+1, 8]`` float32 (``s_0..s_T``), ``actions
        [T+1]`` int64 (``a_T`` is the pilot's action at the final state), ``terminated`` bool and
        ``outcome`` (the env's ``info["outcome"]`` at the last step, ``"truncated"`` if it ran to
        ``max_steps``).
    """
    seeds = np.asarray(reset_seeds, dtype=np.int64)
    ids = np.asarray(demonstrators, dtype=np.int64)
    e = seeds.size
    if random_action_share > 0 and perturb_rng is None:
        raise EnvInputError("perturb_rng is required when random_action_share > 0")
    envs_ = [HeteroLunarLanderEnv() for _ in range(e)]
    obs = np.zeros((e, max_steps + 1, pilots.OBS_DIM), dtype=np.float32)
    actions = np.zeros((e, max_steps + 1), dtype=np.int64)
    length = np.full(e, max_steps, dtype=np.int64)
    terminated = np.zeros(e, dtype=bool)
    outcome = ["truncated"] * e
    for k in range(e):
        obs[k, 0], _ = envs_[k].reset(seed=int(seeds[k]))
    live = np.arange(e)  # episodes whose observation at time t exists and needs an action
    for t in range(max_steps + 1):
        probs = pilots.action_probabilities(obs[live, t], ids[live], beta)
        actions[live, t] = pilots.sample_actions(probs, rng)
        if random_action_share > 0:
            swap = perturb_rng.random(live.size) < random_action_share
            random = perturb_rng.integers(0, pilots.N_ACTIONS, size=live.size)
            actions[live, t] = np.where(swap, random, actions[live, t])
        # The pilot also acts at the final state (for next/action), but the episode stops there.
        final = terminated[live] | (t == max_steps)
        live = live[~final]
        if live.size == 0:
            break
        for k in live:
            o, _, term, _, info = envs_[k].step(int(actions[k, t]))
            obs[k, t + 1] = o
            if term:
                terminated[k] = True
                length[k] = t + 1
                outcome[k] = info["outcome"]
    for env in envs_:
        env.close()
    return [
        {
            "observations": obs[k, : length[k] + 1],
            "actions": actions[k, : length[k] + 1],
            "terminated": np.bool_(terminated[k]),
            "outcome": outcome[k],
        }
        for k in range(e)
    ]


def _episode_arrays(
    episode: dict[str, np.ndarray], episode_id: int, demonstrator: int
) -> dict[str, np.ndarray]:
    """Schema arrays of one episode of ``T`` transitions."""
    obs, actions = episode["observations"], episode["actions"]
    t = obs.shape[0] - 1
    terminated = np.zeros((t, 1), dtype=bool)
    terminated[-1, 0] = bool(episode["terminated"])
    done = np.zeros((t, 1), dtype=bool)
    done[-1, 0] = True
    return {
        "observation": obs[:-1].astype(np.float32),
        "action": actions[:-1].astype(np.int64),
        "next/observation": obs[1:].astype(np.float32),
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
    n_demonstrators: int = pilots.N_PILOTS,
    seed: int = 0,
    max_steps: int = DEFAULT_MAX_STEPS,
    *,
    beta: float = pilots.DEFAULT_BETA,
) -> dict:
    """Demonstrations of ``n_demonstrators`` heterogeneous Lunar Lander pilots.

    Episodes are dealt to pilots round-robin (``demonstrator = k % n_demonstrators`` for the
    ``k``-th episode of a split), so every pilot has at least one train and one held-out episode.
    Train episodes have ids ``0..n_train-1``, held-out ones ``n_train..n_train+n_heldout-1``. Each
    episode's reset seed is drawn from ``seed``; actions are sampled from the pilots' Boltzmann
    policies (:func:`envs.lunarlander.pilots.action_probabilities`). The same arguments give
    identical arrays.

    Args:
        n_train, n_heldout: numbers of episodes, each ``>= n_demonstrators``.
        n_demonstrators: number of pilots ``N`` (ids ``0..N-1``, ``1 <= N <= 4``).
        seed: seed of the reset seeds and the pilots' action draws.
        max_steps: truncation length of an episode (``1..1000``).
        beta: the pilots' inverse temperature.

    Returns:
        ``{"train": arrays, "heldout": arrays, "reset_seed": {episode_id: int}, "outcome":
        {episode_id: str}}`` where each ``arrays`` is a ``dict[str, np.ndarray]`` of ``T``
        transitions in the schema of ``docs/schema.md`` (keys :data:`SCHEMA_KEYS`;
        ``observation`` / ``next/observation`` float32 ``[T, 8]``; ``action``, ``next/action``,
        ``demonstrator``, ``episode``, ``step`` int64 ``[T]``; ``next/terminated``, ``next/done``
        bool ``[T, 1]``), sorted by episode then step. ``env.reset(seed=reset_seed[e])`` of
        :class:`~envs.lunarlander.env.HeteroLunarLanderEnv` returns ``observation`` at step 0 of
        episode ``e``; ``outcome[e]`` is ``"landed"``, ``"rest_off_pad"``, ``"crashed"``,
        ``"out_of_bounds"`` or ``"truncated"``.
    """
    n_demonstrators = _check_count("n_demonstrators", n_demonstrators, 1, pilots.N_PILOTS)
    n_train = _check_count("n_train", n_train, n_demonstrators)
    n_heldout = _check_count("n_heldout", n_heldout, n_demonstrators)
    seed = _check_count("seed", seed, 0)
    max_steps = _check_count("max_steps", max_steps, 1, MAX_EPISODE_STEPS)

    # Separate streams, so that e.g. changing beta does not change the reset seeds.
    init_rng, action_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    n_total = n_train + n_heldout
    demonstrators = np.concatenate(
        [np.arange(n_train) % n_demonstrators, np.arange(n_heldout) % n_demonstrators]
    ).astype(np.int64)
    reset_seeds = init_rng.integers(0, _SEED_HIGH, size=n_total)
    episodes = rollout_pilots(reset_seeds, demonstrators, action_rng, max_steps, beta)
    parts = [_episode_arrays(ep, k, int(d)) for k, (ep, d) in enumerate(zip(episodes, demonstrators))]
    return {
        "train": _concat(parts[:n_train]),
        "heldout": _concat(parts[n_train:]),
        "reset_seed": {k: int(reset_seeds[k]) for k in range(n_total)},
        "outcome": {k: episodes[k]["outcome"] for k in range(n_total)},
    }


def generate_coverage(
    n_episodes: int,
    n_demonstrators: int = pilots.N_PILOTS,
    seed: int = 0,
    max_steps: int = DEFAULT_MAX_STEPS,
    *,
    random_action_share: float = 0.3,
    first_episode: int = 0,
    beta: float = pilots.DEFAULT_BETA,
) -> dict[str, np.ndarray]:
    """Perturbed rollouts of the same pilots, for offline RL data that shows failure.

    The pilots land most of the time, so a learner trained on their episodes alone sees few
    crashes. These episodes are dealt round-robin to the pilots and replace each action with a
    uniformly random one with probability ``random_action_share``, so more of them crash or drift
    off. The same arguments give identical arrays.

    Args:
        n_episodes: number of perturbed episodes (``>= n_demonstrators``).
        n_demonstrators, max_steps, beta: as in :func:`generate_demonstrations`.
        seed: seed of the reset seeds and of every draw (use a seed apart from the demonstrations').
        random_action_share: per-step probability of a random action, in ``[0, 1]``.
        first_episode: id of the first episode (ids must not collide with the demonstrations').

    Returns:
        Schema arrays (keys :data:`SCHEMA_KEYS`) of the episodes, sorted by episode then step.
    """
    n_demonstrators = _check_count("n_demonstrators", n_demonstrators, 1, pilots.N_PILOTS)
    n_episodes = _check_count("n_episodes", n_episodes, n_demonstrators)
    seed = _check_count("seed", seed, 0)
    max_steps = _check_count("max_steps", max_steps, 1, MAX_EPISODE_STEPS)
    first_episode = _check_count("first_episode", first_episode, 0)
    share = _check_share(random_action_share)
    init_rng, action_rng, perturb_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence([seed, 1]).spawn(3))
    demonstrators = (np.arange(n_episodes) % n_demonstrators).astype(np.int64)
    reset_seeds = init_rng.integers(0, _SEED_HIGH, size=n_episodes)
    episodes = rollout_pilots(reset_seeds, demonstrators, action_rng, max_steps, beta,
                              random_action_share=share, perturb_rng=perturb_rng)
    return _concat([_episode_arrays(ep, first_episode + k, int(d))
                    for k, (ep, d) in enumerate(zip(episodes, demonstrators))])


def coverage_dataset(
    demonstrations: dict[str, np.ndarray],
    n_episodes: int,
    n_demonstrators: int,
    seed: int,
    max_steps: int = DEFAULT_MAX_STEPS,
    *,
    random_action_share: float = 0.3,
) -> dict[str, np.ndarray]:
    """The downstream data set: ``demonstrations`` followed by :func:`generate_coverage` episodes.

    The perturbed episodes get ids after the demonstrations' largest one and keep their pilot ids,
    so a per-pilot reward relabels them like the demonstrations.
    """
    extra = generate_coverage(n_episodes, n_demonstrators, seed, max_steps,
                              random_action_share=random_action_share,
                              first_episode=int(np.max(demonstrations["episode"])) + 1)
    return {k: np.concatenate([np.asarray(demonstrations[k]), extra[k]], axis=0) for k in SCHEMA_KEYS}
