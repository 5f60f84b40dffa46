"""The bad-input sweep of ``docs/bad_inputs.md``: one test per row.

Every row feeds one bad input to a public entry point and asserts that the error is one of the
project's own ``ValueError`` subclasses (:mod:`droid_rl.errors` or :class:`envs.errors.EnvInputError`)
and that its message names the offending field. Recipe flags that argparse itself rejects (a wrong
type or choice) end in argparse's usage error (``SystemExit(2)`` naming the flag), which is what a
command line should do.

Rows where an entry point still crashes with a raw error from inside numpy / torch / Python (in files
this sweep does not own) are marked ``xfail(strict=True, raises=<the raw type>)`` with the crash
site as the reason: they fail for exactly that reason today, and the day they are fixed the strict
xfail turns into a failure that asks for the mark to be removed.

At the end, tests that nothing already written to disk is damaged by a refused call.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import io
import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from conftest import raw_demos
from droid_rl.checkpoint import load_checkpoint, save_checkpoint
from droid_rl.data import (
    load_demonstrations,
    make_demonstrations,
    make_replay_buffer,
    save_demonstrations,
    scale_rewards,
)
from droid_rl.downstream import train_cql
from droid_rl.errors import DroidInputError, RemovedArgumentError
from droid_rl.methods import ANCHORS, MethodConfig, build_loss, load_method, save_method
from droid_rl.model_file import load_model, save_model
from droid_rl.modules.distributional import make_cql_actor
from droid_rl.objectives import AVRILLoss, DROIDLoss
from droid_rl.objectives.cql import DistributionalCQLLoss
from droid_rl.training import TrainingConfig, train_offline
from envs.cartpole import HeteroCartPoleEnv
from envs.errors import EnvInputError
from envs.mars import (
    MarsPathPlanningEnv,
    Terrain,
    TerrainParams,
    action_features,
    generate_terrain,
    load_terrain,
)
from envs.mars.features import pair_features

ROOT = Path(__file__).resolve().parents[1]
OURS = (DroidInputError, EnvInputError)
# pytest.raises' own failure ("DID NOT RAISE"): what a silently accepted bad input looks like
DID_NOT_RAISE = pytest.fail.Exception


# --------------------------------------------------------------------------------------------------
# helpers building the bad inputs
# --------------------------------------------------------------------------------------------------


def _raw(**changes):
    """Valid CartPole-shaped raw demonstrations with some fields replaced (``None`` removes one)."""
    raw = raw_demos((2, 2), steps=4, obs_dim=4, n_actions=2, seed=0)
    for k, v in changes.items():
        k = k.replace("__", "/")
        if v is None:
            raw.pop(k)
        else:
            raw[k] = v(raw) if callable(v) else v
    return raw


def _demos(rewards: bool = False):
    raw = _raw()
    if rewards:
        raw["next/reward"] = np.ones(len(raw["action"]), np.float32)
    return make_demonstrations(raw, n_actions=2)


def _written(path: Path, write: Callable[[Path], object]) -> Path:
    """``path`` after ``write(path)``: the file (or folder) one row damages or makes."""
    write(path)
    return path


def _truncate_first_memmap(folder: Path) -> None:
    """Cut 4 bytes off the first data file of a saved demonstration folder."""
    f = min((folder / "data").rglob("*.memmap"))
    f.write_bytes(f.read_bytes()[:-4])


def _loss(method="droid", **kw):
    args = {"n_demonstrators": 2, "obs_dim": 4, "n_actions": 2, "hidden": (4,)}
    args.update(kw)
    return build_loss(method, **args)


def _empty_raw():
    """Every field with zero transitions."""
    return {k: v[:0] for k, v in _raw().items()}


def _saved_demos(tmp: Path) -> Path:
    return save_demonstrations(_demos(), tmp / "demos", n_actions=2)


def _edit_meta(tmp: Path, edit: Callable[[dict], object]) -> Path:
    path = _saved_demos(tmp)
    meta_file = path / "droid_rl.json"
    meta = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps(edit(meta)))
    return path


def _npy(tmp: Path, name: str, array: np.ndarray, **savez) -> Path:
    path = tmp / name
    if name.endswith(".npz"):
        np.savez(path, **savez)
    else:
        np.save(path, array, allow_pickle=True)
    return path


def _terrain() -> Terrain:
    return generate_terrain(0, TerrainParams(shape=(32, 32), cell_size=1.0))


def _mars_env_reset(options):
    env = MarsPathPlanningEnv(terrain_params=TerrainParams(shape=(32, 32), cell_size=1.0))
    return env.reset(seed=0, options=options)


def _mars_step(action):
    env = MarsPathPlanningEnv(terrain_params=TerrainParams(shape=(32, 32), cell_size=1.0))
    env.reset(seed=0, options={"terrain": _terrain()})
    return env.step(action)


def _cartpole_step(action):
    env = HeteroCartPoleEnv()
    env.reset(seed=0)
    return env.step(action)


def _train(**kw):
    demos = _demos()
    # the training settings go into their config (validated there), the rest to train_offline
    settings = {"iterations": kw.pop("iterations", 1), "batch_size": 4, "seed": 0}
    if "lr" in kw:
        settings["lr"] = kw.pop("lr")
    args = {"progress": False, **kw}
    buffer = args.pop("replay_buffer", make_replay_buffer(demos, batch_size=4, seed=0))
    return train_offline(args.pop("loss_module", _loss()), buffer,
                         training=TrainingConfig(**settings), **args)


def _model_file(tmp: Path, content: bytes | None = None) -> Path:
    path = tmp / "model.pt"
    if content is None:
        save_method(path, _loss())
    else:
        path.write_bytes(content)
    return path


def _pickled_object_file(tmp: Path) -> Path:
    buf = io.BytesIO()
    torch.save({"format": "droid-rl-model/1", "config": {}, "state_dict": {}, "obj": MethodConfig("x")}, buf)
    return _model_file(tmp, buf.getvalue())


def _mismatched_method_file(tmp: Path) -> Path:
    """A model file whose config says droid (hidden 4) but whose weights are of hidden 6."""
    path = tmp / "model.pt"
    save_model(path, _loss(hidden=(6,)), _loss().build_config)
    return path


def _checkpoint(tmp: Path, damage: Callable[[bytes], bytes]) -> Path:
    path = tmp / "ckpt-000000001.pt"
    save_checkpoint(path, {"iteration": 1, "w": torch.arange(100.0)})
    path.write_bytes(damage(path.read_bytes()))
    return path


def _resume_other_config(tmp: Path):
    _train(iterations=2, checkpoint_dir=tmp / "ck", checkpoint_interval=1, config={"seed": 0})
    return _train(iterations=4, checkpoint_dir=tmp / "ck", checkpoint_interval=1, config={"seed": 1})


def _resume_false_over_checkpoints(tmp: Path):
    _train(iterations=2, checkpoint_dir=tmp / "ck", checkpoint_interval=1)
    return _train(iterations=2, checkpoint_dir=tmp / "ck", checkpoint_interval=1, resume=False)


def _cartpole_recipe():
    spec = importlib.util.spec_from_file_location("cartpole_recipe", ROOT / "recipes" / "cartpole.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _benchmark_flags(argv: list[str]):
    from droid_rl.protocol import parse_args

    return parse_args(argv)


def _cache_is_a_file(tmp: Path):
    (tmp / "cache").write_text("not a folder")
    return _benchmark_flags(["--cache", str(tmp / "cache")])


# --------------------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One row of docs/bad_inputs.md.

    Attributes:
        id: the row's id in the doc.
        call: makes the bad call (gets a scratch folder).
        field: regex that the error message must contain (the field it names).
        error: the expected error type(s).
        raw: for a row that still crashes raw: ``(raw exception type, "file:line what")``.
    """

    id: str
    call: Callable[[Path], object]
    field: str
    error: type | tuple[type, ...] = OURS
    raw: tuple[type, str] | None = None


