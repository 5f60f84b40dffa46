"""The synthetic sol dataset: terrains, start/goal pairs, planners, and their demonstrations.

A *sol* is one terrain (regenerated from ``(seed, sol id)``, so terrains need not be kept in
memory), a start and a goal (both waypoints of the 64x64 grid, so the goal is reachable exactly)
and the planner who drives it. The terrain the planner (and every learner) sees is occluded from the
start with the mast-camera viewshed.

Sols per planner are uneven, as in real operations: counts ``2 + Multinomial(n - 2N, p)`` with
``p ~ Dirichlet(0.7)``. The held-out split takes one sol of every planner, then fills up at
random (every planner keeps at least one training sol). Default: 163 sols, 114 train / 49 held-out.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from envs.errors import EnvInputError
from envs.mars.features import N_SAMPLES, FeatureCache
from envs.mars.grid import GRID_N, WaypointGrid, build_grid, grid_xy
from envs.mars.planners import TOP_K, Planner, default_planners, demonstrate
from envs.mars.terrain import Terrain, TerrainParams, generate_terrain
from envs.mars.viewshed import MAST_HEIGHT_M, occlude

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Sol:
    """One sol: ``terrain_seed`` regenerates its terrain; ``start`` / ``goal`` in metres."""

    sol: int
    terrain_seed: int
    start: tuple[float, float]
    goal: tuple[float, float]
    planner: int
    split: str  # "train" | "heldout"


class SolDataset:
    """The sols of one generated dataset, with their terrains on demand.

    Args:
        sols: the sols (ids unique).
        terrain_params: generator parameters shared by all sols.
        seed: the dataset seed.
        n_planners: number of planners (ids ``0..n_planners-1``).
        mast_height: camera height of the occlusion, metres.
    """

    def __init__(self, sols: list[Sol], terrain_params: TerrainParams, seed: int, n_planners: int,
                 mast_height: float = MAST_HEIGHT_M, cache_size: int = 4):
        self.sols = {s.sol: s for s in sols}
        if len(self.sols) != len(sols):
            raise EnvInputError("sols must have unique sol ids")
        self.terrain_params = terrain_params
        self.seed = int(seed)
        self.n_planners = int(n_planners)
        self.mast_height = float(mast_height)
        self._cache: OrderedDict[int, Terrain] = OrderedDict()
        self._cache_size = cache_size

    def __len__(self) -> int:
        return len(self.sols)

    def __iter__(self):
        return iter(self.sols.values())

    @property
    def sol_ids(self) -> np.ndarray:
        """``[n]`` int64 sol ids in ascending order."""
        return np.array(sorted(self.sols), dtype=np.int64)

    def split_ids(self, split: str) -> np.ndarray:
        """Sol ids of ``"train"`` or ``"heldout"``, ascending."""
        if split not in ("train", "heldout"):
            raise EnvInputError(f"split must be 'train' or 'heldout', got {split!r}")
        return np.array(sorted(k for k, s in self.sols.items() if s.split == split), np.int64)

    def sol(self, sol_id: object) -> Sol:
        """The sol with this id; :class:`EnvInputError` if it is not in the dataset."""
        try:
            key = int(sol_id)  # type: ignore[arg-type]
            if key != sol_id:
                raise ValueError
        except (TypeError, ValueError):
            raise EnvInputError(f"sol must be an integer sol id, got {sol_id!r}") from None
        if key not in self.sols:
            ids = self.sol_ids
            raise EnvInputError(
                f"sol {key} is not in the dataset (ids {ids.min()}..{ids.max()}, {len(ids)} sols)"
            )
        return self.sols[key]

    def full_terrain(self, sol_id: object) -> Terrain:
        """The fully known terrain of a sol (regenerated)."""
        s = self.sol(sol_id)
        return generate_terrain(s.terrain_seed, self.terrain_params, name=f"sol-{s.sol}")

    def terrain(self, sol_id: object) -> Terrain:
        """The terrain as seen from the sol's start (occluded), from a small LRU cache."""
        s = self.sol(sol_id)
        t = self._cache.get(s.sol)
        if t is None:
            t = occlude(self.full_terrain(s.sol), s.start, self.mast_height)
            self._cache[s.sol] = t
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(s.sol)
        return t

    def grid(self, sol_id: object) -> WaypointGrid:
        """Waypoint grid of the sol's (occluded) terrain."""
        return build_grid(self.terrain(sol_id))

    # ---- save / load without pickle -------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-friendly description (sols and generator parameters)."""
        return {
            "format_version": FORMAT_VERSION,
            "seed": self.seed,
            "n_planners": self.n_planners,
            "mast_height": self.mast_height,
            "terrain_params": self.terrain_params.to_dict(),
            "sols": [asdict(s) for s in self.sols.values()],
        }

    def save(self, path: str | Path) -> Path:
        """Write the dataset description to a JSON file (terrains are regenerated on load)."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> SolDataset:
        """Read a file written by :meth:`save`."""
        try:
            d = json.loads(Path(path).read_text())
            sols = [Sol(int(s["sol"]), int(s["terrain_seed"]), tuple(s["start"]),
                        tuple(s["goal"]), int(s["planner"]), str(s["split"])) for s in d["sols"]]
            params = TerrainParams.from_dict(d["terrain_params"])
            return cls(sols, params, d["seed"], d["n_planners"], d["mast_height"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise EnvInputError(f"path {str(path)!r} is not a sol dataset JSON ({exc})") from None


def _uneven_counts(rng: np.random.Generator, n_sols: int, n_planners: int) -> np.ndarray:
    p = rng.dirichlet(np.full(n_planners, 0.7))
    return 2 + rng.multinomial(n_sols - 2 * n_planners, p)


def generate_sols(n_sols: int = 163, n_planners: int = 8, seed: int = 0, *,
                  n_heldout: int | None = None, terrain_params: TerrainParams | None = None,
                  min_distance_frac: float = 0.35, max_distance_frac: float = 0.9,
                  mast_height: float = MAST_HEIGHT_M) -> SolDataset:
    """Seeded sols: terrain seeds, start / goal waypoints, uneven planner counts, the split.

    Args:
        n_sols: number of sols (``>= 2 * n_planners``).
        n_planners: number of planners.
        seed: dataset seed; ``(seed, sol id)`` fixes each sol's terrain and start / goal.
        n_heldout: held-out sols, default ``round(n_sols * 49 / 163)`` (49 of 163), at least one per
            planner and leaving at least one training sol per planner.
        terrain_params: generator parameters (default :class:`TerrainParams()`, 256x256 at 0.5 m).
        min_distance_frac, max_distance_frac: start-goal distance as a fraction of the shorter
            terrain side.
    """
    for name, v, lo in (("n_sols", n_sols, 2), ("n_planners", n_planners, 1)):
        if isinstance(v, bool) or int(v) != v or v < lo:
            raise EnvInputError(f"{name} must be an integer >= {lo}, got {v!r}")
    n_sols, n_planners = int(n_sols), int(n_planners)
    if n_sols < 2 * n_planners:
        raise EnvInputError(f"n_sols must be >= 2 * n_planners = {2 * n_planners}, got {n_sols}")
    if n_heldout is None:
        n_heldout = max(n_planners, round(n_sols * 49 / 163))
    if not n_planners <= n_heldout <= n_sols - n_planners:
        raise EnvInputError(f"n_heldout must be in {n_planners}..{n_sols - n_planners} "
                            f"(one held-out and one training sol per planner), got {n_heldout}")
    if not 0 < min_distance_frac <= max_distance_frac:
        raise EnvInputError("min_distance_frac / max_distance_frac must satisfy 0 < min <= max, "
                            f"got {min_distance_frac}, {max_distance_frac}")
    params = terrain_params or TerrainParams()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 10_000_019]))
    counts = _uneven_counts(rng, n_sols, n_planners)
    planner_of = rng.permutation(np.repeat(np.arange(n_planners), counts))
    # Held-out: one per planner, then random sols whose planner keeps >= 1 training sol.
    held = set()
    for k in range(n_planners):
        held.add(int(rng.choice(np.flatnonzero(planner_of == k))))
    left = {k: int(c) - 1 for k, c in enumerate(counts)}  # training sols still unclaimed
    for i in rng.permutation(n_sols):
        if len(held) >= n_heldout:
            break
        k = int(planner_of[i])
        if i not in held and left[k] > 1:
            held.add(int(i))
            left[k] -= 1

    rows, cols = params.shape
    extent = min(rows, cols) * params.cell_size
    probe = Terrain(np.zeros(params.shape), params.cell_size)
    xy = grid_xy(probe, GRID_N)
    sols = []
    for i in range(n_sols):
        ss = np.random.SeedSequence([seed, i])
        terrain_seed = int(ss.generate_state(1)[0])
        prng = np.random.default_rng(np.random.SeedSequence([seed, i, 1]))
        a = int(prng.integers(len(xy)))
        d = np.hypot(*(xy - xy[a]).T)
        ok = np.flatnonzero((d >= min_distance_frac * extent) & (d <= max_distance_frac * extent))
        if len(ok) == 0:
            ok = np.array([int(np.argmax(d))])
        b = int(prng.choice(ok))
        sols.append(Sol(i, terrain_seed, tuple(map(float, xy[a])), tuple(map(float, xy[b])),
                        int(planner_of[i]), "heldout" if i in held else "train"))
    return SolDataset(sols, params, seed, n_planners, mast_height)


def _episode_arrays(demos: list[tuple[Sol, object, int]], n_actions: int, n_features: int) -> dict:
    t = 2 * len(demos)
    out = {
        "observation": np.zeros((t, 9), np.float32),
        "action": np.zeros(t, np.int64),
        "next/observation": np.zeros((t, 9), np.float32),
        "next/action": np.zeros(t, np.int64),
        "next/terminated": np.zeros((t, 1), bool),
        "next/done": np.zeros((t, 1), bool),
        "demonstrator": np.zeros(t, np.int64),
        "episode": np.zeros(t, np.int64),
        "step": np.zeros(t, np.int64),
        "sol": np.zeros(t, np.int64),
        "action_features": np.zeros((t, n_actions, n_features), np.float32),
        "next/action_features": np.zeros((t, n_actions, n_features), np.float32),
    }
    for j, (sol, d, goal_action) in enumerate(demos):
        for k in (0, 1):
            r = 2 * j + k
            out["observation"][r] = d.states[k]
            out["action"][r] = d.actions[k]
            out["next/observation"][r] = d.states[k + 1]
            # After the end waypoint the episode is over; AVRIL's a' there is the goal's waypoint
            # (what a planner "would take" at the end), and it is never bootstrapped from.
            out["next/action"][r] = d.actions[1] if k == 0 else goal_action
            out["next/terminated"][r] = k == 1
            out["next/done"][r] = k == 1
            out["demonstrator"][r] = sol.planner
            out["episode"][r] = sol.sol
            out["step"][r] = k
            out["sol"][r] = sol.sol
            out["action_features"][r] = d.features[k]
            out["next/action_features"][r] = d.features[k + 1]
    return out


def generate_demonstrations(sols: SolDataset | None = None, *, n_sols: int = 163,
                            n_planners: int = 8, seed: int = 0,
                            terrain_params: TerrainParams | None = None,
                            planners: tuple[Planner, ...] | None = None, top_k: int = TOP_K,
                            n_samples: int = N_SAMPLES, progress: bool = False) -> dict:
    """Every sol driven by its planner, in the demonstration schema (docs/schema.md).

    Args:
        sols: a :class:`SolDataset`; default :func:`generate_sols(n_sols, n_planners, seed,
            terrain_params=terrain_params)`.
        planners: the planners (default :func:`default_planners(sols.n_planners)`).
        top_k, n_samples: see :func:`envs.mars.planners.soft_q0` and :mod:`envs.mars.features`.
        progress: print one line per 10 sols.

    Returns:
        ``{"train": arrays, "heldout": arrays, "sols": SolDataset}``; ``arrays`` maps the schema
        keys
        (``"observation"`` [T, 9], ``"action"`` [T], ``"next/observation"``, ``"next/action"``,
        ``"next/terminated"`` [T, 1], ``"next/done"`` [T, 1], ``"demonstrator"``, ``"episode"``
        (= sol id), ``"step"`` (0, 1), ``"sol"``, ``"action_features"`` [T, 4096, F],
        ``"next/action_features"``) to numpy arrays; two transitions per sol, ``T = 2 * sols``.
        Episode ``e`` goes s_0 -(midpoint)-> s_1 -(end)-> s_2 (terminal).
    """
    if sols is None:
        sols = generate_sols(n_sols, n_planners, seed, terrain_params=terrain_params)
    planners = default_planners(sols.n_planners) if planners is None else tuple(planners)
    if len(planners) < sols.n_planners:
        raise EnvInputError(f"planners must hold {sols.n_planners} planners, got {len(planners)}")
    cache = FeatureCache(max_passes=2 * top_k + 8, max_features=top_k + 8, max_terrains=2)
    done: dict[str, list] = {"train": [], "heldout": []}
    for n, sol in enumerate(sorted(sols, key=lambda s: s.sol)):
        terrain = sols.terrain(sol.sol)
        grid = build_grid(terrain)
        rng = np.random.default_rng(np.random.SeedSequence([sols.seed, sol.sol, 2]))
        d = demonstrate(terrain, sol.start, sol.goal, planners[sol.planner], rng, grid=grid,
                        top_k=top_k, n_samples=n_samples, cache=cache)
        done[sol.split].append((sol, d, grid.nearest_action(sol.goal)))
        if progress and (n + 1) % 10 == 0:
            print(f"  demonstrations: {n + 1}/{len(sols)} sols", flush=True)
    from envs.mars.features import F
    from envs.mars.grid import N_ACTIONS

    return {
        "train": _episode_arrays(done["train"], N_ACTIONS, F),
        "heldout": _episode_arrays(done["heldout"], N_ACTIONS, F),
        "sols": sols,
    }


def save_arrays(arrays: dict[str, np.ndarray], path: str | Path) -> Path:
    """Write a demonstration dict to ``.npz`` (no pickle; keys keep their ``"next/..."`` names)."""
    path = Path(path)
    np.savez(path, **{k.replace("/", "__"): v for k, v in arrays.items()})
    return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Read a file written by :func:`save_arrays`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k.replace("__", "/"): z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise EnvInputError(
            f"path {str(path)!r} is not a saved demonstration .npz ({exc})") from None
