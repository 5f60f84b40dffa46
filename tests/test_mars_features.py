"""Action features: hand-made terrains with known answers, and the vectorised pass against a
plain per-candidate reference implementation (kept here; benchmarks/mpp_features.py reuses it)."""

import math

import numpy as np
import pytest

from envs.errors import EnvInputError
from envs.mars import (
    FEATURE_NAMES,
    N_SAMPLES,
    FeatureCache,
    Terrain,
    TerrainParams,
    action_features,
    build_grid,
    generate_terrain,
    occlude,
)

I = {n: i for i, n in enumerate(FEATURE_NAMES)}


# ---------------------------------------------------------------- reference implementation
def reference_segment(h, gx, gy, cell, p, q, n_samples=N_SAMPLES):
    """Segment features of p -> q by a plain loop over samples (float64 maths, math module).

    Returns (length, unknown_pct, roughness_max_deg, roughness_mean_deg, pitch_max_deg,
    roll_max_deg), the definitions of envs/mars/features.py.
    """
    rows, cols = h.shape
    dx, dy = q[0] - p[0], q[1] - p[1]
    length = math.hypot(dx, dy)
    if length <= 1e-9:
        return (length, 0.0, 0.0, 0.0, 0.0, 0.0)
    ux, uy = dx / length, dy / length
    u0, u1 = np.float32(p[0] / cell), np.float32(p[1] / cell)
    w0, w1 = np.float32(dx / cell), np.float32(dy / cell)
    unknown, pitch, roll, normals = 0, 0.0, 0.0, []
    for k in range(n_samples):
        t = np.float32((k + 0.5) / n_samples)
        col = min(max(math.floor(u0 + t * w0), 0), cols - 1)
        row = min(max(math.floor(u1 + t * w1), 0), rows - 1)
        if not math.isfinite(h[row, col]):
            unknown += 1
        a, b = gx[row, col], gy[row, col]
        if math.isfinite(a) and math.isfinite(b):
            pitch = max(pitch, abs(math.degrees(math.atan(a * ux + b * uy))))
            roll = max(roll, abs(math.degrees(math.atan(b * ux - a * uy))))
            nn = math.sqrt(1 + a * a + b * b)
            normals.append((-a / nn, -b / nn, 1 / nn))
        else:
            normals.append(None)
    angles = []
    for n1, n2 in zip(normals[:-1], normals[1:]):
        if n1 is None or n2 is None:
            continue
        cx = n1[1] * n2[2] - n1[2] * n2[1]
        cy = n1[2] * n2[0] - n1[0] * n2[2]
        cz = n1[0] * n2[1] - n1[1] * n2[0]
        dot = n1[0] * n2[0] + n1[1] * n2[1] + n1[2] * n2[2]
        angles.append(math.degrees(math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), dot)))
    rmax = max(angles) if angles else 0.0
    rmean = sum(angles) / len(angles) if angles else 0.0
    return (length, 100.0 * unknown / n_samples, rmax, rmean, pitch, roll)


def reference_features(terrain, grid, current, goal, ref_distance=None, n_samples=N_SAMPLES,
                       candidates=None):
    """``[len(candidates), F]`` features, one candidate at a time."""
    h = terrain.heights
    gy, gx = np.gradient(h, terrain.cell_size)
    c, g = np.asarray(current, float), np.asarray(goal, float)
    direct = math.hypot(*(g - c))
    ref = max(direct if ref_distance is None else ref_distance, terrain.cell_size)
    idx = range(grid.n_actions) if candidates is None else candidates
    out = []
    for a in idx:
        w = grid.xy[a]
        s1 = reference_segment(h, gx, gy, terrain.cell_size, c, w, n_samples)
        s2 = reference_segment(h, gx, gy, terrain.cell_size, g, w, n_samples)
        v1, v2 = w - c, g - w
        if s1[0] > 1e-9 and s2[0] > 1e-9:
            cross = v1[0] * v2[1] - v1[1] * v2[0]
            turn = math.degrees(math.atan2(abs(cross), v1[0] * v2[0] + v1[1] * v2[1]))
        else:
            turn = 0.0
        added = max(100.0 * (s1[0] + s2[0] - direct) / ref, 0.0)
        out.append([added, 100.0 * s2[0] / ref, turn, *s1[1:], *s2[1:]])
    return np.array(out)


# ---------------------------------------------------------------- hand-made terrains
def plane(slope_x=0.0, slope_y=0.0, n=64, cell=1.0):
    x = (np.arange(n) + 0.5) * cell
    return Terrain(slope_x * x[None, :] + slope_y * x[:, None], cell)


def feats(terrain, current, goal, **kw):
    return action_features(terrain, current, goal, cache=FeatureCache(), **kw)