def _ragged(raw):
    return np.array([[1.0, 2.0, 3.0, 4.0], [1.0]] * 8, dtype=object).tolist()


CASES: list[Case] = [
    # --- demonstration data: make_demonstrations -------------------------------------------------
    Case("demo-missing-key", lambda t: make_demonstrations(_raw(next__done=None), n_actions=2), r"next/done"),
    Case("demo-nan-observation", lambda t: make_demonstrations(
        _raw(observation=lambda r: np.where(np.eye(16, 4, dtype=bool), np.nan, r["observation"]).astype(np.float32)),
        n_actions=2), r"observation"),
    Case("demo-inf-reward", lambda t: make_demonstrations(
        _raw(next__reward=np.full(16, np.inf, np.float32)), n_actions=2), r"next/reward"),
    Case("demo-action-out-of-range", lambda t: make_demonstrations(_raw(action=np.full(16, 2)), n_actions=2), r"action"),
    Case("demo-float-action", lambda t: make_demonstrations(_raw(action=np.zeros(16)), n_actions=2), r"action"),
    Case("demo-string-observation", lambda t: make_demonstrations(
        _raw(observation=np.full((16, 4), "a")), n_actions=2), r"observation"),
    Case("demo-ragged-observation", lambda t: make_demonstrations(_raw(observation=_ragged), n_actions=2),
         r"observation"),
    Case("demo-observation-rank", lambda t: make_demonstrations(_raw(observation=np.zeros(16, np.float32)), n_actions=2),
         r"observation"),
    Case("demo-next-observation-shape", lambda t: make_demonstrations(
        _raw(next__observation=np.zeros((16, 3), np.float32)), n_actions=2), r"next/observation"),
    Case("demo-demonstrator-gap", lambda t: make_demonstrations(
        _raw(demonstrator=lambda r: r["demonstrator"] * 2), n_actions=2), r"demonstrator"),
    Case("demo-negative-demonstrator", lambda t: make_demonstrations(
        _raw(demonstrator=lambda r: r["demonstrator"] - 1), n_actions=2), r"demonstrator"),
    Case("demo-steps-not-consecutive", lambda t: make_demonstrations(
        _raw(step=lambda r: r["step"] * 2), n_actions=2), r"step"),
    Case("demo-episode-mixes-demonstrators", lambda t: make_demonstrations(
        _raw(demonstrator=np.array([0, 1] * 8)), n_actions=2), r"demonstrator"),
    Case("demo-terminated-not-done", lambda t: make_demonstrations(
        _raw(next__done=np.zeros(16, bool)), n_actions=2), r"next/done"),
    Case("demo-features-without-next", lambda t: make_demonstrations(
        _raw(action_features=np.zeros((16, 2, 3), np.float32)), n_actions=2), r"next/action_features"),
    Case("demo-empty", lambda t: make_demonstrations(_empty_raw(), n_actions=2), r"empty|observation"),
    Case("demo-not-a-mapping", lambda t: make_demonstrations([1, 2, 3], n_actions=2), r"demonstrations"),
    Case("demo-n-actions-zero", lambda t: make_demonstrations(_raw(), n_actions=0), r"n_actions"),
    # --- demonstration folders: save/load_demonstrations -----------------------------------------
    Case("save-demos-existing-folder", lambda t: save_demonstrations(_demos(), _saved_demos(t), n_actions=2), r"path"),
    Case("load-demos-not-a-folder", lambda t: load_demonstrations(t / "nothing"), r"path"),
    Case("load-demos-bad-json", lambda t: load_demonstrations(
        _written(_saved_demos(t), lambda p: (p / "droid_rl.json").write_text("{not json"))), r"path"),
    Case("load-demos-wrong-format", lambda t: load_demonstrations(_edit_meta(t, lambda m: {**m, "format": "x"})), r"path"),
    Case("load-demos-meta-not-a-dict", lambda t: load_demonstrations(_edit_meta(t, lambda m: [m])), r"path"),
    Case("load-demos-meta-without-n-actions", lambda t: load_demonstrations(
        _edit_meta(t, lambda m: {k: v for k, v in m.items() if k != "n_actions"})), r"n_actions"),
    Case("load-demos-truncated-data", lambda t: load_demonstrations(
        _written(_saved_demos(t), _truncate_first_memmap)), r"path"),
    # --- terrain files: load_terrain / generator ------------------------------------------------
    Case("terrain-missing-file", lambda t: load_terrain(t / "none.npy", 1.0), r"path"),
    Case("terrain-wrong-suffix", lambda t: load_terrain(_written(t / "h.txt", lambda p: p.write_text("1 2")), 1.0),
         r"path"),
    Case("terrain-npy-without-cell-size", lambda t: load_terrain(_npy(t, "h.npy", np.zeros((16, 16)))), r"cell_size"),
    Case("terrain-negative-cell-size", lambda t: load_terrain(_npy(t, "h.npy", np.zeros((16, 16))), -1.0), r"cell_size"),
    Case("terrain-npz-two-arrays", lambda t: load_terrain(
        _npy(t, "h.npz", None, a=np.zeros((16, 16)), b=np.zeros((16, 16))), 1.0), r"heights|path"),
    Case("terrain-corrupt-npy", lambda t: load_terrain(
        _written(t / "h.npy", lambda p: p.write_bytes(b"\x93NUMPY garbage")), 1.0), r"path"),
    Case("terrain-pickled-object-npy", lambda t: load_terrain(
        _npy(t, "h.npy", np.array([{"a": 1}], dtype=object)), 1.0), r"path"),
    Case("terrain-1d-array", lambda t: load_terrain(_npy(t, "h.npy", np.zeros(64)), 1.0), r"heights"),
    Case("terrain-all-nan", lambda t: load_terrain(_npy(t, "h.npy", np.full((16, 16), np.nan)), 1.0), r"heights"),
    Case("terrain-inf-height", lambda t: load_terrain(_npy(t, "h.npy", np.where(np.eye(16) > 0, np.inf, 0.0)), 1.0),
         r"heights"),
    Case("terrain-too-small", lambda t: load_terrain(_npy(t, "h.npy", np.zeros((4, 4))), 1.0), r"heights"),
    Case("terrain-geotiff-unreadable", lambda t: load_terrain(_written(t / "h.tif", lambda p: p.write_bytes(b"garbage"))),
         r"GeoTIFF"),
    Case("terrain-params-shape", lambda t: TerrainParams(shape=(4, 4)), r"shape"),
    Case("terrain-generator-string-seed", lambda t: generate_terrain("abc", TerrainParams(shape=(16, 16))), r"seed"),
    # --- Mars features ---------------------------------------------------------------------------
    Case("features-current-outside", lambda t: action_features(_terrain(), (100.0, 1.0), (5.0, 5.0)), r"current"),
    Case("features-goal-nan", lambda t: action_features(_terrain(), (1.0, 1.0), (np.nan, 5.0)), r"goal"),
    Case("features-n-samples-one", lambda t: action_features(_terrain(), (1.0, 1.0), (5.0, 5.0), n_samples=1),
         r"n_samples"),
    Case("features-n-samples-string", lambda t: action_features(_terrain(), (1.0, 1.0), (5.0, 5.0), n_samples="x"),
         r"n_samples"),
    Case("features-negative-ref-distance", lambda t: action_features(_terrain(), (1.0, 1.0), (5.0, 5.0),
                                                                      ref_distance=-1.0), r"ref_distance"),
    Case("pair-features-current-nan", lambda t: pair_features(_terrain(), np.array([[np.nan, 1.0]]),
                                                              np.array([[1.0, 1.0]]), (5.0, 5.0)), r"current"),
    Case("pair-features-current-outside", lambda t: pair_features(_terrain(), np.array([[-50.0, 1.0]]),
                                                                  np.array([[1.0, 1.0]]), (5.0, 5.0)), r"current"),
    # --- env options: HeteroCartPole -------------------------------------------------------------
    Case("cartpole-unknown-option", lambda t: HeteroCartPoleEnv().reset(options={"foo": 1}), r"options"),
    Case("cartpole-initial-state-length", lambda t: HeteroCartPoleEnv().reset(options={"initial_state": [0, 0, 0]}),
         r"initial_state"),
    Case("cartpole-initial-state-nan", lambda t: HeteroCartPoleEnv().reset(
        options={"initial_state": [0, 0, np.nan, 0]}), r"initial_state"),
    Case("cartpole-initial-state-outside", lambda t: HeteroCartPoleEnv().reset(
        options={"initial_state": [0, 0, 1.0, 0]}), r"initial_state"),
    Case("cartpole-negative-demonstrator", lambda t: HeteroCartPoleEnv(demonstrator=-1), r"demonstrator"),
    Case("cartpole-max-episode-steps-zero", lambda t: HeteroCartPoleEnv(max_episode_steps=0), r"max_episode_steps"),
    Case("cartpole-action-out-of-range", lambda t: _cartpole_step(2), r"action"),
    Case("cartpole-low-above-high", lambda t: HeteroCartPoleEnv().reset(options={"low": 1.0, "high": -1.0}), r"low"),
    # --- env options: Mars -----------------------------------------------------------------------
    Case("mars-unknown-option", lambda t: _mars_env_reset({"foo": 1}), r"options"),
    Case("mars-sol-without-dataset", lambda t: _mars_env_reset({"sol": 0}), r"sol"),
    Case("mars-terrain-not-a-terrain", lambda t: _mars_env_reset({"terrain": np.zeros((16, 16))}), r"terrain"),
    Case("mars-start-outside", lambda t: _mars_env_reset({"terrain": _terrain(), "start": (100.0, 1.0),
                                                          "goal": (5.0, 5.0)}), r"start"),
    Case("mars-start-equals-goal", lambda t: _mars_env_reset({"terrain": _terrain(), "start": (5.0, 5.0),
                                                              "goal": (5.0, 5.0)}), r"start"),
    Case("mars-planner-out-of-range", lambda t: _mars_env_reset({"terrain": _terrain(), "planner": 99}), r"planner"),
    Case("mars-action-out-of-range", lambda t: _mars_step(4096), r"action"),
    Case("mars-render-mode", lambda t: MarsPathPlanningEnv(render_mode="human"), r"render_mode"),
    Case("mars-min-start-goal-frac-string", lambda t: MarsPathPlanningEnv(min_start_goal_frac="abc"),
         r"min_start_goal_frac"),
    # --- configs: build_loss / methods -----------------------------------------------------------
    Case("method-unknown-name", lambda t: _loss(method="dorid"), r"method"),
    Case("method-unhashable-name", lambda t: _loss(method=["droid"]), r"method"),
    Case("build-n-demonstrators-zero", lambda t: _loss(n_demonstrators=0), r"n_demonstrators"),
    Case("build-obs-dim-zero", lambda t: _loss(obs_dim=0), r"obs_dim"),
    Case("build-negative-hidden", lambda t: _loss(hidden=(-3,)), r"hidden"),
    Case("build-gamma-above-one", lambda t: _loss(gamma=1.5), r"gamma"),
    Case("build-obs-loc-wrong-size", lambda t: _loss(obs_loc=torch.zeros(3)), r"obs_loc"),
    Case("build-obs-scale-zero", lambda t: _loss(obs_scale=torch.zeros(4)), r"obs_scale"),
    Case("method-pooled-with-distillation", lambda t: MethodConfig("x", per_demonstrator=False,
                                                                   reward_distillation=True), r"distillation"),
    Case("method-negative-alpha", lambda t: _loss(method=MethodConfig("x", alpha=-1.0)), r"alpha"),
    Case("loss-demonstrator-beyond-n", lambda t: _loss()(make_demonstrations(
        raw_demos((1, 1, 1), steps=4, obs_dim=4, n_actions=2), n_actions=2)), r"demonstrator"),
    Case("loss-observation-width", lambda t: _loss()(make_demonstrations(
        raw_demos((2, 2), steps=4, obs_dim=3, n_actions=2), n_actions=2)), r"observation"),
    # --- the anchors (BCLoss, IQLearnLoss): the loss rows above again, and their own -------------
    *[Case(f"{m.replace('_', '-')}-loss-demonstrator-beyond-n", lambda t, m=m: _loss(m)(
        make_demonstrations(raw_demos((1, 1, 1), steps=4, obs_dim=4, n_actions=2), n_actions=2)),
        r"demonstrator") for m in ("bc", "iq_learn")],  # a pooled model takes any id, as AVRIL Batch
    *[Case(f"{m.replace('_', '-')}-loss-observation-width", lambda t, m=m: _loss(m)(
        make_demonstrations(raw_demos((2, 2), steps=4, obs_dim=3, n_actions=2), n_actions=2)),
        r"observation") for m in ANCHORS],
    Case("method-unknown-objective", lambda t: MethodConfig("x", objective="gail"), r"objective"),
    Case("bc-with-reward-distillation", lambda t: MethodConfig("x", objective="bc", reward_distillation=True),
         r"reward_distillation"),
    Case("bc-build-gamma", lambda t: _loss("bc", gamma=0.9), r"gamma"),
    Case("iq-learn-build-gamma-above-one", lambda t: _loss("iq_learn", gamma=1.5), r"gamma"),
    Case("iq-learn-next-action-expected", lambda t: MethodConfig("x", objective="iq_learn", next_action="expected"),
         r"next_action"),
    Case("iq-learn-negative-chi2-weight", lambda t: MethodConfig("x", objective="iq_learn", chi2_weight=-1.0),
         r"chi2_weight"),
    Case("iq-learn-loss-without-next", lambda t: _loss("iq_learn")(_demos().exclude("next")), r"next"),
    Case("iq-learn-loss-without-terminated", lambda t: _loss("iq_learn")(_demos().exclude(("next", "terminated"))),
         r"next/terminated"),
    # --- configs: train_offline ------------------------------------------------------------------
    Case("train-negative-iterations", lambda t: _train(iterations=-1), r"iterations"),
    Case("train-negative-lr", lambda t: _train(lr=-1.0), r"lr"),
    Case("train-log-interval-zero", lambda t: _train(log_interval=0), r"log_interval"),
    Case("train-no-replay-buffer", lambda t: _train(replay_buffer=None), r"replay_buffer"),
    Case("train-optimizer-not-an-optimizer", lambda t: _train(optimizer="adam"), r"optimizer"),
    Case("train-checkpoint-interval-zero", lambda t: _train(checkpoint_dir=t / "ck", checkpoint_interval=0),
         r"checkpoint_interval"),
    Case("train-config-not-plain", lambda t: _train(checkpoint_dir=t / "ck", config={"out": Path("x")}), r"config"),
    # keywords an earlier train_offline took: the error names the keyword and its replacement
    Case("train-removed-iterations", lambda t: train_offline(_loss(), _demos(), iterations=100),
         r"iterations= was removed in favour of training=TrainingConfig\(iterations=\.\.\.\)",
         RemovedArgumentError),
    Case("train-removed-lr", lambda t: train_offline(_loss(), _demos(), lr=1e-3),
         r"lr= was removed in favour of training=TrainingConfig\(lr=\.\.\.\)", RemovedArgumentError),
    Case("loss-removed-fast", lambda t: AVRILLoss(None, None, fast=True),
         r"AVRILLoss: fast= was removed in favour of leaving it out", RemovedArgumentError),
    Case("droid-loss-removed-fast", lambda t: DROIDLoss(None, None, fast=False),
         r"DROIDLoss: fast= was removed in favour of leaving it out", RemovedArgumentError),
    Case("cql-loss-removed-fast", lambda t: DistributionalCQLLoss(None, fast=True),
         r"DistributionalCQLLoss: fast= was removed in favour of leaving it out", RemovedArgumentError),
    # --- configs: make_replay_buffer -------------------------------------------------------------
    Case("buffer-unknown-sampling", lambda t: make_replay_buffer(_demos(), sampling="x"), r"sampling"),
    Case("buffer-batch-size-zero", lambda t: make_replay_buffer(_demos(), batch_size=0), r"batch_size"),
    Case("buffer-string-seed", lambda t: make_replay_buffer(_demos(), seed="abc"), r"seed"),
    Case("buffer-unvalidated-dict", lambda t: make_replay_buffer(_raw(), batch_size=4), r"demos"),
    # --- configs: CQL ----------------------------------------------------------------------------
    Case("cql-actor-zero-atoms", lambda t: make_cql_actor(4, 2, n_atoms=0), r"n_atoms"),
    Case("cql-actor-empty-support", lambda t: make_cql_actor(4, 2, v_min=1.0, v_max=1.0), r"v_min"),
    Case("cql-actor-no-hidden-layers", lambda t: make_cql_actor(4, 2, hidden=[]), r"hidden"),
    Case("cql-gamma-above-one", lambda t: DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=5), gamma=2.0), r"gamma"),
    Case("cql-negative-weight", lambda t: DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=5), cql_weight=-1.0),
         r"cql_weight"),
    Case("cql-unknown-loss-function", lambda t: DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=5),
                                                                      loss_function="huber"), r"loss_function"),
    Case("cql-value-network-not-an-actor", lambda t: DistributionalCQLLoss(nn.Linear(2, 2)), r"value_network"),
    Case("cql-forward-without-reward", lambda t: DistributionalCQLLoss(make_cql_actor(4, 2, n_atoms=5))(_demos()),
         r"reward"),
    Case("train-cql-without-reward", lambda t: train_cql(_demos(), n_actions=2, iterations=1), r"next/reward"),
    Case("train-cql-tau-above-one", lambda t: train_cql(_demos(rewards=True), n_actions=2, iterations=1, tau=2.0),
         r"tau"),
    # --- recipe flags: recipes/cartpole.py parse_args (ConfigError rows) --------------------------
    Case("recipe-unknown-method", lambda t: _cartpole_recipe().parse_args(["--methods", "foo"]), r"method"),
    Case("recipe-iterations-zero", lambda t: _cartpole_recipe().parse_args(["--iterations", "0"]), r"--iterations"),
    Case("recipe-batch-size-zero", lambda t: _cartpole_recipe().parse_args(["--batch-size", "0"]), r"--batch-size"),
    Case("recipe-max-steps-one", lambda t: _cartpole_recipe().parse_args(["--max-steps", "1"]), r"--max-steps"),
    Case("recipe-cql-iterations-zero", lambda t: _cartpole_recipe().parse_args(["--cql-iterations", "0"]),
         r"--cql-iterations"),
    # --- benchmark flags: droid_rl.protocol.parse_args (ConfigError rows) -- ------------------------
    Case("bench-cache-is-a-file", _cache_is_a_file, r"--cache"),
    Case("bench-lr-zero", lambda t: _benchmark_flags(["--lr", "0"]), r"--lr"),
    Case("bench-cql-lr-inf", lambda t: _benchmark_flags(["--cql-lr", "inf"]), r"--cql-lr"),
    Case("bench-mars-sols-too-few", lambda t: _benchmark_flags(["--mars-sols", "3"]), r"--mars-sols"),
    Case("bench-cql-iterations-zero", lambda t: _benchmark_flags(["--mars-cql-iterations", "0"]),
         r"--mars-cql-iterations"),
    Case("bench-duplicate-seeds", lambda t: _benchmark_flags(["--seeds", "1", "1"]), r"--seeds"),
    Case("bench-cartpole-train-too-few", lambda t: _benchmark_flags(["--cartpole-train", "4"]), r"--cartpole-train"),
    Case("bench-bad-ray-address", lambda t: _benchmark_flags(["--backend", "ray", "--address", "not an address"]),
         r"--address"),
    Case("bench-permutations-zero", lambda t: _benchmark_flags(["--permutations", "0"]), r"--permutations"),
    Case("bench-cql-weight-negative", lambda t: _benchmark_flags(["--cql-weight=-0.1"]), r"--cql-weight"),
    Case("scale-rewards-without-reward", lambda t: scale_rewards(_demos()), r"reward"),
    # --- checkpoints and model files -------------------------------------------------------------
    Case("model-missing-file", lambda t: load_model(t / "none.pt"), r"path"),
    Case("model-garbage-bytes", lambda t: load_model(_model_file(t, b"not a model")), r"path"),
    Case("model-truncated", lambda t: load_model(
        _written(_model_file(t), lambda p: p.write_bytes(p.read_bytes()[:200]))), r"path"),
    Case("model-pickled-object", lambda t: load_model(_pickled_object_file(t)), r"path"),
    Case("method-file-weights-do-not-match", lambda t: load_method(_mismatched_method_file(t)), r"path"),
    Case("save-model-config-with-function", lambda t: save_model(t / "m.pt", _loss(), {"f": print}), r"config"),
    Case("save-model-onto-a-folder", lambda t: save_model(t, _loss(), {}), r"path"),
    Case("checkpoint-truncated", lambda t: load_checkpoint(_checkpoint(t, lambda b: b[:-10])), r"path"),
    Case("checkpoint-bit-flip", lambda t: load_checkpoint(_checkpoint(t, lambda b: b[:-5] + bytes([b[-5] ^ 4]) + b[-4:])),
         r"path"),
    Case("checkpoint-not-a-checkpoint", lambda t: load_checkpoint(_model_file(t)), r"path"),
    Case("resume-with-another-config", _resume_other_config, r"config"),
    Case("resume-false-over-checkpoints", _resume_false_over_checkpoints, r"checkpoint_dir"),
]

