"""Terrain type, generator, loaders, viewshed and the waypoint grid's IDW heights."""

import numpy as np
import pytest

from envs.errors import EnvInputError
from envs.mars import (
    Terrain,
    TerrainParams,
    action_to_cell,
    build_grid,
    cell_to_action,
    check_action,
    generate_terrain,
    load_terrain,
    occlude,
    save_terrain,
    viewshed,
)

SMALL = TerrainParams(shape=(64, 64), cell_size=1.0)


def test_generator_is_seeded_and_mars_like():
    a = generate_terrain(3, SMALL)
    b = generate_terrain(3, SMALL)
    c = generate_terrain(4, SMALL)
    assert np.array_equal(a.heights, b.heights) and a.key == b.key
    assert not np.allclose(a.heights, c.heights) and a.key != c.key
    assert a.shape == (64, 64) and a.cell_size == 1.0 and np.isfinite(a.heights).all()
    # Relief exists but is gentle on average (Mars plains, not a mountain range).
    slope = np.degrees(np.arctan(np.hypot(*np.gradient(a.heights, a.cell_size))))
    assert 0.5 < np.median(slope) < 20


def test_crater_has_a_bowl_and_a_raised_rim():
    p = TerrainParams(shape=(96, 96), cell_size=1.0, relief_std=0.0, n_craters=1,
                      crater_radius=(15.0, 15.0), rock_density=0.0, dune_amplitude=0.0)
    t = generate_terrain(1, p)
    h = t.heights
    lowest = np.unravel_index(np.argmin(h), h.shape)
    assert h.min() < -2.0  # bowl: depth = 0.2 * 15 m minus the rim
    assert h.max() > 0.5  # raised rim above the surrounding plain (0)
    # The rim (highest ring) lies about one radius from the bowl's lowest point.
    top = np.unravel_index(np.argmax(h), h.shape)
    assert 10 < np.hypot(top[0] - lowest[0], top[1] - lowest[1]) < 20


def test_rocks_and_dunes_add_relief():
    base = dict(shape=(64, 64), cell_size=0.5, relief_std=0.0, n_craters=0)
    flat = generate_terrain(0, TerrainParams(**base, rock_density=0.0, dune_amplitude=0.0))
    rocks = generate_terrain(0, TerrainParams(**base, rock_density=2.0, dune_amplitude=0.0))
    dunes = generate_terrain(0, TerrainParams(**base, rock_density=0.0, dune_coverage=1.0,
                                              dune_amplitude=0.3))
    assert np.ptp(flat.heights) == 0
    assert rocks.heights.max() > 0.1 and rocks.heights.min() >= 0  # bumps on the plain
    assert dunes.heights.max() > 0.1 and dunes.heights.min() < -0.1  # crests and troughs


@pytest.mark.parametrize(
    "heights, cell",
    [
        (np.full((16, 16), np.nan), 1.0),  # no valid data
        (np.zeros(16), 1.0),  # 1-D
        (np.zeros((16, 16, 2)), 1.0),  # 3-D
        (np.zeros((5, 40)), 1.0),  # too small
        (np.zeros((16, 16)), 0.0),  # bad cell size
        (np.zeros((16, 16)), -1.0),
        (np.zeros((16, 16)), np.nan),
        (np.zeros((16, 16)), np.inf),
        (np.zeros((16, 16)), "big"),
        (np.array([["a"] * 16] * 16), 1.0),  # not numbers
        (np.where(np.eye(16) > 0, np.inf, 0.0), 1.0),  # inf heights
    ],
)
def test_bad_terrain_input_raises(heights, cell):
    with pytest.raises(EnvInputError):
        Terrain(heights, cell)


def test_load_npy_npz_roundtrip_and_nan(tmp_path):
    h = np.arange(256, dtype=float).reshape(16, 16)
    h[3, 4] = np.nan
    np.save(tmp_path / "dem.npy", h)
    t = load_terrain(tmp_path / "dem.npy", cell_size=0.25)
    assert t.cell_size == 0.25 and np.isnan(t.heights[3, 4]) and t.known.sum() == 255
    np.savez(tmp_path / "dem.npz", heights=h, cell_size=0.5)
    assert load_terrain(tmp_path / "dem.npz").cell_size == 0.5
    saved = save_terrain(t, tmp_path / "again.npz")
    back = load_terrain(saved)
    assert back.key == t.key
    # nodata sentinel
    h2 = np.zeros((16, 16))
    h2[0, 0] = -9999
    np.save(tmp_path / "nd.npy", h2)
    assert np.isnan(load_terrain(tmp_path / "nd.npy", 1.0, nodata=-9999).heights[0, 0])


def test_load_bad_files_raise(tmp_path):
    (tmp_path / "text.npy").write_text("not an array")
    (tmp_path / "dem.csv").write_text("1,2,3")
    np.save(tmp_path / "nocell.npy", np.zeros((16, 16)))
    np.save(tmp_path / "flat1d.npy", np.zeros(300))
    np.savez(tmp_path / "two.npz", a=np.zeros((16, 16)), b=np.zeros((16, 16)))
    np.save(tmp_path / "strings.npy", np.array([["x"] * 16] * 16))
    cases = [("text.npy", 1.0), ("dem.csv", 1.0), ("nocell.npy", None), ("flat1d.npy", 1.0),
             ("two.npz", 1.0), ("strings.npy", 1.0), ("missing.npy", 1.0),
             ("nocell.npy", -2.0)]
    for name, cell in cases:
        with pytest.raises(EnvInputError):
            load_terrain(tmp_path / name, cell)