def test_flat_plane_has_no_roughness_pitch_or_roll():
    t = plane()
    f = feats(t, (10.5, 20.5), (50.5, 40.5))
    for k in ("roughness_max_deg", "roughness_mean_deg", "pitch_max_deg", "roll_max_deg",
              "unknown_pct"):
        assert np.all(f[:, I[f"seg1_{k}"]] == 0) and np.all(f[:, I[f"seg2_{k}"]] == 0)
    assert np.isfinite(f).all()


def test_tilted_plane_pitch_along_and_roll_across():
    s = math.tan(math.radians(10.0))
    t = plane(slope_x=s)
    grid = build_grid(t)  # 64 x 64 cells of 1 m: waypoints on cell centres
    cur = (10.5, 20.5)
    f = feats(t, cur, (60.5, 60.5))
    along_x = grid.nearest_action((50.5, 20.5))  # heading +x: up the slope
    along_y = grid.nearest_action((10.5, 55.5))  # heading +y: across the slope
    diag = grid.nearest_action((40.5, 50.5))  # 45 degrees
    assert f[along_x, I["seg1_pitch_max_deg"]] == pytest.approx(10.0, abs=1e-4)
    assert f[along_x, I["seg1_roll_max_deg"]] == pytest.approx(0.0, abs=1e-4)
    assert f[along_y, I["seg1_pitch_max_deg"]] == pytest.approx(0.0, abs=1e-4)
    assert f[along_y, I["seg1_roll_max_deg"]] == pytest.approx(10.0, abs=1e-4)
    expect = math.degrees(math.atan(s * math.cos(math.radians(45))))
    assert f[diag, I["seg1_pitch_max_deg"]] == pytest.approx(expect, abs=1e-4)
    assert f[diag, I["seg1_roll_max_deg"]] == pytest.approx(expect, abs=1e-4)
    # A plane is smooth however steep: the surface angle never changes.
    assert np.all(f[:, I["seg1_roughness_max_deg"]] == 0)


def test_kink_roughness_adds_up_to_the_slope_change():
    s = 0.5
    x = np.arange(64) + 0.5
    h = np.where(x > 32, s * (x - 32), 0.0)[None, :].repeat(64, axis=0)
    t = Terrain(h, 1.0)
    grid = build_grid(t)
    f = feats(t, (10.5, 30.5), (60.5, 30.5))
    a = grid.nearest_action((60.5, 30.5))  # segment 1 straight across the kink
    total = math.degrees(math.atan(s))
    n_pairs = N_SAMPLES - 1
    # Normals turn monotonically in one plane, so consecutive angles sum to the total turn.
    assert f[a, I["seg1_roughness_mean_deg"]] * n_pairs == pytest.approx(total, abs=1e-3)
    rmax = f[a, I["seg1_roughness_max_deg"]]
    assert math.degrees(math.atan(s / 2)) - 1e-3 <= rmax <= total + 1e-3
    assert f[a, I["seg1_pitch_max_deg"]] == pytest.approx(total, abs=1e-4)


def test_straight_path_through_goal_and_right_angle():
    t = plane()
    grid = build_grid(t)
    f = feats(t, (10.5, 20.5), (50.5, 20.5))
    on_line = grid.nearest_action((30.5, 20.5))
    assert f[on_line, I["added_distance_pct"]] == pytest.approx(0.0, abs=1e-5)
    assert f[on_line, I["turn_deg"]] == 0.0
    assert f[on_line, I["goal_distance_pct"]] == pytest.approx(50.0, abs=1e-4)

    f = feats(t, (10.5, 10.5), (40.5, 40.5))
    corner = grid.nearest_action((10.5, 40.5))
    assert f[corner, I["turn_deg"]] == pytest.approx(90.0, abs=1e-4)
    direct = math.hypot(30, 30)
    assert f[corner, I["added_distance_pct"]] == pytest.approx(100 * (60 - direct) / direct,
                                                               rel=1e-5)
    back = grid.nearest_action((4.5, 4.5))  # behind the start, goal ahead: a U-turn
    assert f[back, I["turn_deg"]] == pytest.approx(180.0, abs=1e-4)


def test_candidate_equal_to_current_or_goal_is_finite_and_defined():
    t = occlude(generate_terrain(2, TerrainParams(shape=(64, 64), cell_size=1.0)), (10.5, 10.5))
    grid = build_grid(t)
    cur = grid.xy[grid.nearest_action((10.5, 10.5))]
    goal = grid.xy[grid.nearest_action((50.5, 45.5))]
    f = feats(t, cur, goal)
    assert np.isfinite(f).all() and f.dtype == np.float32 and f.shape == (4096, len(FEATURE_NAMES))
    here, there = grid.nearest_action(cur), grid.nearest_action(goal)
    assert np.all(f[here, 3:8] == 0) and f[here, I["turn_deg"]] == 0
    assert f[here, I["added_distance_pct"]] == pytest.approx(0.0, abs=1e-5)
    assert np.all(f[there, 8:13] == 0) and f[there, I["goal_distance_pct"]] == 0
    assert f[there, I["turn_deg"]] == 0
    # current == goal (after the end waypoint reached the goal): still finite.
    assert np.isfinite(feats(t, goal, goal)).all()


