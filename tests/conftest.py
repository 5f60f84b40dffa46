"""Shared helpers of the droid-rl test suite."""

from __future__ import annotations

import numpy as np
import pytest
import torch

# Tiny tensors: intra-op threads only add contention on the shared CI cores.
torch.set_num_threads(1)


def raw_demos(
    episodes_per_demonstrator=(3, 2),
    *,
    steps: int = 4,
    obs_dim: int = 3,
    n_actions: int = 3,
    seed: int = 0,
    features: int | None = None,
) -> dict[str, np.ndarray]:
    """A valid ``dict[str, np.ndarray]`` following docs/schema.md.

    Demonstrator ``i`` has ``episodes_per_demonstrator[i]`` episodes of ``steps`` transitions; episode
    ids are unique across the set; the last transition of every episode is terminated and done.
    """
    rng = np.random.default_rng(seed)
    demo, episode, step = [], [], []
    ep = 0
    for d, n_ep in enumerate(episodes_per_demonstrator):
        for _ in range(n_ep):
            demo += [d] * steps
            episode += [ep] * steps
            step += list(range(steps))
            ep += 1
    t = len(demo)
    step_a = np.asarray(step, dtype=np.int64)
    last = step_a == steps - 1
    out = {
        "observation": rng.normal(size=(t, obs_dim)).astype(np.float32),
        "action": rng.integers(0, n_actions, t).astype(np.int64),
        "next/observation": rng.normal(size=(t, obs_dim)).astype(np.float32),
        "next/action": rng.integers(0, n_actions, t).astype(np.int64),
        "next/terminated": last.copy(),
        "next/done": last.copy(),
        "demonstrator": np.asarray(demo, dtype=np.int64),
        "episode": np.asarray(episode, dtype=np.int64),
        "step": step_a,
    }
    if features is not None:
        out["action_features"] = rng.normal(size=(t, n_actions, features)).astype(np.float32)
        out["next/action_features"] = rng.normal(size=(t, n_actions, features)).astype(np.float32)
    return out


@pytest.fixture
def make_raw():
    """Factory fixture around :func:`raw_demos`."""
    return raw_demos


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Groups for pytest-xdist's ``--dist loadgroup`` (the README's test command): a module's tests
    run in one worker, so that its module fixtures (several are tiny protocol runs, up to a minute)
    are built once. The tests that start Ray are marked ``xdist_group("ray")`` in their modules and
    run one after another in one worker: a Ray started without an address may join the newest
    cluster on the machine, another test's. Without xdist the marks change nothing. ``tryfirst``:
    xdist reads the marks in this same hook."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
