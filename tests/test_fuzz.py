"""Hypothesis property tests: losses and gradients stay finite, Mars features stay in range.

Losses: for finite inputs over wide ranges (observations and per-action features up to ±1e3,
rewards up to ±1e3, random actions, terminal flags and demonstrator ids) every ``loss_*`` entry of
:class:`~droid_rl.objectives.AVRILLoss`, :class:`~droid_rl.objectives.DROIDLoss` (every preset of
``METHODS``) and :class:`~droid_rl.objectives.DistributionalCQLLoss`, their sum and the gradient of
the sum with respect to every parameter are finite.

Features: on random small generated terrains and on random height maps with NaN holes, for random
current / goal points, :func:`envs.mars.features.action_features` and
:func:`~envs.mars.features.pair_features` stay in the ranges documented in
``envs/mars/features.py``: percentages in ``[0, 100]`` (unknown data) or ``>= 0`` (distances),
turning angle and roughness in ``[0, 180]``, pitch and roll in ``[0, 90)``, all finite, the mean
roughness never above the maximum, and ``pair_features`` equal to the matching rows of
``action_features``.

The example counts (``EXAMPLES``) keep the file well under a minute on two shared cores; the
counts actually run are printed at the end of the module (``pytest -s``).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from tensordict import TensorDict

from droid_rl.methods import METHODS, build_loss
from droid_rl.modules import (
    PerActionNet,
    QHead,
    RewardHead,
    make_cql_actor,
    reward_module,
    value_module,
)
from droid_rl.objectives import AVRILLoss, DistributionalCQLLoss
from envs.mars import Terrain, TerrainParams, generate_terrain
from envs.mars.features import FEATURE_NAMES, IDX, action_features, pair_features
from envs.mars.grid import build_grid

#: examples per property test; chosen so that the whole file runs in well under 60 s
EXAMPLES = {"droid_presets": 300, "droid_features": 100, "avril_switches": 150, "cql": 200, "cql_features": 80,
            "features_generated": 150, "features_random_heights": 200}
RUN: Counter = Counter()
# the CQL losses are used without a target updater on purpose (only their values matter here)
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")  # examples actually run, per test (printed at the end of the module)

OBS_DIM, N_ACTIONS, N_DEMO, FEATURE_DIM = 4, 3, 3, 2
BIG = 1e3


def fuzz(name: str) -> settings:
    """Settings of one property test: its example count, no per-example deadline (shared cores)."""
    return settings(max_examples=EXAMPLES[name], deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def _report_counts():
    yield
    print("\n[hypothesis examples run] " + ", ".join(f"{k}: {v}" for k, v in sorted(RUN.items())))


def _finite_floats(shape, bound=BIG):
    return hnp.arrays(np.float32, shape, elements=st.floats(-bound, bound, width=32, allow_nan=False,
                                                             allow_infinity=False))


@st.composite
def transitions(draw, features: bool = False, rewards: bool = False, n_actions: int = N_ACTIONS):
    """A batch of finite transitions over wide ranges, as the losses read them."""
    b = draw(st.integers(1, 6))
    td = {
        "observation": torch.from_numpy(draw(_finite_floats((b, OBS_DIM)))),
        "action": torch.from_numpy(draw(hnp.arrays(np.int64, b, elements=st.integers(0, n_actions - 1)))),
        "demonstrator": torch.from_numpy(draw(hnp.arrays(np.int64, b, elements=st.integers(0, N_DEMO - 1)))),
        ("next", "observation"): torch.from_numpy(draw(_finite_floats((b, OBS_DIM)))),
        ("next", "action"): torch.from_numpy(draw(hnp.arrays(np.int64, b, elements=st.integers(0, n_actions - 1)))),
    }
    term = torch.from_numpy(draw(hnp.arrays(np.bool_, (b, 1))))
    td[("next", "terminated")] = term
    td[("next", "done")] = term | torch.from_numpy(draw(hnp.arrays(np.bool_, (b, 1))))
    if features:
        td["action_features"] = torch.from_numpy(draw(_finite_floats((b, n_actions, FEATURE_DIM))))
        td[("next", "action_features")] = torch.from_numpy(draw(_finite_floats((b, n_actions, FEATURE_DIM))))
    if rewards:
        td[("next", "reward")] = torch.from_numpy(draw(_finite_floats((b, 1))))
    out = TensorDict({}, batch_size=[b])
    for k, v in td.items():
        out.set(k, v)
    return out


def _assert_finite_loss_and_grads(loss_module, batch) -> None:
    """Every loss entry, their sum and every parameter gradient are finite."""
    loss_module.zero_grad(set_to_none=True)
    out = loss_module(batch)
    entries = {k: v for k, v in out.items() if k.startswith("loss_")}
    assert entries, "no loss entries"
    for k, v in entries.items():
        assert torch.isfinite(v).all(), f"{k} = {v}"
    total = sum(v.sum() for v in entries.values())
    total.backward()
    grads = [(n, p.grad) for n, p in loss_module.named_parameters() if p.grad is not None]
    assert grads, "no gradient reached the parameters"
    for name, g in grads:
        assert torch.isfinite(g).all(), f"non-finite gradient of {name}"


# --------------------------------------------------------------------------------------------------
# AVRIL / DROID
# --------------------------------------------------------------------------------------------------

# Built once (seeded): the properties are about the inputs; hypothesis varies those.
torch.manual_seed(0)
PRESET_LOSSES = {name: build_loss(name, n_demonstrators=N_DEMO, obs_dim=OBS_DIM, n_actions=N_ACTIONS, hidden=(8, 8))
                 for name in METHODS}
FEATURE_LOSSES = {name: build_loss(name, n_demonstrators=N_DEMO, obs_dim=OBS_DIM, n_actions=N_ACTIONS,
                                   feature_dim=FEATURE_DIM, hidden=(8,)) for name in ("avril_single", "msrd", "droid")}


@fuzz("droid_presets")
@given(name=st.sampled_from(sorted(METHODS)), batch=transitions())
def test_droid_presets_losses_and_gradients_stay_finite(name, batch):
    RUN["droid_presets"] += 1
    _assert_finite_loss_and_grads(PRESET_LOSSES[name], batch)


@fuzz("droid_features")
@given(name=st.sampled_from(sorted(FEATURE_LOSSES)), batch=transitions(features=True))
def test_droid_per_action_feature_networks_stay_finite(name, batch):
    """The Mars form ``f([state, features(s, a)])`` with features up to ±1e3."""
    RUN["droid_features"] += 1
    _assert_finite_loss_and_grads(FEATURE_LOSSES[name], batch)


def _avril(kl_all_actions: bool, next_action: str, terminal_mask: bool, gamma: float) -> AVRILLoss:
    torch.manual_seed(1)
    reward = reward_module(RewardHead(PerActionNet(N_DEMO, OBS_DIM, N_ACTIONS, 2, hidden=(8,))))
    value = value_module(QHead(PerActionNet(N_DEMO, OBS_DIM, N_ACTIONS, 1, hidden=(8,))))
    return AVRILLoss(reward, value, kl_all_actions=kl_all_actions, next_action=next_action,
                     terminal_mask=terminal_mask, gamma=gamma)


AVRIL_LOSSES = {key: _avril(*key) for key in [(False, "demonstrated", False, 1.0), (True, "expected", True, 0.99),
                                              (True, "demonstrated", True, 0.0), (False, "expected", False, 1.0)]}


@fuzz("avril_switches")
@given(key=st.sampled_from(sorted(AVRIL_LOSSES)), batch=transitions())
def test_avril_loss_switches_stay_finite(key, batch):
    """The base AVRILLoss under each switch combination (reference AVRIL to full Enhancement 2)."""
    RUN["avril_switches"] += 1
    _assert_finite_loss_and_grads(AVRIL_LOSSES[key], batch)


# --------------------------------------------------------------------------------------------------
# distributional CQL
# --------------------------------------------------------------------------------------------------


def _cql(n_atoms: int, dueling: bool, double: bool, v_bound: float, feature_dim=None) -> DistributionalCQLLoss:
    torch.manual_seed(2)
    actor = make_cql_actor(OBS_DIM, N_ACTIONS, feature_dim=feature_dim, n_atoms=n_atoms, v_min=-v_bound,
                           v_max=v_bound, dueling=dueling, hidden=(8, 8))
    return DistributionalCQLLoss(actor, double=double)


# small and huge supports: rewards of ±1e3 fall far outside ±10 (clipped by the projection)
CQL_LOSSES = {key: _cql(*key) for key in [(51, True, True, 10.0), (11, False, False, 1e5), (11, True, False, 1e3),
                                          (1, True, True, 10.0), (1, False, False, 10.0)]}
CQL_FEATURE_LOSSES = {key: _cql(*key, feature_dim=FEATURE_DIM) for key in [(11, True, True, 10.0), (1, True, False, 10.0)]}


@fuzz("cql")
@given(key=st.sampled_from(sorted(CQL_LOSSES)), batch=transitions(rewards=True))
def test_distributional_cql_losses_and_gradients_stay_finite(key, batch):
    RUN["cql"] += 1
    _assert_finite_loss_and_grads(CQL_LOSSES[key], batch)


@fuzz("cql_features")
@given(key=st.sampled_from(sorted(CQL_FEATURE_LOSSES)), batch=transitions(features=True, rewards=True))
def test_distributional_cql_on_per_action_features_stays_finite(key, batch):
    RUN["cql_features"] += 1
    _assert_finite_loss_and_grads(CQL_FEATURE_LOSSES[key], batch)


# --------------------------------------------------------------------------------------------------
# Mars features
# --------------------------------------------------------------------------------------------------

PCT_0_100 = [i for n, i in IDX.items() if n.endswith("unknown_pct")]
PCT_NONNEG = [IDX["added_distance_pct"], IDX["goal_distance_pct"]]
DEG_0_180 = [IDX["turn_deg"]] + [i for n, i in IDX.items() if "roughness" in n]
DEG_0_90 = [i for n, i in IDX.items() if n.endswith(("pitch_max_deg", "roll_max_deg"))]
assert sorted(PCT_0_100 + PCT_NONNEG + DEG_0_180 + DEG_0_90) == list(range(len(FEATURE_NAMES)))


def _assert_documented_ranges(f: np.ndarray) -> None:
    assert f.dtype == np.float32 and f.shape[1] == len(FEATURE_NAMES)
    assert np.isfinite(f).all(), "non-finite feature"
    assert (f[:, PCT_NONNEG] >= 0).all(), "negative added / goal distance"
    assert ((f[:, PCT_0_100] >= 0) & (f[:, PCT_0_100] <= 100)).all(), "unknown % outside [0, 100]"
    assert ((f[:, DEG_0_180] >= 0) & (f[:, DEG_0_180] <= 180)).all(), "angle outside [0, 180]"
    assert ((f[:, DEG_0_90] >= 0) & (f[:, DEG_0_90] < 90)).all(), "pitch / roll outside [0, 90)"
    for seg in ("seg1", "seg2"):  # a mean of angles is never above their maximum
        assert (f[:, IDX[f"{seg}_roughness_mean_deg"]] <= f[:, IDX[f"{seg}_roughness_max_deg"]] + 1e-4).all()


@st.composite
def points_inside(draw, terrain: Terrain):
    """A point anywhere in the terrain's extent, the edges included."""
    fx = draw(st.floats(0.0, 1.0))
    fy = draw(st.floats(0.0, 1.0))
    return (fx * terrain.width_m, fy * terrain.height_m)


