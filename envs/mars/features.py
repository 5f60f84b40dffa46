"""Per-action path features: for every candidate waypoint, the two straight segments it implies.

For a current point ``c``, a goal ``g`` and a candidate waypoint ``a`` (each of the grid's
4096 waypoints), the path is ``c -> a -> g``. Segment 1 is ``c -> a``, segment 2 is ``a -> g``.
The feature vector of action ``a`` (``F = len(FEATURE_NAMES) = 13``, float32) is, in this order:

====  =========================  ======  ===========  ==============================================
 idx  name                       unit    range        definition
====  =========================  ======  ===========  ==============================================
  0   added_distance_pct         %       [0, inf)     ``100 (|c-a| + |a-g| - |c-g|) / d_ref``
  1   goal_distance_pct          %       [0, inf)     ``100 |a-g| / d_ref`` (left to drive)
  2   turn_deg                   deg     [0, 180]     heading change at ``a`` between c->a and a->g;
                                                      0 when either segment has zero length
  3   seg1_unknown_pct           %       [0, 100]     share of segment samples on cells without data
  4   seg1_roughness_max_deg     deg     [0, 180]     max angle between consecutive surface normals
  5   seg1_roughness_mean_deg    deg     [0, 180]     mean of the same angles
  6   seg1_pitch_max_deg         deg     [0, 90)      max ``|atan(grad h . u)|``, u = unit heading
  7   seg1_roll_max_deg          deg     [0, 90)      max ``|atan(grad h . u_perp)|``
 8-12 seg2_* (same five)                               for segment 2, ``a -> g``
====  =========================  ======  ===========  ==============================================

``d_ref`` is the direct start-goal distance of the episode (supplement: "percent added distance ...
in relation to the direct distance between the start and end waypoints"); by default
``|c - g|``, and never less than one height-map cell (so it stays finite when ``c == g``).

Sampling (exact definition, shared by the vectorised pass and the reference loop in the tests):
a segment from its fixed end ``P`` (the current point for segment 1, the goal for segment 2) to a
waypoint ``Q`` is sampled at ``P + t_k (Q - P)``, ``t_k = (k + 0.5) / S``, ``k = 0..S-1``
(``S = n_samples``, default 32), evaluated in cell units and float32 (see :func:`sample_cells`). A
sample reads the height-map cell it falls in (clipped to the map). On that cell:

- *unknown*: the cell has no height (NaN);
- the terrain gradient ``grad h = (dh/dx, dh/dy)`` is ``np.gradient`` of the height map (central
  differences, one-sided at the border); it is *undefined* on unknown cells and next to them;
- the surface normal is ``(-dh/dx, -dh/dy, 1) / norm``.

Pitch and roll are taken over samples with a defined gradient; roughness over consecutive sample
pairs that both have one, as the angle ``2 asin(|n_k - n_{k+1}| / 2)`` between the normals (the
change of the surface angle along the path). With no such sample the value is 0 (unknown terrain is
counted by the unknown feature instead). A zero-length segment (candidate == current, or
candidate == goal) has all five segment features 0. All features are finite.

Pitch, roll and roughness are symmetric in the direction of travel (absolute values), so a
"fixed end to every waypoint" pass serves both segments and is cached per (terrain, end point):
the goal pass is shared by every state of a sol.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from envs.errors import EnvInputError
from envs.mars.grid import WaypointGrid, build_grid
from envs.mars.terrain import Terrain, check_inside

SEGMENT_FEATURES = ("unknown_pct", "roughness_max_deg", "roughness_mean_deg", "pitch_max_deg",
                    "roll_max_deg")
FEATURE_NAMES: tuple[str, ...] = (
    ("added_distance_pct", "goal_distance_pct", "turn_deg")
    + tuple(f"seg1_{n}" for n in SEGMENT_FEATURES)
    + tuple(f"seg2_{n}" for n in SEGMENT_FEATURES)
)
F = len(FEATURE_NAMES)
#: Index of each feature in the vector.
IDX = {n: i for i, n in enumerate(FEATURE_NAMES)}
#: Samples per segment.
N_SAMPLES = 32
# Below this length (m) a segment counts as zero-length.
_EPS_M = 1e-9


@dataclass
class _Fields:
    """Per-cell lookups of one terrain, padded by one row and column, flattened row-major."""

    unknown: np.ndarray  # [cells] bool: no height
    valid: np.ndarray  # [cells] bool: gradient defined
    gx: np.ndarray  # [cells] float32 dh/dx (0 where not valid)
    gy: np.ndarray  # [cells] float32 dh/dy (0 where not valid)
    nx: np.ndarray  # [cells] float32 unit surface normal
    ny: np.ndarray
    nz: np.ndarray
    stride: int  # cols + 1: row length of the padded table
    cell: float


def _terrain_fields(terrain: Terrain) -> _Fields:
    h = terrain.heights
    gy, gx = np.gradient(h, terrain.cell_size)  # axis 0 = rows = y, axis 1 = cols = x
    valid = np.isfinite(gx) & np.isfinite(gy)
    gx = np.where(valid, gx, 0.0)
    gy = np.where(valid, gy, 0.0)
    norm = np.sqrt(1.0 + gx**2 + gy**2)

    def flat(a: np.ndarray, dtype=np.float32) -> np.ndarray:
        # One extra row and column repeating the border: a sample exactly on the far edge reads
        # the last cell without a clip in the hot loop.
        return np.ascontiguousarray(np.pad(a, ((0, 1), (0, 1)), mode="edge").reshape(-1),
                                    dtype=dtype)

    return _Fields(flat(~terrain.known, bool), flat(valid, bool), flat(gx), flat(gy),
                   flat(-gx / norm), flat(-gy / norm), flat(1.0 / norm), h.shape[1] + 1,
                   terrain.cell_size)


def segment_pass(fields: _Fields, p: np.ndarray, targets: np.ndarray,
                 n_samples: int = N_SAMPLES) -> np.ndarray:
    """The five segment features (+ length) from one end point to many targets, vectorised.

    Args:
        fields: :func:`_terrain_fields` of the terrain.
        p: ``[2]`` fixed end point, or ``[M, 2]`` one per segment (metres, inside the terrain).
        targets: ``[M, 2]`` other ends (metres, inside the terrain).
        n_samples: samples per segment ``S``.

    Returns:
        ``[M, 6]`` float64: length (m), then :data:`SEGMENT_FEATURES` in order.
    """
    p = np.asarray(p, dtype=np.float64)
    d = np.asarray(targets, dtype=np.float64) - p  # [M, 2]
    length = np.hypot(d[:, 0], d[:, 1])
    # Layout [S, M]: reductions over samples run along axis 0, i.e. across contiguous rows,
    # which numpy vectorises (a reduction over a short last axis is several times slower).
    col, row = sample_cells(fields, p, d, n_samples)
    idx = row * fields.stride + col
    valid = fields.valid[idx]
    safe = np.where(length > _EPS_M, length, 1.0)
    ux = (d[:, 0] / safe).astype(np.float32)
    uy = (d[:, 1] / safe).astype(np.float32)
    gx, gy = fields.gx[idx], fields.gy[idx]  # 0 where the gradient is undefined
    # arctan is monotone: take the max slope first, one arctan per segment.
    along = np.abs(gx * ux + gy * uy).max(axis=0)
    across = np.abs(gy * ux - gx * uy).max(axis=0)
    nx, ny, nz = fields.nx[idx], fields.ny[idx], fields.nz[idx]
    pair = valid[1:] & valid[:-1]
    ddx, ddy, ddz = nx[1:] - nx[:-1], ny[1:] - ny[:-1], nz[1:] - nz[:-1]
    # |n_k - n_{k+1}| rather than a dot product: exactly 0 for equal normals in float32.
    chord = np.sqrt(ddx * ddx + ddy * ddy + ddz * ddz)
    ang = 2.0 * np.arcsin(np.minimum(chord * np.float32(0.5), np.float32(1.0)))
    ang = np.where(pair, ang, np.float32(0.0))
    n_pair = pair.sum(axis=0)
    out = np.empty((len(d), 6), dtype=np.float64)
    out[:, 0] = length
    out[:, 1] = 100.0 * fields.unknown[idx].sum(axis=0) / n_samples
    out[:, 2] = np.degrees(ang.max(axis=0))
    out[:, 3] = np.degrees(ang.sum(axis=0, dtype=np.float64) / np.maximum(n_pair, 1))
    out[:, 4] = np.degrees(np.arctan(along))
    out[:, 5] = np.degrees(np.arctan(across))
    out[length <= _EPS_M, 1:] = 0.0
    return out


def sample_cells(fields: _Fields, p: np.ndarray, d: np.ndarray,
                 n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Height-map ``(col, row)`` of the samples of segments ``p -> p + d``: ``[S, M]`` each.

    In cell units and float32 (exactly as the reference does it): ``u = p / cell`` and
    ``w = d / cell`` in float64, rounded to float32, then ``floor(u + t_k * w)`` with
    ``t_k = float32((k + 0.5) / S)``, clipped to the map (the padded last row / column holds a copy
    of the border, so no clip is needed here).
    """
    t = ((np.arange(n_samples) + 0.5) / n_samples).astype(np.float32)[:, None]
    u = (p / fields.cell).astype(np.float32)
    w = (d / fields.cell).astype(np.float32)
    cx = u[..., 0] + t * w[:, 0]
    cy = u[..., 1] + t * w[:, 1]
    # Samples lie between two points of the terrain, so cx, cy >= 0: truncation is floor. A
    # point on the far edge lands in the padding row / column, a copy of the border cell.
    return cx.astype(np.intp), cy.astype(np.intp)