# --- bringing your own data: Minari and TorchRL in and out, policies and rewards as TorchRL modules
# (docs/own_data.md). Minari rows skip where Minari is not installed; datasets are made in <tmp>.


def _in_minari(tmp: Path, make: Callable[[], object]):
    """Run ``make`` with ``MINARI_DATASETS_PATH`` in the scratch folder, then restore it."""
    import os

    pytest.importorskip("minari")
    pytest.importorskip("h5py")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp / "minari")
    try:
        return make()
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _minari_ds(dataset_id: str, episodes=None, *, obs=None, actions=None, metadata=None):
    from gymnasium import spaces
    from minari_data import make_dataset, random_episodes

    return make_dataset(dataset_id, random_episodes(3) if episodes is None else episodes,
                        observation_space=obs or spaces.Box(-np.inf, np.inf, (4,), np.float32),
                        action_space=actions or spaces.Discrete(2), metadata=metadata)


def _minari_case(make: Callable[[], object]) -> Callable[[Path], object]:
    return lambda t: _in_minari(t, make)


def _from_minari(*datasets, **kw):
    from droid_rl.data import from_minari

    return from_minari(list(datasets), **kw)


def _continuous_minari():
    from gymnasium import spaces
    from minari_data import episode

    eps = [episode(np.zeros((3, 4), np.float32), np.zeros((2, 1), np.float32))]
    return _from_minari(_minari_ds("cont-v0", eps, actions=spaces.Box(-1, 1, (1,), np.float32)))


