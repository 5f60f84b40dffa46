"""Terrain: a metric height map with unknown cells, a Mars-like generator and DEM loaders.

Coordinates used everywhere in :mod:`envs.mars`:

- a height map ``heights[row, col]`` (metres, ``float64``); ``NaN`` marks a cell without data;
- cell ``(row, col)`` covers ``x in [col * cell_size, (col + 1) * cell_size)`` and
  ``y in [row * cell_size, (row + 1) * cell_size)``, so x runs along columns (east) and y along
  rows;
- positions ``(x, y)`` are metres in that frame; the terrain spans ``[0, width_m] x [0, height_m]``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from envs.errors import EnvInputError

#: Smallest accepted height map side (cells): below this slopes and the 64x64 grid mean little.
MIN_SIDE = 8


def _check_cell_size(cell_size: object, name: str = "cell_size") -> float:
    try:
        value = float(cell_size)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise EnvInputError(
            f"{name} must be a positive finite number of metres, got {cell_size!r}"
        ) from None
    if not np.isfinite(value) or value <= 0:
        raise EnvInputError(f"{name} must be a positive finite number of metres, got {cell_size!r}")
    return value


def _check_heights(heights: object, name: str = "heights") -> np.ndarray:
    try:
        arr = np.asarray(heights)
    except Exception as exc:  # ragged lists and the like
        raise EnvInputError(
            f"{name} must be a 2-D numeric array, got {type(heights).__name__}") from exc
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise EnvInputError(f"{name} must be a 2-D numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise EnvInputError(f"{name} must be a 2-D array [rows, cols], got shape {arr.shape}")
    if min(arr.shape) < MIN_SIDE:
        raise EnvInputError(
            f"{name} must be at least {MIN_SIDE}x{MIN_SIDE} cells, got shape {arr.shape}"
        )
    arr = arr.astype(np.float64, copy=True)
    if np.isinf(arr).any():
        raise EnvInputError(f"{name} must hold finite heights or NaN for missing data, found inf")
    if not np.isfinite(arr).any():
        raise EnvInputError(f"{name} has no valid data: every cell is NaN")
    return arr


@dataclass(frozen=True, eq=False)
class Terrain:
    """A height map with a metric cell size.

    Attributes:
        heights: ``[rows, cols]`` float64 metres, ``NaN`` = no data (read-only copy).
        cell_size: side of one square cell in metres (positive, finite).
        name: free label (for example ``"sol-12"`` or a file name).
    """

    heights: np.ndarray
    cell_size: float
    name: str = ""

    def __post_init__(self) -> None:
        arr = _check_heights(self.heights)
        arr.setflags(write=False)
        object.__setattr__(self, "heights", arr)
        object.__setattr__(self, "cell_size", _check_cell_size(self.cell_size))

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the height map."""
        return self.heights.shape  # type: ignore[return-value]

    @property
    def width_m(self) -> float:
        """Extent along x (columns), metres."""
        return self.shape[1] * self.cell_size

    @property
    def height_m(self) -> float:
        """Extent along y (rows), metres."""
        return self.shape[0] * self.cell_size

    @cached_property
    def known(self) -> np.ndarray:
        """``[rows, cols]`` bool: the cell has a height."""
        k = np.isfinite(self.heights)
        k.setflags(write=False)
        return k

    @property
    def unknown_fraction(self) -> float:
        """Share of cells without data, in ``[0, 1)``."""
        return float(1.0 - self.known.mean())

    @cached_property
    def key(self) -> str:
        """Content hash (heights and cell size): the cache key of everything derived from it."""
        h = hashlib.blake2b(digest_size=12)
        h.update(np.asarray(self.shape, np.int64).tobytes())
        h.update(np.float64(self.cell_size).tobytes())
        h.update(np.ascontiguousarray(self.heights).tobytes())
        return h.hexdigest()

    def contains(self, xy: object) -> bool:
        """Whether the point ``(x, y)`` (metres) lies in ``[0, width_m] x [0, height_m]``."""
        x, y = check_point(xy, "xy")
        return 0.0 <= x <= self.width_m and 0.0 <= y <= self.height_m

    def cell_of(self, xy: object) -> tuple[int, int]:
        """``(row, col)`` of the cell holding ``(x, y)``; the far edge maps to the last cell."""
        x, y = check_point(xy, "xy")
        col = int(np.clip(np.floor(x / self.cell_size), 0, self.shape[1] - 1))
        row = int(np.clip(np.floor(y / self.cell_size), 0, self.shape[0] - 1))
        return row, col

    def with_heights(self, heights: np.ndarray, name: str | None = None) -> Terrain:
        """Same cell size, new heights (for example with occluded cells set to NaN)."""
        return Terrain(heights, self.cell_size, self.name if name is None else name)