@dataclass
class FeatureCache:
    """LRU caches: terrain fields, end-point passes and whole feature arrays.

    Keys use the terrain's content hash, so regenerating the same sol reuses the entries.
    ``hits`` / ``misses`` count whole-feature lookups (for tests and diagnostics).
    """

    max_passes: int = 192
    max_features: int = 64
    max_terrains: int = 16
    _fields: OrderedDict = field(default_factory=OrderedDict)
    _passes: OrderedDict = field(default_factory=OrderedDict)
    _features: OrderedDict = field(default_factory=OrderedDict)
    hits: int = 0
    misses: int = 0

    @staticmethod
    def _get(store: OrderedDict, key):
        v = store.get(key)
        if v is not None:
            store.move_to_end(key)
        return v

    @staticmethod
    def _put(store: OrderedDict, key, value, limit: int) -> None:
        store[key] = value
        store.move_to_end(key)
        while len(store) > limit:
            store.popitem(last=False)

    def fields(self, terrain: Terrain) -> _Fields:
        f = self._get(self._fields, terrain.key)
        if f is None:
            f = _terrain_fields(terrain)
            self._put(self._fields, terrain.key, f, self.max_terrains)
        return f

    def clear(self) -> None:
        self._fields.clear()
        self._passes.clear()
        self._features.clear()
        self.hits = self.misses = 0