def _named_minari(names, **kw):
    return _from_minari(_minari_ds("named-v0", metadata=[{"operator": n} for n in names]),
                        demonstrator_field="operator", **kw)


def _mismatched_obs_minari():
    from gymnasium import spaces

    a = _minari_ds("a-v0")
    b = _minari_ds("b-v0", obs=spaces.Box(-np.inf, np.inf, (5,), np.float32),
                   episodes=[e | {"obs": np.zeros((len(e["actions"]) + 1, 5), np.float32)}
                             for e in __import__("minari_data").random_episodes(2)])
    return _from_minari(a, b)


def _mismatched_actions_minari():
    from gymnasium import spaces

    return _from_minari(_minari_ds("a-v0"), _minari_ds("b-v0", actions=spaces.Discrete(3)))


def _image_minari():
    from gymnasium import spaces
    from minari_data import episode

    eps = [episode(np.zeros((3, 2, 2), np.float32), [0, 1])]
    return _from_minari(_minari_ds("img-v0", eps, obs=spaces.Box(0, 1, (2, 2), np.float32)))


def _empty_episode_minari():
    """A dataset whose second episode has no step. Minari's HDF5 writer cannot write one, but a
    file from elsewhere can hold one: written here with h5py."""
    import h5py

    ds = _minari_ds("empty-v0", __import__("minari_data").random_episodes(1))
    with h5py.File(ds.storage.data_path / "main_data.hdf5", "a") as f:
        g = f.create_group("episode_1")
        g.attrs.update({"id": 1, "total_steps": 0})
        g.create_dataset("observations", data=np.zeros((1, 4), np.float32))
        g.create_dataset("actions", data=np.zeros(0, np.int64))
        for key in ("rewards", "terminations", "truncations"):
            g.create_dataset(key, data=np.zeros(0, bool if key != "rewards" else np.float64))
    ds.storage.update_metadata({"total_episodes": 2})
    return _from_minari("empty-v0")