def check_point(xy: object, name: str) -> tuple[float, float]:
    """Validate a 2-D point ``(x, y)`` in metres; returns two floats."""
    try:
        arr = np.asarray(xy, dtype=np.float64)
    except (TypeError, ValueError):
        raise EnvInputError(f"{name} must be a point (x, y) in metres, got {xy!r}") from None
    if arr.shape != (2,) or not np.isfinite(arr).all():
        raise EnvInputError(f"{name} must be a finite point (x, y) in metres, got {xy!r}")
    return float(arr[0]), float(arr[1])


def check_inside(terrain: Terrain, xy: object, name: str) -> tuple[float, float]:
    """Validate that ``xy`` is a point inside the terrain extent; returns it as floats."""
    x, y = check_point(xy, name)
    if not (0.0 <= x <= terrain.width_m and 0.0 <= y <= terrain.height_m):
        raise EnvInputError(
            f"{name} must lie inside the terrain, x in [0, {terrain.width_m:g}] and "
            f"y in [0, {terrain.height_m:g}] metres, got ({x:g}, {y:g})"
        )
    return x, y


# --------------------------------------------------------------------------------------------
# Generator
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TerrainParams:
    """Parameters of the Mars-like height map generator (all lengths in metres).

    Relief: spectral synthesis, power spectrum ``~ f^-relief_beta``, scaled to ``relief_std``.
    Craters: ``n_craters`` bowls, radii log-uniform in ``crater_radius``, depth
    ``crater_depth_ratio * radius``, raised rim of ``crater_rim_ratio * depth``.
    Rocks: ``rock_density`` per 100 m^2, radii uniform in ``rock_radius``, heights
    ``rock_height_ratio * radius`` (half-ellipsoids).
    Dunes / ripples: sinusoidal crests of ``dune_wavelength`` and ``dune_amplitude`` with a random
    direction, asymmetric (steeper lee side), present on a smooth patchy mask covering about
    ``dune_coverage`` of the map.
    """

    shape: tuple[int, int] = (256, 256)
    cell_size: float = 0.5
    relief_std: float = 1.0
    relief_beta: float = 4.4
    n_craters: int = 6
    crater_radius: tuple[float, float] = (3.0, 20.0)
    crater_depth_ratio: float = 0.2
    crater_rim_ratio: float = 0.25
    rock_density: float = 0.3
    rock_radius: tuple[float, float] = (0.25, 0.9)
    rock_height_ratio: float = 0.8
    dune_wavelength: float = 6.0
    dune_amplitude: float = 0.15
    dune_coverage: float = 0.35

    def __post_init__(self) -> None:
        shape = tuple(int(s) for s in self.shape)
        if len(shape) != 2 or min(shape) < MIN_SIDE:
            raise EnvInputError(
                f"shape must be (rows, cols) with both >= {MIN_SIDE}, got {self.shape!r}"
            )
        object.__setattr__(self, "shape", shape)
        _check_cell_size(self.cell_size)
        for name in ("relief_std", "crater_depth_ratio", "crater_rim_ratio", "rock_density",
                     "rock_height_ratio", "dune_amplitude", "dune_coverage"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise EnvInputError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.n_craters < 0:
            raise EnvInputError(f"n_craters must be >= 0, got {self.n_craters!r}")
        for name in ("crater_radius", "rock_radius"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi and np.isfinite(hi)):
                raise EnvInputError(
                    f"{name} must be (low, high) with 0 < low <= high, got {(lo, hi)}")
        if not self.dune_wavelength > 0:
            raise EnvInputError(f"dune_wavelength must be > 0 m, got {self.dune_wavelength!r}")

    def to_dict(self) -> dict:
        """JSON-friendly form (tuples become lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> TerrainParams:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def _fractal_relief(rng: np.random.Generator, shape: tuple[int, int], cell: float,
                    beta: float, std: float) -> np.ndarray:
    # Spectral synthesis: white noise shaped by |f|^(-beta/2) in amplitude gives a power spectrum
    # ~ f^-beta (beta ~ 3 is a typical planetary surface, fractal dimension ~ 2.0-2.5).
    rows, cols = shape
    fy = np.fft.fftfreq(rows, d=cell)[:, None]
    fx = np.fft.rfftfreq(cols, d=cell)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = np.inf  # no mean component
    amp = f ** (-beta / 2.0)
    half = (rows, cols // 2 + 1)
    noise = rng.standard_normal(half) + 1j * rng.standard_normal(half)
    z = np.fft.irfft2(noise * amp, s=shape)
    sd = z.std()
    return z * (std / sd) if sd > 0 else z


def _crater_profile(r: np.ndarray, radius: float, depth: float, rim: float) -> np.ndarray:
    # Bowl (parabolic floor) inside, raised rim decaying outside: the classic simple crater.
    rho = r / radius
    inside = depth * (rho**2 - 1.0) + rim
    outside = rim * np.exp(-((rho - 1.0) / 0.35) ** 2)
    return np.where(rho < 1.0, np.minimum(inside, rim), outside)


def generate_terrain(seed: int | np.random.Generator | None = 0,
                     params: TerrainParams | None = None, name: str | None = None) -> Terrain:
    """A seeded Mars-like height map (fully known: occlusion is :func:`envs.mars.viewshed.occlude`).

    Args:
        seed: an int (or a Generator); the same seed and params give the same terrain.
        params: generator parameters, default :class:`TerrainParams()` (256x256 cells at 0.5 m).
        name: label of the terrain, default ``"generated-<seed>"``.

    Returns:
        :class:`Terrain` with ``params.shape`` cells of ``params.cell_size`` metres.
    """
    p = params or TerrainParams()
    if not (seed is None or isinstance(seed, (np.random.Generator, int, np.integer))) or isinstance(seed, bool) \
            or (isinstance(seed, (int, np.integer)) and seed < 0):
        raise EnvInputError(f"seed must be an integer >= 0, a numpy Generator or None, got {seed!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    rows, cols = p.shape
    cell = float(p.cell_size)
    z = _fractal_relief(rng, p.shape, cell, p.relief_beta, p.relief_std)
    ys = (np.arange(rows) + 0.5) * cell
    xs = (np.arange(cols) + 0.5) * cell
    width, height = cols * cell, rows * cell

    # Craters: a loop over a handful of craters, each touching only its own window.
    lo, hi = p.crater_radius
    for _ in range(p.n_craters):
        radius = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        depth = p.crater_depth_ratio * radius
        rim = p.crater_rim_ratio * depth
        reach = 2.5 * radius
        r0, r1 = np.searchsorted(ys, [cy - reach, cy + reach])
        c0, c1 = np.searchsorted(xs, [cx - reach, cx + reach])
        if r0 >= r1 or c0 >= c1:
            continue
        r = np.hypot(xs[None, c0:c1] - cx, ys[r0:r1, None] - cy)
        z[r0:r1, c0:c1] += _crater_profile(r, radius, depth, rim)

    # Dunes / ripples on a patchy mask: a smooth random field thresholded at its quantile.
    if p.dune_amplitude > 0 and p.dune_coverage > 0:
        theta = rng.uniform(0, np.pi)
        phase = rng.uniform(0, 2 * np.pi)
        s = (np.cos(theta) * xs[None, :] + np.sin(theta) * ys[:, None]) * (
            2 * np.pi / p.dune_wavelength)
        # Asymmetric crest: a sine plus its second harmonic gives a gentle stoss / steep lee side.
        wave = np.sin(s + phase) + 0.35 * np.sin(2 * (s + phase))
        mask_field = _fractal_relief(rng, p.shape, cell, 4.0, 1.0)
        thr = np.quantile(mask_field, 1.0 - min(p.dune_coverage, 1.0))
        mask = np.clip((mask_field - thr) / 0.3, 0.0, 1.0)
        z += p.dune_amplitude * wave * mask

    # Rocks: half-ellipsoids in small windows.
    n_rocks = rng.poisson(p.rock_density * width * height / 100.0)
    rlo, rhi = p.rock_radius
    for _ in range(int(n_rocks)):
        radius = rng.uniform(rlo, rhi)
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        r0, r1 = np.searchsorted(ys, [cy - radius, cy + radius])
        c0, c1 = np.searchsorted(xs, [cx - radius, cx + radius])
        if r0 >= r1 or c0 >= c1:
            continue
        q = 1.0 - ((xs[None, c0:c1] - cx) ** 2 + (ys[r0:r1, None] - cy) ** 2) / radius**2
        z[r0:r1, c0:c1] += p.rock_height_ratio * radius * np.sqrt(np.clip(q, 0.0, None))

    default = f"generated-{seed}" if isinstance(seed, int) else "generated"
    label = name if name is not None else default
    return Terrain(z, cell, label)


# --------------------------------------------------------------------------------------------
# Loaders
# --------------------------------------------------------------------------------------------


def save_terrain(terrain: Terrain, path: str | Path) -> Path:
    """Write ``heights`` and ``cell_size`` to ``.npz`` (no pickle), for :func:`load_terrain`."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    np.savez(path, heights=np.asarray(terrain.heights), cell_size=np.float64(terrain.cell_size),
             name=np.str_(terrain.name))
    return path