#: The cache used when none is passed.
DEFAULT_CACHE = FeatureCache()


def _point_key(p: np.ndarray) -> tuple[float, float]:
    return (round(float(p[0]), 9), round(float(p[1]), 9))


def end_point_pass(terrain: Terrain, grid: WaypointGrid, p: object, n_samples: int = N_SAMPLES,
                   cache: FeatureCache | None = None) -> np.ndarray:
    """Segment features from ``p`` (metres) to every waypoint: ``[n*n, 6]`` (length m, then
    :data:`SEGMENT_FEATURES`), cached per (terrain, grid size, p, n_samples). Read-only."""
    cache = DEFAULT_CACHE if cache is None else cache
    pt = np.asarray(p, dtype=np.float64)
    key = (terrain.key, grid.n, _point_key(pt), n_samples)
    out = cache._get(cache._passes, key)
    if out is None:
        out = segment_pass(cache.fields(terrain), pt, grid.xy, n_samples)
        out.setflags(write=False)
        cache._put(cache._passes, key, out, cache.max_passes)
    return out


def _check_n_samples(n_samples: object) -> int:
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer, float)) \
            or not np.isfinite(n_samples) or int(n_samples) != n_samples or int(n_samples) < 2:
        raise EnvInputError(f"n_samples must be an integer >= 2, got {n_samples!r}")
    return int(n_samples)