def _early_end_minari():
    from minari_data import random_episodes

    eps = random_episodes(1, steps=(4, 4))
    eps[0]["terminations"] = [False, True, False, True]
    return _from_minari(_minari_ds("early-v0", eps))


def _one_step_drop_minari():
    from minari_data import episode

    return _from_minari(_minari_ds("one-v0", [episode(np.zeros((2, 4), np.float32), [1])]), last_action="drop")


def _episode_demos():
    """Demonstrations whose steps follow each other (``_demos`` draws next fields independently)."""
    from envs.cartpole import generate_demonstrations

    data = generate_demonstrations(n_train=2, n_heldout=2, n_demonstrators=2, max_steps=5)
    return make_demonstrations(data["train"], n_actions=2)


def _to_minari(demos=None, dataset_id="out-v0", **kw):
    from droid_rl.data import to_minari

    return to_minari(_episode_demos() if demos is None else demos, dataset_id, n_actions=2, **kw)


def _td_rollout(**changes):
    """A 6-step TorchRL-layout tensordict of one episode, with some entries replaced (None removes)."""
    from tensordict import TensorDict

    t = 6
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict({"observation": torch.randn(t, 4), "action": torch.nn.functional.one_hot(torch.arange(t) % 2, 2),
                     "next": {"observation": torch.randn(t, 4), "done": done, "terminated": done.clone()}}, [t])
    for key, value in changes.items():
        key = tuple(key.split("__")) if "__" in key else key
        if value is None:
            del td[key]
        else:
            td[key] = value
    return td


def _from_td(td, **kw):
    from droid_rl.data import from_tensordict

    return from_tensordict(td, **kw)


def _model(method="droid", **kw):
    from droid_rl.evaluation import LearnedModel

    torch.manual_seed(0)
    return LearnedModel(_loss(method, **kw))


def _reward_transform_own_in_env():
    from torchrl.envs import GymEnv, TransformedEnv

    from droid_rl.data import LearnedRewardTransform

    return TransformedEnv(GymEnv("droid/HeteroCartPole-v0"), LearnedRewardTransform(_model(), "own")).rollout(2)


def _reward_transform(td, *args, **kw):
    from droid_rl.data import LearnedRewardTransform

    return LearnedRewardTransform(*args, **kw)(td)


def _transition_reward(method="droid", source=None, **kw):
    """``LearnedModel.transition_reward`` of ``_demos()``'s transitions."""
    td = _demos()
    return _model(method, **kw).transition_reward(
        td["observation"], td["action"], td["next", "observation"],
        td["next", "terminated"].reshape(-1), td["demonstrator"], source=source)


def _q_reward_every_action(next_observation=None, next_terminated=None, features=False):
    """``LearnedModel.q_reward_every_action`` on 3 states (2 actions), one input replaced."""
    model = _model("droid", feature_dim=2 if features else None)
    nxt = np.zeros((3, 2, 4), np.float32) if next_observation is None else next_observation
    done = np.zeros((3, 2), bool) if next_terminated is None else next_terminated
    return model.q_reward_every_action(np.zeros((3, 4), np.float32), 0, nxt, done)


def _cli_train(argv: list[str]):
    """``droid-rl train ARGV`` up to the error it raises (``main`` would print it and return 2)."""
    from droid_rl.cli import build_parser

    args = build_parser().parse_args(["train", *argv])
    return args.func(args)


