"""Benchmark: Mars path-planning features for all 4096 candidates of one state.

Vectorised pass (:func:`envs.mars.action_features`) against the plain per-candidate reference loop
of ``tests/test_mars_features.py``, in the same run, on a default terrain (256x256 cells of 0.5 m,
occluded from the start); then the time to generate the default 163-sol dataset.

Usage: ``python benchmarks/mpp_features.py [--repeats N] [--skip-dataset]``.
The last line printed is one JSON object: ``speedup_vs_loop``, ``ms_per_state`` (cold: both segment
passes computed, nothing cached), ``ms_per_state_goal_cached`` (a new current point on a sol whose
goal pass is cached, the environment's case), ``ms_cache_hit``, ``loop_seconds``,
``max_abs_diff`` and ``dataset_seconds``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from envs.mars import (
    FeatureCache,
    action_features,
    build_grid,
    generate_demonstrations,
    generate_terrain,
    occlude,
)


def _reference():
    path = ROOT / "tests" / "test_mars_features.py"
    spec = importlib.util.spec_from_file_location("mars_ref", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.reference_features


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--skip-dataset", action="store_true")
    args = ap.parse_args()

    full = generate_terrain(7)
    g0 = build_grid(full)
    start = g0.xy[g0.nearest_action((20.0, 25.0))]
    goal = g0.xy[g0.nearest_action((105.0, 100.0))]
    terrain = occlude(full, start)
    grid = build_grid(terrain)
    print(f"terrain {terrain.shape} cells of {terrain.cell_size} m, "
          f"{100 * terrain.unknown_fraction:.1f}% unknown after occlusion")

    cache = FeatureCache()
    cache.fields(terrain)  # per-terrain gradients: once per sol, like the loop's np.gradient
    action_features(terrain, start, goal, grid=grid, cache=cache)  # warm-up
    cold = []
    for _ in range(args.repeats):
        cache._passes.clear()
        cache._features.clear()
        t = time.perf_counter()
        vec = action_features(terrain, start, goal, grid=grid, cache=cache)
        cold.append(time.perf_counter() - t)
    rng = np.random.default_rng(0)
    warm = []
    for a in rng.choice(4096, args.repeats, replace=False):
        t = time.perf_counter()
        action_features(terrain, grid.xy[a], goal, grid=grid, cache=cache)
        warm.append(time.perf_counter() - t)
    hit = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        action_features(terrain, start, goal, grid=grid, cache=cache)
        hit.append(time.perf_counter() - t)

    reference_features = _reference()
    t = time.perf_counter()
    loop = reference_features(terrain, grid, start, goal)
    loop_s = time.perf_counter() - t
    diff = float(np.abs(vec - loop).max())
    ms = 1000 * float(np.median(cold))
    print(f"vectorised (cold, 2 passes): median {ms:.2f} ms, min {1000 * min(cold):.2f} ms")
    print(f"vectorised (goal pass cached): median {1000 * np.median(warm):.2f} ms")
    print(f"cache hit: median {1000 * np.median(hit):.3f} ms")
    print(f"reference loop: {loop_s:.2f} s; max |vectorised - loop| = {diff:.2e}")
    speedup = loop_s / (ms / 1000)
    print(f"speedup vs loop: {speedup:.0f}x")

    dataset_s = None
    if not args.skip_dataset:
        t = time.perf_counter()
        data = generate_demonstrations()
        dataset_s = time.perf_counter() - t
        print(f"default dataset (163 sols, {len(data['train']['action'])} train / "
              f"{len(data['heldout']['action'])} held-out transitions): {dataset_s:.1f} s")

    print(json.dumps({
        "speedup_vs_loop": round(speedup, 1),
        "ms_per_state": round(ms, 3),
        "ms_per_state_goal_cached": round(1000 * float(np.median(warm)), 3),
        "ms_cache_hit": round(1000 * float(np.median(hit)), 4),
        "loop_seconds": round(loop_s, 3),
        "max_abs_diff": diff,
        "dataset_seconds": None if dataset_s is None else round(dataset_s, 2),
    }))


if __name__ == "__main__":
    main()