def action_features(terrain: Terrain, current: object, goal: object, *,
                    grid: WaypointGrid | None = None, ref_distance: float | None = None,
                    n_samples: int = N_SAMPLES, cache: FeatureCache | None = None) -> np.ndarray:
    """Features of every candidate waypoint for the path ``current -> candidate -> goal``.

    Args:
        terrain: the height map (NaN = unknown).
        current: ``(x, y)`` metres, inside the terrain.
        goal: ``(x, y)`` metres, inside the terrain.
        grid: the waypoint grid (default :func:`build_grid(terrain)`).
        ref_distance: ``d_ref`` in metres (the episode's direct start-goal distance); default
            ``|current - goal|``; clamped below at one cell size.
        n_samples: samples per segment.
        cache: a :class:`FeatureCache` (default the module's).

    Returns:
        ``[n*n, F]`` float32 in :data:`FEATURE_NAMES` order (a fresh, writable array).
    """
    cache = DEFAULT_CACHE if cache is None else cache
    grid = build_grid(terrain) if grid is None else grid
    n_samples = _check_n_samples(n_samples)
    c = np.array(check_inside(terrain, current, "current"))
    g = np.array(check_inside(terrain, goal, "goal"))
    ref = _check_ref(terrain, ref_distance, float(np.hypot(*(g - c))))
    key = (terrain.key, grid.n, _point_key(c), _point_key(g), round(ref, 9), n_samples)
    hit = cache._get(cache._features, key)
    if hit is not None:
        cache.hits += 1
        return hit.copy()
    cache.misses += 1
    s1 = end_point_pass(terrain, grid, c, n_samples, cache)
    s2 = end_point_pass(terrain, grid, g, n_samples, cache)
    out = _assemble(c, grid.xy, g, s1, s2, ref)
    cache._put(cache._features, key, out, cache.max_features)
    return out.copy()


def _assemble(c: np.ndarray, a: np.ndarray, g: np.ndarray, s1: np.ndarray, s2: np.ndarray,
              ref: float) -> np.ndarray:
    """Path features ``[M, F]`` float32 from the segment passes ``s1`` (c -> a) and ``s2`` (g -> a).

    ``c``: ``[2]`` or ``[M, 2]`` current points; ``a``: ``[M, 2]`` candidates; ``g``: ``[2]`` goal.
    """
    out = np.empty((len(a), F), dtype=np.float32)
    l1, l2 = s1[:, 0], s2[:, 0]
    v1 = a - c
    v2 = g - a
    direct = np.hypot(*(g - c).T) if np.ndim(c) == 2 else float(np.hypot(*(g - c)))
    out[:, 0] = np.maximum(100.0 * (l1 + l2 - direct) / ref, 0.0)  # >= 0 up to rounding
    out[:, 1] = 100.0 * l2 / ref
    cross = v1[:, 0] * v2[:, 1] - v1[:, 1] * v2[:, 0]
    dot = (v1 * v2).sum(axis=1)
    # atan2(|cross|, dot): exactly 0 on a straight line, accurate near 0 and 180 degrees.
    turn = np.degrees(np.arctan2(np.abs(cross), dot))
    out[:, 2] = np.where((l1 > _EPS_M) & (l2 > _EPS_M), turn, 0.0)
    out[:, 3:8] = s1[:, 1:]
    out[:, 8:13] = s2[:, 1:]
    return out