CASES += [
    Case("minari-continuous-actions", _minari_case(_continuous_minari), r"action_space"),
    Case("minari-missing-demonstrator-field", _minari_case(
        lambda: _from_minari(_minari_ds("nofield-v0"), demonstrator_field="operator")), r"demonstrator_field"),
    Case("minari-demonstrator-missing-from-split", _minari_case(
        lambda: _named_minari(["ann", "bob", "ann"], demonstrators=["ann", "bob", "cy"])), r"demonstrator"),
    Case("minari-unknown-demonstrator", _minari_case(
        lambda: _named_minari(["ann", "dan", "ann"], demonstrators=["ann", "bob"])), r"demonstrator"),
    Case("minari-mismatched-observation-spaces", _minari_case(_mismatched_obs_minari), r"observation_space"),
    Case("minari-mismatched-action-spaces", _minari_case(_mismatched_actions_minari), r"action_space"),
    Case("minari-image-observations", _minari_case(_image_minari), r"observation_space"),
    Case("minari-episode-of-length-0", _minari_case(_empty_episode_minari), r"episode"),
    Case("minari-episode-ends-early", _minari_case(_early_end_minari), r"terminations"),
    Case("minari-drop-a-one-step-episode", _minari_case(_one_step_drop_minari), r"episode"),
    Case("minari-bad-last-action-rule", _minari_case(
        lambda: _from_minari(_minari_ds("rule-v0"), last_action="first")), r"last_action"),
    Case("minari-dataset-not-local", _minari_case(lambda: _from_minari("nowhere/none-v0")), r"datasets"),
    Case("to-minari-existing-id", _minari_case(lambda: (_to_minari(), _to_minari())), r"dataset_id"),
    Case("to-minari-inconsistent-next-observation", _minari_case(lambda: _to_minari(_demos())), r"next/observation"),
    Case("to-minari-env-does-not-fit", _minari_case(
        lambda: _to_minari(make_demonstrations(_raw(observation=lambda r: r["observation"][:, :3],
                                                    next__observation=lambda r: r["next/observation"][:, :3]),
                                               n_actions=2), env="droid/HeteroCartPole-v0")), r"env"),
    Case("tensordict-continuous-actions", lambda t: _from_td(_td_rollout(action=torch.rand(6, 1)), demonstrator=0,
                                                             n_actions=2), r"action"),
    Case("tensordict-one-hot-width-mismatch", lambda t: _from_td(_td_rollout(), demonstrator=0, n_actions=3),
         r"action"),
    Case("tensordict-index-actions-without-n-actions", lambda t: _from_td(
        _td_rollout(action=torch.arange(6) % 2), demonstrator=0), r"n_actions"),
    Case("tensordict-missing-done", lambda t: _from_td(_td_rollout(next__done=None), demonstrator=0), r"next/done"),
    Case("tensordict-missing-terminated", lambda t: _from_td(_td_rollout(next__terminated=None), demonstrator=0),
         r"next/terminated"),
    Case("tensordict-episode-mixes-demonstrators", lambda t: _from_td(
        _td_rollout(demonstrator=torch.tensor([0, 0, 0, 1, 1, 1])), demonstrator="demonstrator"), r"demonstrator"),
    Case("tensordict-no-transitions", lambda t: _from_td(_td_rollout()[:0], demonstrator=0), r"td"),
    Case("policy-without-task-policy", lambda t: _model("avril_single").policy(), r"demonstrator"),
    Case("policy-demonstrator-out-of-range", lambda t: _model().policy(5), r"demonstrator"),
    Case("policy-action-spec-of-another-size", lambda t: _model().policy(
        0, action_spec=__import__("torchrl.data", fromlist=["OneHot"]).OneHot(3)), r"action_spec"),
    Case("reward-transform-own-in-an-env", lambda t: _reward_transform_own_in_env(), r"demonstrator"),
    Case("reward-transform-task-without-distillation", lambda t: _reward_transform(
        _demos(), _model("avril_single"), "task"), r"demonstrator"),
    Case("reward-transform-continuous-action", lambda t: _reward_transform(
        _demos().set("action", torch.rand(16)), _model(), 0), r"action"),
    Case("bc-model-reward", lambda t: _model("bc").reward(np.zeros((2, 4)), 0), r"reward"),
    Case("iq-learn-model-reward", lambda t: _model("iq_learn").reward(np.zeros((2, 4)), 0), r"reward"),
    Case("bc-reward-transform", lambda t: _reward_transform(_demos(), _model("bc"), 0), r"reward"),
    Case("iq-learn-reward-transform-sample", lambda t: _reward_transform(
        _demos(), _model("iq_learn"), 0, sample=True), r"sample"),
    Case("iq-learn-reward-transform-without-next", lambda t: _reward_transform(
        _demos().exclude("next"), _model("iq_learn"), 0), r"next/observation"),
    Case("transition-reward-bad-source", lambda t: _transition_reward(source="Q"), r"^source"),
    Case("transition-reward-iq-learn-posterior", lambda t: _transition_reward(
        "iq_learn", source="posterior"), r"^source"),
    Case("transition-reward-bc-q", lambda t: _transition_reward("bc", source="q"), r"^transition_reward"),
    Case("next-values-bc", lambda t: _model("bc").next_values(np.zeros((3, 2))), r"^next_values"),
    Case("next-values-wrong-width", lambda t: _model().next_values(np.zeros((3, 5))), r"^q_next"),
    Case("q-reward-every-action-next-observation-shape", lambda t: _q_reward_every_action(
        next_observation=np.zeros((3, 4), np.float32)), r"^next_observation"),
    Case("q-reward-every-action-next-terminated-shape", lambda t: _q_reward_every_action(
        next_terminated=np.zeros(3, bool)), r"^next_terminated"),
    Case("q-reward-every-action-missing-features", lambda t: _q_reward_every_action(features=True),
         r"^action_features"),
    Case("q-reward-loss-without-next-observation", lambda t: _loss().q_reward(
        _demos().exclude(("next", "observation"))), r"^next/observation"),
    Case("learned-reward-fn-source-q", lambda t: __import__("droid_rl.data", fromlist=["x"]).learned_reward_fn(
        _model(), 0, source="q"), r"^source"),
    Case("reward-transform-bad-source", lambda t: _reward_transform(_demos(), _model(), 0, source="head"),
         r"^source"),
    Case("reward-transform-sample-q", lambda t: _reward_transform(
        _demos(), _model(), 0, source="q", sample=True), r"^sample"),
    Case("reward-transform-task-q-without-policy-distillation", lambda t: _reward_transform(
        _demos(), _model("msrd"), "task", source="q"), r"^demonstrator"),
    Case("train-data-not-found", lambda t: _cli_train(["--data", str(t / "none"), "--out", str(t / "m.pt")]),
         r"--data"),
    Case("train-data-is-a-file", lambda t: _cli_train(["--data", str(_model_file(t)), "--out", str(t / "m.pt")]),
         r"--data"),
    Case("train-data-unknown-method", lambda t: _cli_train(["--data", str(_saved_demos(t)), "--method", "nope"]),
         r"method"),
    Case("train-data-out-is-a-folder", lambda t: _cli_train(["--data", str(_saved_demos(t)), "--out", str(t)]),
         r"--out"),
]

