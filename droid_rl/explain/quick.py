"""Small Mars models trained on the spot, for ``droid-rl recommend`` without a model file and for
the attribution check. Not a substitute for a recipe-trained model (``recipes/mars.py``): a few
sols and tens to hundreds of steps only show the machinery working.
"""

from __future__ import annotations

import time

import torch

from droid_rl.data import make_demonstrations
from droid_rl.methods import get_method, input_normalisation
from droid_rl.training import TrainingConfig, train_offline
from droid_rl.validation import check_int
from envs.mars import N_ACTIONS, TerrainParams, generate_demonstrations, generate_sols

__all__ = ["QUICK_TERRAIN", "normalisers", "train_mars_model"]

#: Small terrains keep generation fast; features are per-waypoint, so the networks still transfer.
QUICK_TERRAIN = TerrainParams(shape=(64, 64), cell_size=1.0)


def normalisers(arrays: dict) -> dict[str, torch.Tensor]:
    """``obs_loc/obs_scale [9]`` and ``feature_loc/feature_scale [13]`` from demonstration arrays
    (:func:`droid_rl.methods.input_normalisation`)."""
    return input_normalisation(arrays)


def train_mars_model(*, n_sols: int = 16, n_planners: int = 8, seed: int = 0,
                     terrain_params: TerrainParams | None = None, method: str = "droid",
                     iterations: int = 40, batch_size: int = 8, lr: float = 1e-3,
                     progress: bool = False, log=print, n_heldout: int | None | str = "planners",
                     ) -> tuple:
    """Generate a sol dataset, drive it with the synthetic planners and train ``method`` on it.

    ``n_heldout``: held-out sols; ``"planners"`` (default) one per planner, as few as the split
    allows, for a quick model; ``None`` the dataset's default split (49 of 163, as the recipes and
    the protocol), so that the model can be checked again from its dataset options alone.

    Returns:
        ``(loss, data)``: the trained loss (``build_loss``) and ``generate_demonstrations``' dict.
    """
    for name, v, lo in (("n_sols", n_sols, 2), ("iterations", iterations, 0),
                        ("batch_size", batch_size, 1)):
        check_int(name, v, minimum=lo)
    n_planners = max(1, min(int(n_planners), int(n_sols) // 2))
    t = time.perf_counter()
    sols = generate_sols(int(n_sols), n_planners, seed,
                         n_heldout=n_planners if n_heldout == "planners" else n_heldout,
                         terrain_params=terrain_params or QUICK_TERRAIN)
    data = generate_demonstrations(sols=sols)
    train = make_demonstrations(data["train"], n_actions=N_ACTIONS, n_demonstrators=n_planners)
    log(f"quick model: {len(sols)} sols, {n_planners} planners, demonstrations in "
        f"{time.perf_counter() - t:.1f} s")
    torch.manual_seed(seed)
    # sizes and input standardisation from the training data (droid_rl.methods.network_inputs)
    loss = get_method(method).create(train, n_demonstrators=n_planners)
    training = TrainingConfig(iterations=int(iterations), lr=lr, batch_size=int(batch_size),
                              seed=seed)
    t = time.perf_counter()
    train_offline(loss, train, training=training, progress=progress, desc=f"{method} (quick)")
    log(f"quick model: {method}, {iterations} steps of batch {batch_size} in "
        f"{time.perf_counter() - t:.1f} s")
    return loss, data