def test_geotiff_without_rasterio_is_a_clear_error(tmp_path):
    pytest.importorskip("numpy")
    try:
        import rasterio  # noqa: F401
    except ImportError:
        (tmp_path / "dem.tif").write_bytes(b"II*\x00")
        with pytest.raises(EnvInputError, match="rasterio"):
            load_terrain(tmp_path / "dem.tif")
    else:
        pytest.skip("rasterio is installed")


def test_viewshed_wall_hides_what_is_behind_it():
    h = np.zeros((40, 40))
    h[:, 20] = 5.0  # a wall along x = 20..21 m
    h[:, 10] = 0.3  # a low ridge that a 2 m mast sees over
    t = Terrain(h, 1.0)
    vis = viewshed(t, (5.5, 20.5), mast_height=2.0)
    assert vis[20, 15]  # in front of the wall
    assert vis[20, 12]  # just behind the low ridge: still in sight
    assert vis[20, 20]  # the wall's face
    assert not vis[20, 30] and not vis[20, 25] and not vis[5, 35]  # behind the wall
    occ = occlude(t, (5.5, 20.5))
    assert np.isnan(occ.heights[20, 30]) and occ.heights[20, 15] == 0.0
    # Without the wall everything is visible on a plane.
    assert viewshed(Terrain(np.zeros((40, 40)), 1.0), (5.5, 20.5)).all()


def test_viewshed_bad_observer():
    t = Terrain(np.zeros((16, 16)), 1.0)
    with pytest.raises(EnvInputError):
        viewshed(t, (100.0, 3.0))
    with pytest.raises(EnvInputError):
        viewshed(t, (3.0, 3.0), mast_height=-1.0)


def _brute_idw(h, cell, p):
    rows, cols = np.nonzero(np.isfinite(h))
    pts = np.column_stack([(cols + 0.5) * cell, (rows + 0.5) * cell])
    d = np.hypot(*(pts - p).T)
    order = np.argsort(d, kind="stable")
    if d[order[3]] + 1e-9 >= d[order[4]]:  # tie at the 4th neighbour: ambiguous, skip
        return None
    d4, h4 = d[order[:4]], h[rows[order[:4]], cols[order[:4]]]
    if d4[0] == 0:
        return h4[0]
    return np.sum(h4 / d4) / np.sum(1 / d4)


def test_idw_matches_hand_computation_around_nan():
    h = 10.0 * np.arange(8)[:, None] + np.arange(8)[None, :]  # h[r, c] = 10 r + c
    h[1, 1] = np.nan
    t = Terrain(h, 1.0)
    grid = build_grid(t, n=5)
    # Point (1.3, 1.1): its nearest cell (r1, c1) has no data, so the 4 nearest known are
    # r0c1 (h=1, d=sqrt(.4)), r1c0 (h=10, d=sqrt(.8)), r0c0 (h=0, d=1), r1c2 (h=12, d=sqrt(1.6)).
    d = np.sqrt([0.4, 0.8, 1.0, 1.6])
    hv = np.array([1.0, 10.0, 0.0, 12.0])
    expected = np.sum(hv / d) / np.sum(1 / d)
    assert grid.height_at(np.array([1.3, 1.1])) == pytest.approx(expected, rel=1e-12)
    # On a cell centre the formula's limit is that cell's height.
    assert grid.height_at(np.array([2.5, 3.5])) == pytest.approx(32.0)
    # Every grid waypoint equals the formula over its 4 nearest known cells (brute force).
    checked = 0
    for k, p in enumerate(grid.xy):
        ref = _brute_idw(h, 1.0, p)
        if ref is not None:
            assert grid.heights[k] == pytest.approx(ref, rel=1e-12)
            checked += 1
    assert checked >= 10


def test_action_mapping():
    assert action_to_cell(0) == (0, 0)
    assert action_to_cell(65) == (1, 1)
    assert action_to_cell(4095) == (63, 63)
    assert all(cell_to_action(*action_to_cell(a)) == a for a in (0, 7, 64, 1000, 4095))
    t = Terrain(np.zeros((64, 32)), 2.0)  # 64 m wide, 128 m tall
    g = build_grid(t)
    assert g.xy.shape == (4096, 2)
    assert np.allclose(g.action_xy(64 * 3 + 5), [(5 + 0.5) * 1.0, (3 + 0.5) * 2.0])
    assert g.nearest_action(g.xy[1234]) == 1234
    for bad in (-1, 4096, 1.5, "3", None, True):
        with pytest.raises(EnvInputError):
            check_action(bad)


def test_geotiff_loads_heights_cell_size_and_nodata(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    from rasterio.transform import from_origin

    heights = np.arange(20 * 24, dtype=np.float32).reshape(20, 24) / 10.0
    heights[3, 4] = -9999.0  # the file's no-data marker
    path = tmp_path / "dem.tif"
    with rasterio.open(path, "w", driver="GTiff", height=20, width=24, count=1, dtype="float32",
                       transform=from_origin(500000.0, 4000000.0, 0.5, 0.5), nodata=-9999.0) as dst:
        dst.write(heights, 1)
    terrain = load_terrain(path)
    assert terrain.heights.shape == (20, 24)
    assert terrain.cell_size == 0.5  # from the geotransform
    assert np.isnan(terrain.heights[3, 4])  # no-data became unknown
    known = ~np.isnan(terrain.heights)
    assert known.sum() == 20 * 24 - 1
    # rows may be flipped into the terrain's y-up frame; the set of known heights is preserved
    np.testing.assert_allclose(np.sort(terrain.heights[known]), np.sort(heights[heights != -9999.0]), rtol=1e-6)