def _data_set(episodes=(2, 2), source=None, **kw):
    """``load_demonstration_set`` of CartPole-shaped demonstrations, ``episodes`` per demonstrator."""
    from droid_rl.data import load_demonstration_set

    if source is None:
        raw = raw_demos(episodes, steps=4, obs_dim=4, n_actions=2, seed=0)
        source = make_demonstrations(raw, n_actions=2)
    return load_demonstration_set(source, n_actions=2, **kw)


def _data_set_env(env, scale: float = 0.01, obs_dim: int = 4):
    """``check_env`` of a valid data set (observations times ``scale``) against ``env``."""
    from droid_rl.data import check_env

    raw = raw_demos((2, 2), steps=4, obs_dim=obs_dim, n_actions=2, seed=0)
    for key in ("observation", "next/observation"):
        raw[key] = raw[key] * scale
    return check_env(_data_set(source=make_demonstrations(raw, n_actions=2)), env)


def _one_source_each(*obs_dims):
    return [make_demonstrations(raw_demos((2,), steps=4, obs_dim=d, n_actions=2, seed=0),
                                n_actions=2) for d in obs_dims]


def _mixed_sources(tmp: Path):
    from droid_rl.data import load_demonstration_set

    _minari_ds("m-v0")
    return load_demonstration_set(["m-v0", str(_saved_demos(tmp))])


def _incomplete_reset_seeds(tmp: Path):
    from droid_rl.data import load_demonstration_set

    return load_demonstration_set(save_demonstrations(_demos(), tmp / "seeds", n_actions=2,
                                                      metadata={"reset_seeds": {0: 7}}))


def _check_methods(methods):
    from droid_rl.methods import check_methods

    return check_methods(methods)


CASES += [
    Case("data-set-one-demonstrator", lambda t: _data_set((3,)), r"demonstrator"),
    Case("data-set-demonstrator-with-one-episode", lambda t: _data_set((3, 1)), r"demonstrator"),
    Case("data-set-continuous-actions", lambda t: _data_set(
        source=[_td_rollout(action=torch.rand(6, 1)), _td_rollout(action=torch.rand(6, 1))]),
         r"action"),
    Case("data-set-mismatched-observations", lambda t: _data_set(source=_one_source_each(4, 5)),
         r"observation_space"),
    Case("data-set-mixed-source-kinds", lambda t: _in_minari(t, lambda: _mixed_sources(t)),
         r"sources"),
    Case("data-set-not-a-source", lambda t: _data_set(source=t), r"sources"),
    Case("data-set-incomplete-reset-seeds", _incomplete_reset_seeds, r"reset_seeds"),
    Case("data-set-env-action-space", lambda t: _data_set_env("MountainCar-v0"), r"env"),
    Case("data-set-env-observation-space", lambda t: _data_set_env("CartPole-v1", obs_dim=5),
         r"env"),
    Case("data-set-env-bounds", lambda t: _data_set_env("CartPole-v1", scale=10.0), r"env"),
    Case("data-set-env-unknown-id", lambda t: _data_set_env("NoSuchEnv-v0"), r"env"),
    Case("benchmark-unknown-method", lambda t: _check_methods(["droid", "avril"]), r"methods"),
    Case("benchmark-repeated-method", lambda t: _check_methods(["droid", "droid"]), r"methods"),
]

def _bench_folders(tmp: Path, episodes=((2,), (2,)), obs_dims=(4, 4)) -> list[str]:
    """One ``save_demonstrations`` folder per demonstrator, ``episodes[k]`` episodes each."""
    out = []
    for k, (eps, dim) in enumerate(zip(episodes, obs_dims)):
        raw = raw_demos(eps, steps=4, obs_dim=dim, n_actions=2, seed=k)
        for key in ("observation", "next/observation"):
            raw[key] = raw[key] * 0.01  # inside CartPole-v1's bounds
        out.append(str(save_demonstrations(make_demonstrations(raw, n_actions=2),
                                           tmp / f"op{k}", n_actions=2)))
    return out


def _continuous_folders(tmp: Path) -> list[str]:
    for k in range(2):
        _td_rollout(action=torch.rand(6, 1)).memmap(tmp / f"cont{k}")
    return [str(tmp / "cont0"), str(tmp / "cont1")]


def _bench_data(tmp: Path, flags=(), data=None):
    """``droid-rl benchmark --data`` (droid_rl.protocol.data_benchmark.main) up to its error."""
    from droid_rl.protocol.data_benchmark import main

    data = _bench_folders(tmp) if data is None else data
    return main(["--data", *data, "--out", str(tmp / "out"), "--no-progress", *flags])


CASES += [
    Case("benchmark-data-one-demonstrator", lambda t: _bench_data(
        t, data=_bench_folders(t, episodes=((2,),), obs_dims=(4,))), r"demonstrator"),
    Case("benchmark-data-demonstrator-with-one-episode", lambda t: _bench_data(
        t, data=_bench_folders(t, episodes=((2,), (1,)))), r"demonstrator"),
    Case("benchmark-data-continuous-actions", lambda t: _bench_data(
        t, data=_continuous_folders(t)), r"action"),
    Case("benchmark-data-mismatched-spaces", lambda t: _bench_data(
        t, data=_bench_folders(t, obs_dims=(4, 5))), r"observation_space"),
    Case("benchmark-data-env-does-not-fit", lambda t: _bench_data(
        t, ["--env", "MountainCar-v0"]), r"env"),
    Case("benchmark-data-unknown-method", lambda t: _bench_data(
        t, ["--methods", "droid", "avril"]), r"methods"),
    Case("benchmark-data-unknown-feature-key", lambda t: _bench_data(
        t, ["--feature-keys", "speed"]), r"keys"),
    Case("benchmark-data-train-fraction", lambda t: _bench_data(
        t, ["--train-fraction", "1.0"]), r"--train-fraction"),
]

def _adapt_demos(obs_dim: int = 4, n_actions: int = 2):
    """A newcomer's demonstrations (any ids: they all become the new member)."""
    return make_demonstrations(raw_demos((2,), steps=4, obs_dim=obs_dim, n_actions=n_actions,
                                         seed=5), n_actions=n_actions)


def _unbuilt_model():
    """A model whose loss has no method config (not built by MethodConfig.create)."""
    from droid_rl.evaluation import LearnedModel

    loss = _loss()
    del loss.build_config
    return LearnedModel(loss)


def _cli_adapt(tmp: Path, argv: list[str]):
    """``droid-rl adapt`` on a saved two-demonstrator model and a newcomer's folder, ``argv``
    overriding (argparse keeps an option's last value), up to the error it raises."""
    from droid_rl.cli import build_parser

    model, data = tmp / "model.pt", tmp / "newcomer"
    if not model.exists():
        save_method(model, _loss())
    if not data.exists():
        save_demonstrations(_adapt_demos(), data, n_actions=2)
    args = build_parser().parse_args(["adapt", "--model", str(model), "--data", str(data),
                                      "--out", str(tmp / "adapted.pt"), *argv])
    return args.func(args)


def _three_action_folder(tmp: Path) -> str:
    return str(save_demonstrations(_adapt_demos(n_actions=3), tmp / "three", n_actions=3))