def load_terrain(path: str | Path, cell_size: float | None = None, *, key: str = "heights",
                 nodata: float | None = None) -> Terrain:
    """Load a real (or saved) elevation model into a :class:`Terrain`.

    Args:
        path: ``.npy`` (a 2-D array, needs ``cell_size``), ``.npz`` (array under ``key`` or the only
            array; a ``cell_size`` entry is used when the argument is None) or GeoTIFF
            (``.tif``/``.tiff``, needs the optional ``rasterio``; the cell size comes from the
            geotransform, the nodata value becomes NaN).
        cell_size: metres per cell; overrides the file's.
        key: array name inside an ``.npz``.
        nodata: extra value to treat as missing (besides NaN).

    Raises:
        EnvInputError: missing file, a file that is not a height map, bad cell size, no valid data,
            a non-2-D or too small array, or rasterio absent for a GeoTIFF.
    """
    path = Path(path)
    if not path.is_file():
        raise EnvInputError(f"path must be an existing height-map file, got {str(path)!r}")
    suffix = path.suffix.lower()
    file_cell: float | None = None
    name = path.stem
    if suffix in (".tif", ".tiff"):
        arr, file_cell, file_nodata = _read_geotiff(path)
        if file_nodata is not None and nodata is None:
            nodata = file_nodata
    elif suffix in (".npy", ".npz"):
        try:
            loaded = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise EnvInputError(
                f"path {str(path)!r} is not a height map: expected a numeric .npy/.npz array "
                f"({exc})"
            ) from None
        if isinstance(loaded, np.lib.npyio.NpzFile):
            with loaded:
                names = list(loaded.files)
                arrays = [n for n in names if n not in ("cell_size", "name")]
                if key in names:
                    chosen = key
                elif len(arrays) == 1:
                    chosen = arrays[0]
                else:
                    raise EnvInputError(
                        f"path {str(path)!r} is not a height map: expected an array named {key!r} "
                        f"or a single array, found {names}"
                    )
                try:
                    arr = loaded[chosen]
                    if "cell_size" in names:
                        file_cell = float(loaded["cell_size"])
                except (ValueError, TypeError) as exc:
                    raise EnvInputError(f"path {str(path)!r} is not a height map ({exc})") from None
        else:
            arr = loaded
    else:
        raise EnvInputError(
            f"path must end in .npy, .npz, .tif or .tiff (a height map), got {str(path)!r}"
        )
    cs = cell_size if cell_size is not None else file_cell
    if cs is None:
        raise EnvInputError(f"cell_size must be given (metres per cell) for {str(path)!r}")
    if not isinstance(arr, np.ndarray) or arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise EnvInputError(f"path {str(path)!r} is not a height map: not a numeric array")
    arr = arr.astype(np.float64)
    if nodata is not None:
        arr[arr == nodata] = np.nan
    return Terrain(_check_heights(arr, f"heights in {path.name}"), _check_cell_size(cs), name)


def _read_geotiff(path: Path) -> tuple[np.ndarray, float, float | None]:
    try:
        import rasterio  # optional extra: pip install droid-rl[geotiff]
    except ImportError:
        raise EnvInputError(
            f"GeoTIFF {str(path)!r} needs the optional package rasterio "
            "(pip install 'droid-rl[geotiff]'); or convert it to .npy/.npz"
        ) from None
    try:
        with rasterio.open(path) as src:
            arr = src.read(1, masked=False).astype(np.float64)
            xres, yres = abs(src.transform.a), abs(src.transform.e)
            nd = src.nodata
    except Exception as exc:  # noqa: BLE001 - rasterio raises its own error types
        raise EnvInputError(
            f"path {str(path)!r} is not a readable GeoTIFF height map ({exc})") from None
    if not np.isclose(xres, yres, rtol=1e-6):
        raise EnvInputError(f"GeoTIFF {str(path)!r} must have square cells, got {xres} x {yres} m")
    return arr, float(xres), (None if nd is None else float(nd))