def _check_ref(terrain: Terrain, ref_distance: object, direct: float) -> float:
    if ref_distance is None:
        ref = direct
    else:
        try:
            ref = float(ref_distance)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            ref = float("nan")
        if not np.isfinite(ref) or ref < 0:
            raise EnvInputError(
                f"ref_distance must be a finite distance >= 0 m, got {ref_distance!r}")
    return max(ref, terrain.cell_size)


def _inside_points(terrain: Terrain, points: object, name: str) -> np.ndarray:
    """``points`` as finite ``[2]`` / ``[M, 2]`` metres inside the terrain, else EnvInputError."""
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise EnvInputError(f"{name} must be (x, y) points in metres, got {points!r}") from None
    if p.shape[-1:] != (2,) or p.ndim > 2 or not np.all(np.isfinite(p)):
        raise EnvInputError(f"{name} must be finite (x, y) points of shape [2] or [M, 2], got shape {list(p.shape)}")
    h, w = terrain.heights.shape
    xmax, ymax = w * terrain.cell_size, h * terrain.cell_size
    flat = p.reshape(-1, 2)
    if np.any((flat < 0) | (flat > [xmax, ymax])):
        raise EnvInputError(f"{name} must lie inside the terrain [0, {xmax}] x [0, {ymax}] m")
    return p


def pair_features(terrain: Terrain, current: np.ndarray, candidates: np.ndarray, goal: object, *,
                  ref_distance: float | None = None, n_samples: int = N_SAMPLES,
                  cache: FeatureCache | None = None) -> np.ndarray:
    """Features of arbitrary (current, candidate) pairs towards one goal, vectorised, no caching.

    Args:
        current: ``[M, 2]`` (or ``[2]``) current points, metres.
        candidates: ``[M, 2]`` candidate waypoints, metres.
        goal: ``(x, y)`` metres.
        ref_distance: ``d_ref`` (m) for every pair; default ``|current - goal|`` per pair.

    Returns:
        ``[M, F]`` float32, identical to the matching rows of :func:`action_features`.
    """
    cache = DEFAULT_CACHE if cache is None else cache
    n_samples = _check_n_samples(n_samples)
    c = _inside_points(terrain, current, "current")
    a = _inside_points(terrain, candidates, "candidates").reshape(-1, 2)
    if c.ndim == 2 and c.shape[0] not in (1, a.shape[0]):
        raise EnvInputError(f"current must be [2] or [{a.shape[0]}, 2] like candidates, got {list(c.shape)}")
    c = c.reshape(-1, 2) if c.ndim == 2 else c
    g = np.array(check_inside(terrain, goal, "goal"))
    fields = cache.fields(terrain)
    s1 = segment_pass(fields, c, a, n_samples)
    s2 = segment_pass(fields, g, a, n_samples)
    if ref_distance is None:
        direct = np.hypot(*(g - np.broadcast_to(c, a.shape)).T)
        ref = np.maximum(direct, terrain.cell_size)
    else:
        ref = _check_ref(terrain, ref_distance, 0.0)
    return _assemble(c, a, g, s1, s2, ref)


def direct_unknown_fraction(terrain: Terrain, current: object, goal: object,
                            n_samples: int = N_SAMPLES, cache: FeatureCache | None = None) -> float:
    """Share (``[0, 1]``) of the straight line ``current -> goal`` over unknown cells, sampled as a
    segment from ``current``; 0 when ``current == goal``."""
    cache = DEFAULT_CACHE if cache is None else cache
    c = np.asarray(current, dtype=np.float64)
    seg = segment_pass(cache.fields(terrain), c, np.asarray(goal, np.float64)[None, :], n_samples)
    return float(seg[0, 1] / 100.0)