def _check_terrain(data, terrain: Terrain) -> None:
    grid = build_grid(terrain, n=16)
    current = data.draw(points_inside(terrain), "current")
    goal = data.draw(st.one_of(st.just(current), points_inside(terrain)), "goal")  # current == goal included
    f = action_features(terrain, current, goal, grid=grid)
    _assert_documented_ranges(f)
    # pair_features is documented to match the rows of action_features
    rows = data.draw(st.lists(st.integers(0, len(grid.xy) - 1), min_size=1, max_size=5), "rows")
    pf = pair_features(terrain, np.asarray(current), grid.xy[rows], goal)
    _assert_documented_ranges(pf)
    np.testing.assert_allclose(pf, f[rows], rtol=1e-5, atol=1e-4)


@fuzz("features_generated")
@given(data=st.data(), seed=st.integers(0, 2**31 - 1), rows=st.integers(8, 40), cols=st.integers(8, 40),
       cell=st.floats(0.05, 5.0), relief=st.floats(0.0, 50.0), holes=st.floats(0.0, 0.9))
def test_features_on_generated_terrains_stay_in_documented_ranges(data, seed, rows, cols, cell, relief, holes):
    """Mars-like generated relief (craters, rocks, dunes) with random NaN holes."""
    RUN["features_generated"] += 1
    t = generate_terrain(seed, TerrainParams(shape=(rows, cols), cell_size=cell, relief_std=relief, n_craters=2))
    heights = np.array(t.heights)
    mask = np.random.default_rng(seed).random(heights.shape) < holes
    mask.flat[0] = False  # keep at least one known cell
    heights[mask] = np.nan
    _check_terrain(data, Terrain(heights, cell))


@fuzz("features_random_heights")
@given(data=st.data(), heights=hnp.arrays(np.float64, st.tuples(st.integers(8, 20), st.integers(8, 20)),
                                          elements=st.one_of(st.floats(-BIG, BIG), st.just(np.nan))),
       cell=st.floats(0.05, 5.0))
def test_features_on_random_height_maps_with_nan_holes_stay_in_documented_ranges(data, heights, cell):
    """Arbitrary (white-noise, cliff-like) heights up to ±1e3 m with arbitrary NaN holes."""
    RUN["features_random_heights"] += 1
    heights = heights.copy()
    if not np.isfinite(heights).any():
        heights[0, 0] = 0.0
    _check_terrain(data, Terrain(heights, cell))
