"""Small Minari datasets made on the spot for the tests (nothing is downloaded).

``minari.create_dataset_from_buffers`` writes a dataset from episode buffers without an env and
without JAX; recording through ``minari.DataCollector`` (which needs ``minari[create]``, i.e. JAX) is
tested where JAX is installed.
"""

from __future__ import annotations

import warnings

import numpy as np


def episode(obs, actions, *, terminated: bool = True, rewards=None) -> dict:
    """One episode: ``obs [T+1, ...]`` (or a dict of such), ``actions [T]``, the end flag."""
    t = len(actions)
    term = [False] * t
    trunc = [False] * t
    if t:
        (term if terminated else trunc)[-1] = True
    return {"obs": obs, "actions": np.asarray(actions), "rewards": list(np.zeros(t) if rewards is None else rewards),
            "terminations": term, "truncations": trunc}


def make_dataset(dataset_id: str, episodes: list[dict], *, observation_space, action_space, metadata=None):
    """A local Minari dataset of ``episodes`` (see :func:`episode`), episode metadata optional."""
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = [EpisodeBuffer(observations=e["obs"], actions=e["actions"], rewards=e["rewards"],
                             terminations=e["terminations"], truncations=e["truncations"]) for e in episodes]
    with warnings.catch_warnings():  # Minari's advice to name an author, a permalink, ...
        warnings.simplefilter("ignore", UserWarning)
        ds = minari.create_dataset_from_buffers(dataset_id, buffers, observation_space=observation_space,
                                                action_space=action_space)
    if metadata is not None:
        ds.storage.update_episode_metadata(metadata, range(len(metadata)))
    return minari.load_dataset(dataset_id, download=False)


def random_episodes(n: int, *, obs_dim: int = 4, n_actions: int = 2, steps=(3, 6), seed: int = 0) -> list[dict]:
    """``n`` episodes of random float32 states and actions, lengths drawn from ``steps``."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = int(rng.integers(steps[0], steps[1] + 1))
        out.append(episode(rng.normal(size=(t + 1, obs_dim)).astype(np.float32),
                           rng.integers(0, n_actions, t), terminated=bool(k % 2)))
    return out