def test_unknown_share_counts_samples_on_missing_cells():
    h = np.zeros((64, 64))
    h[:, 32:] = np.nan  # x >= 32 m has no data
    t = Terrain(h, 1.0)
    grid = build_grid(t)
    f = feats(t, (10.5, 20.5), (10.5, 50.5))
    a = grid.nearest_action((50.5, 20.5))
    xs = 10.5 + 40.0 * (np.arange(N_SAMPLES) + 0.5) / N_SAMPLES
    assert f[a, I["seg1_unknown_pct"]] == pytest.approx(100 * np.mean(xs >= 32), abs=1e-4)
    assert f[grid.nearest_action((20.5, 20.5)), I["seg1_unknown_pct"]] == 0
    # Slopes are unknown on and next to missing cells: they count as 0, never NaN.
    assert np.isfinite(f).all()


def test_vectorised_equals_reference_loop():
    t = occlude(generate_terrain(5, TerrainParams(shape=(96, 96), cell_size=0.75)), (20.0, 15.0))
    grid = build_grid(t)
    rng = np.random.default_rng(0)
    cur = grid.xy[grid.nearest_action((20.0, 15.0))]
    goal = np.array([61.3, 55.1])  # not on the grid
    cand = np.concatenate([rng.choice(4096, 250, replace=False),
                           [grid.nearest_action(cur), grid.nearest_action(goal), 0, 4095]])
    for ref in (None, 80.0):
        vec = feats(t, cur, goal, ref_distance=ref)[cand]
        loop = reference_features(t, grid, cur, goal, ref_distance=ref, candidates=cand)
        np.testing.assert_allclose(vec, loop, atol=2e-3, rtol=1e-5)
    assert t.unknown_fraction > 0.05  # the test exercised unknown cells


def test_cache_reuses_states_and_returns_copies():
    t = generate_terrain(1, TerrainParams(shape=(32, 32), cell_size=1.0))
    cache = FeatureCache()
    a = action_features(t, (3.0, 4.0), (20.0, 25.0), cache=cache)
    a[:] = -1  # must not poison the cache
    b = action_features(t, (3.0, 4.0), (20.0, 25.0), cache=cache)
    assert cache.hits == 1 and cache.misses == 1 and (b >= 0).all()
    # A new current point on the same sol reuses the goal pass: only one new pass is computed.
    n_pass = len(cache._passes)
    action_features(t, (5.0, 4.0), (20.0, 25.0), cache=cache)
    assert len(cache._passes) == n_pass + 1


def test_bad_points_raise():
    t = plane(n=16)
    for cur, goal in [((-1.0, 3.0), (5.0, 5.0)), ((3.0, 3.0), (5.0, 99.0)),
                      ((np.nan, 3.0), (5.0, 5.0)), ((1.0, 2.0, 3.0), (5.0, 5.0))]:
        with pytest.raises(EnvInputError):
            feats(t, cur, goal)
    with pytest.raises(EnvInputError):
        feats(t, (3.0, 3.0), (5.0, 5.0), ref_distance=-1.0)


# ---------------------------------------------------------------- properties
from hypothesis import given, settings
from hypothesis import strategies as st


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), hole=st.floats(0.0, 0.9),
       cx=st.floats(0.0, 24.0), cy=st.floats(0.0, 24.0), gx=st.floats(0.0, 24.0),
       gy=st.floats(0.0, 24.0))
def test_features_are_finite_and_in_range(seed, hole, cx, cy, gx, gy):
    rng = np.random.default_rng(seed)
    h = rng.normal(size=(24, 24)).cumsum(axis=0)
    h[rng.random(h.shape) < hole] = np.nan
    h[0, 0] = 1.0  # keep at least one known cell
    t = Terrain(h, 1.0)
    f = feats(t, (cx, cy), (gx, gy))
    assert np.isfinite(f).all() and (f >= 0).all()
    assert (f[:, I["turn_deg"]] <= 180 + 1e-4).all()
    for s in ("seg1", "seg2"):
        assert (f[:, I[f"{s}_unknown_pct"]] <= 100).all()
        assert (f[:, I[f"{s}_pitch_max_deg"]] < 90).all()
        rmean, rmax = f[:, I[f"{s}_roughness_mean_deg"]], f[:, I[f"{s}_roughness_max_deg"]]
        assert (rmean <= rmax + 1e-4).all()