CASES += [
    Case("adapt-empty-data", lambda t: _model().add_demonstrator(_adapt_demos()[:0]), r"^demos"),
    Case("adapt-not-demonstrations", lambda t: _model().add_demonstrator([1, 2]), r"^demos"),
    Case("adapt-observation-width", lambda t: _model().add_demonstrator(_adapt_demos(obs_dim=5)),
         r"^observation"),
    Case("adapt-action-out-of-range", lambda t: _model().add_demonstrator(
        _adapt_demos(n_actions=3)), r"action"),
    Case("adapt-features-missing", lambda t: _model(feature_dim=3).add_demonstrator(_adapt_demos()),
         r"^action_features"),
    Case("adapt-iterations-zero", lambda t: _model().add_demonstrator(_adapt_demos(), iterations=0),
         r"^iterations"),
    Case("adapt-loss-without-method-config", lambda t: _unbuilt_model().add_demonstrator(
        _adapt_demos()), r"^model"),
    Case("closest-demonstrator-observation-width", lambda t: _model().closest_demonstrator(
        _adapt_demos(obs_dim=5)), r"^observation"),
    Case("adapt-cli-model-not-a-model-file", lambda t: _cli_adapt(t, ["--model", str(_written(
        t / "notes.pt", lambda p: p.write_bytes(b"not a model")))]), r"^path"),
    Case("adapt-cli-model-missing", lambda t: _cli_adapt(t, ["--model", str(t / "none.pt")]),
         r"^--model"),
    Case("adapt-cli-iterations-zero", lambda t: _cli_adapt(t, ["--iterations", "0"]),
         r"^--iterations"),
    Case("adapt-cli-observation-width", lambda t: _cli_adapt(t, ["--data", str(save_demonstrations(
        _adapt_demos(obs_dim=5), t / "wide", n_actions=2))]), r"^observation"),
    Case("adapt-cli-action-count", lambda t: _cli_adapt(t, ["--data", _three_action_folder(t)]),
         r"^n_actions"),
    Case("adapt-cli-out-is-a-folder", lambda t: _cli_adapt(t, ["--out", str(t)]), r"^--out"),
]

#: argparse rows: the flag is rejected by argparse itself (usage error, exit status 2).
ARGPARSE_CASES: list[tuple[str, list[str], str]] = [
    ("recipe-unknown-logger", ["--logger", "foo"], "--logger"),
    ("recipe-non-integer-iterations", ["--iterations", "abc"], "--iterations"),
    ("recipe-non-integer-seed", ["--seed", "1.5"], "--seed"),
]


def _param(case: Case):
    marks = []
    if case.raw is not None:
        raw_type, where = case.raw
        marks.append(pytest.mark.xfail(strict=True, raises=raw_type, reason=f"raw crash: {where}"))
    return pytest.param(case, id=case.id, marks=marks)


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_bad_input_raises_our_error_naming_the_field(case: Case, tmp_path):
    with pytest.raises(case.error) as info:
        case.call(tmp_path)
    err = info.value
    assert isinstance(err, ValueError), f"{type(err).__name__} is not one of our ValueError subclasses"
    assert re.search(case.field, str(err)), f"message does not name {case.field!r}: {err}"
    # the error was raised by our code, not passed up from inside torch / numpy
    assert type(err).__module__.split(".")[0] in ("droid_rl", "envs")


def test_a_removed_keyword_is_still_a_type_error_and_other_keywords_are_left_to_python():
    """Code that caught the bare TypeError of a removed keyword still catches ours; a keyword
    that never existed gets Python's own TypeError, and the signature shown stays the function's."""
    with pytest.raises(TypeError, match="train_offline: iterations= was removed"):
        train_offline(_loss(), _demos(), iterations=1, progress=False)
    with pytest.raises(TypeError) as info:
        train_offline(_loss(), _demos(), iteration=1, progress=False)
    assert not isinstance(info.value, DroidInputError)
    params = inspect.signature(train_offline).parameters
    assert "training" in params and "iterations" not in params


@pytest.mark.parametrize("case_id, argv, flag", ARGPARSE_CASES, ids=[c[0] for c in ARGPARSE_CASES])
def test_bad_recipe_flag_gives_a_usage_error_naming_the_flag(case_id, argv, flag, capsys):
    recipe = _cartpole_recipe()
    with pytest.raises(SystemExit) as info:
        recipe.parse_args(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and "Traceback" not in err


def test_the_doc_lists_every_row_and_the_counts_match():
    """docs/bad_inputs.md and this file describe the same sweep."""
    doc = (ROOT / "docs" / "bad_inputs.md").read_text()
    ids = [c.id for c in CASES] + [c[0] for c in ARGPARSE_CASES]
    assert len(ids) == len(set(ids)) >= 25
    missing = [i for i in ids if f"`{i}`" not in doc]
    assert not missing, f"rows missing from docs/bad_inputs.md: {missing}"
    raw = [c.id for c in CASES if c.raw is not None]
    for i in raw:  # every raw crash is marked as such in the doc
        row = next(line for line in doc.splitlines() if f"`{i}`" in line)
        assert "raw" in row.lower() or "silently" in row.lower(), row


# --------------------------------------------------------------------------------------------------
# nothing already on disk is damaged
# --------------------------------------------------------------------------------------------------


def _snapshot(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_refused_save_demonstrations_leaves_the_existing_folder_intact(tmp_path):
    path = _saved_demos(tmp_path)
    before = _snapshot(path)
    with pytest.raises(DroidInputError, match="path"):
        save_demonstrations(_demos(), path, n_actions=2)  # exists, no overwrite
    bad = _raw(action=np.full(16, 5))
    with pytest.raises(DroidInputError, match="action"):
        save_demonstrations(bad, path, n_actions=2, overwrite=True)  # invalid data: refused before writing
    assert _snapshot(path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]  # no temporary folder left
    demos, _ = load_demonstrations(path)
    assert torch.equal(demos["action"], _demos()["action"])


def test_failed_save_model_leaves_the_old_model_file_intact(tmp_path):
    torch.manual_seed(0)
    good = _loss()
    path = save_method(tmp_path / "model.pt", good)
    before = path.read_bytes()
    with pytest.raises(DroidInputError, match="config"):
        save_model(path, _loss(), {"f": print})
    with pytest.raises(DroidInputError, match="config"):
        save_model(path, _loss(), {"array": np.ones(3)})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]  # no temporary file left
    loaded = load_method(path)
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), good.state_dict().values()))


def test_refused_saves_onto_a_folder_leave_it_intact(tmp_path):
    folder = tmp_path / "runs"
    folder.mkdir()
    (folder / "keep.txt").write_text("keep")
    with pytest.raises(DroidInputError, match="path"):
        save_model(folder, _loss(), {})
    with pytest.raises(DroidInputError, match="path"):
        save_checkpoint(folder, {"iteration": 1})
    assert _snapshot(folder) == {"keep.txt": hashlib.sha256(b"keep").hexdigest()}


def test_loading_damaged_files_does_not_modify_them(tmp_path):
    """Refusing a file is read-only: the evidence stays on disk for the user to inspect."""
    ckpt = _checkpoint(tmp_path, lambda b: b[:-10])
    model = _model_file(tmp_path, b"not a model")
    before = _snapshot(tmp_path)
    for load, path in ((load_checkpoint, ckpt), (load_model, model)):
        with pytest.raises(DroidInputError):
            load(path)
    assert _snapshot(tmp_path) == before
