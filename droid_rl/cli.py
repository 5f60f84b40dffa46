"""``droid-rl``: the command-line tool (console script ``droid-rl = droid_rl.cli:main``).

Subcommands:

- ``recommend``: a planner-style path for a sol or a real elevation file, with top-k alternatives,
  Shapley attributions and the reward-uncertainty map, written as PNG + JSON (and, with
  ``--html``, one self-contained interactive page);
- ``check-attributions``: how often the feature group a synthetic planner truly weighs most ranks
  first in its learned reward (Shapley), on generated sols;
- ``train``: front for the recipes (:mod:`droid_rl.recipes`: ``cartpole``, ``mars``), or, with
  ``--data``, a method trained on your own demonstrations (a memory-mapped folder or a local Minari
  dataset, docs/own_data.md) and saved as a model file;
- ``relabel``: a trained model's learned reward written into demonstrations (``next/reward``):
  the reward posterior's mean, or with ``--reward-source q`` the Q-implied reward ``r_Q``
  (docs/method.md, "The Q-implied reward r_Q"), for offline RL on it;
- ``adapt``: a new demonstrator joins a trained model file (:mod:`droid_rl.adaptation_cli`,
  docs/own_data.md#a-new-demonstrator-joins);
- ``benchmark``: the paper's protocol (:mod:`droid_rl.protocol`, the same flags as
  ``recipes/benchmark.py``), or, with ``--data``, the protocol on your own demonstrations
  (:mod:`droid_rl.protocol.data_benchmark`, docs/own_data.md#benchmark-your-data).

Bad input prints one line ``error: ...`` on stderr and exits with status 2 (no traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from droid_rl.errors import ConfigError, DroidInputError
from envs.errors import EnvInputError

__all__ = ["build_parser", "main"]

class _UsageError(Exception):
    """A command-line usage error (argparse's, made one line and exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse would print the usage block and exit
        raise _UsageError(f"{message} (see '{self.prog} --help')")


def _point(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of metres, got {text!r}") from None
    if not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number of metres, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _planner(text: str) -> int | str:
    if text.strip().lower() == "task":
        return "task"
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a planner id (0, 1, ...) or 'task', got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a planner id >= 0 or 'task', got {text!r}")
    return v


# ---- recommend -------------------------------------------------------------------------------

def _add_dataset_args(p: argparse.ArgumentParser, n_sols: int = 163, cells: int = 256) -> None:
    g = p.add_argument_group("generated sols (the synthetic dataset of envs.mars)")
    g.add_argument("--dataset", type=Path, default=None,
                   help="a sol dataset JSON written by SolDataset.save (e.g. by recipes/mars.py); "
                        "default: regenerate from --seed/--n-sols/--n-planners/--terrain-*")
    g.add_argument("--seed", type=int, default=0, help="dataset seed (default 0, as the recipes)")
    g.add_argument("--n-sols", type=_positive_int, default=n_sols,
                   help=f"sols in the dataset ({n_sols})")
    g.add_argument("--n-planners", type=_positive_int, default=8, help="planners (8)")
    g.add_argument("--terrain-cells", type=_positive_int, default=cells,
                   help=f"side of a generated height map in cells ({cells})")
    g.add_argument("--terrain-cell-size", type=float, default=0.5,
                   help="metres per cell of a generated height map (0.5)")


def _sols(args):
    from envs.mars import SolDataset, TerrainParams, generate_sols

    if args.dataset is not None:
        return SolDataset.load(args.dataset)
    params = TerrainParams(shape=(args.terrain_cells, args.terrain_cells),
                           cell_size=args.terrain_cell_size)
    return generate_sols(args.n_sols, args.n_planners, args.seed, terrain_params=params)


def _load_model(args, out: Path, log):
    from droid_rl.methods import load_method, save_method

    if args.model is not None:
        loss = load_method(args.model)
        return loss, {"model": str(args.model), "method": loss.method.name}
    from droid_rl.explain.quick import train_mars_model

    log(f"no --model: training a quick DROID model ({args.quick_sols} small sols, "
        f"{args.quick_iterations} steps); use a recipe-trained model for real planning")
    loss, _ = train_mars_model(n_sols=args.quick_sols, seed=args.quick_seed,
                               iterations=args.quick_iterations, batch_size=args.quick_batch_size,
                               log=log)
    path = save_method(out / "quick_model.pt", loss, domain="mars", quick=True)
    return loss, {"model": str(path), "method": loss.method.name, "quick_model": True}


def _cmd_recommend(args) -> int:
    from droid_rl.explain import recommend_path, write_report
    from envs.mars import build_grid, default_planners, demonstrate, load_terrain

    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    if (args.sol is None) == (args.terrain is None):
        raise ConfigError("give exactly one of --sol ID (a generated sol) or --terrain FILE "
                          "(a real elevation model)")
    if args.html_planners is not None and not args.html:
        raise ConfigError("--html-planners: only with --html")
    if args.html:  # before any work: a missing extra is a one-line error, not a late crash
        from droid_rl.explain.html import recommend_planners, require_plotly

        require_plotly()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    if args.sol is not None:
        sols = _sols(args)
        sol = sols.sol(args.sol)
        terrain = sols.terrain(sol.sol)
        start = tuple(args.start) if args.start else sol.start
        goal = tuple(args.goal) if args.goal else sol.goal
        source = {"kind": "generated sol", "sol": sol.sol, "sol_planner": sol.planner,
                  "split": sol.split, "dataset_seed": sols.seed}
    else:
        if args.start is None or args.goal is None:
            raise ConfigError("--terrain needs --start X Y and --goal X Y (metres)")
        terrain = load_terrain(args.terrain, args.cell_size)
        start, goal = tuple(args.start), tuple(args.goal)
        source = {"kind": "elevation file", "path": str(args.terrain)}
    grid = build_grid(terrain)
    loss, model_info = _load_model(args, out, log)

    def expert_for(planner):
        """The synthetic planner's own (Boltzmann-sampled) path of a generated sol, for
        comparison: ``planner``'s when it is one of the dataset's, else the sol's planner."""
        if args.sol is None:
            return None, {}
        planners = default_planners(sols.n_planners)
        who = planner if isinstance(planner, int) and planner < len(planners) else sol.planner
        rng = np.random.default_rng(np.random.SeedSequence([sols.seed, sol.sol, 2]))
        demo = demonstrate(terrain, start, goal, planners[who], rng, grid=grid)
        return demo.waypoints, {"expert_planner": int(who),
                                "expert_planner_name": planners[who].name}

    def meta(expert_info):
        return {"terrain": {"name": terrain.name, "shape": list(terrain.shape),
                            "cell_size_m": terrain.cell_size,
                            "unknown_fraction": terrain.unknown_fraction,
                            "source": {**source, **expert_info}},
                "model": model_info}

    rec = recommend_path(loss, terrain, start, goal, args.planner, k=args.k, part=args.part,
                         grid=grid, source=args.source)
    rec.expert, info = expert_for(rec.planner)
    rec.meta = meta(info)
    others = []
    if args.html:
        # The page's planner selector: the requested planner first, then the others precomputed.
        from droid_rl.explain.html import check_planners, planner_choices

        wanted = planner_choices(loss) if args.html_planners is None else \
            check_planners(loss, args.html_planners, name="--html-planners")
        wanted = [p for p in wanted if p != rec.planner]
        if wanted:
            others = recommend_planners(loss, terrain, start, goal, wanted, k=args.k,
                                        part=args.part, grid=grid,
                                        expert=lambda p: expert_for(p)[0], source=args.source)
        for o in others:
            o.meta = meta(expert_for(o.planner)[1])
    files = write_report(rec, terrain, out, grid=grid, html=args.html, alternatives=others)
    p = rec.path
    log(f"recommended path (planner {rec.planner}): start ({p[0, 0]:.1f}, {p[0, 1]:.1f}) -> "
        f"midpoint ({p[1, 0]:.1f}, {p[1, 1]:.1f}) -> end ({p[2, 0]:.1f}, {p[2, 1]:.1f}) m")
    top = sorted(rec.attribution.total.items(), key=lambda kv: -abs(kv[1]))[:3]
    log("largest attributions (" + rec.part + " reward, nats): "
        + ", ".join(f"{g} {v:+.2f}" for g, v in top))
    log(f"wrote {', '.join(str(f) for f in files.values())} ({time.perf_counter() - t:.1f} s)")
    return 0


def _add_source_arg(parser) -> None:
    parser.add_argument("--source", choices=["policy", "reward"], default="policy",
                        help="what the Shapley values explain: policy = the planner's learned "
                             "action values, what its choices maximise (default); reward = the "
                             "reward network's posterior mean (docs/explain.md)")


# ---- check-attributions ----------------------------------------------------------------------

def _cmd_check(args) -> int:
    from droid_rl.explain import check_states, ground_truth_check
    from droid_rl.explain._common import explained
    from droid_rl.explain.quick import train_mars_model
    from droid_rl.methods import load_method, save_method
    from envs.mars import TerrainParams

    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    params = TerrainParams(shape=(args.terrain_cells, args.terrain_cells),
                           cell_size=args.terrain_cell_size)
    if args.model is not None:
        loss = load_method(args.model)
        sols = _sols(args)
        model_info = {"model": str(args.model), "method": loss.method.name}
    else:
        loss, data = train_mars_model(n_sols=args.n_sols, n_planners=args.n_planners,
                                      seed=args.seed, terrain_params=params, method=args.method,
                                      iterations=args.iterations, batch_size=args.batch_size,
                                      lr=args.lr, progress=not args.quiet, log=log,
                                      n_heldout=None)  # the split _sols gives with --model
        sols = data["sols"]
        path = save_method(out / f"{args.method}_check.pt", loss, domain="mars", seed=args.seed)
        model_info = {"model": str(path), "method": args.method, "trained": {
            k: getattr(args, k) for k in ("n_sols", "n_planners", "seed", "iterations",
                                          "batch_size", "lr", "terrain_cells",
                                          "terrain_cell_size")}}
    ids = sols.split_ids("heldout")[: args.eval_sols]
    obs, feats = check_states(sols, ids)
    log(f"evaluation: {len(obs)} states from {len(ids)} sols")
    res = ground_truth_check(loss, obs, feats, n_candidates=args.n_candidates, seed=args.seed,
                             source=args.source)
    res["model"] = model_info
    res["eval_sols"] = [int(i) for i in ids]
    log(f"{'planner':>18}  {'true top':>12}  {'learned top':>12}  rank of true top")
    for row in res["planners"].values():
        log(f"{row['name']:>18}  {row['true_top']!s:>12}  {row['learned_top']!s:>12}  "
            f"{row['true_top_rank']}")
    log(f"truly most-weighted group ranked first for {res['hits']} of {res['n_scored']} planners "
        f"({explained(res['part'], res['source'])})")
    (out / "attribution_check.json").write_text(json.dumps(res, indent=1, default=str))
    log(f"wrote {out / 'attribution_check.json'}")
    return 0


# ---- train / benchmark -----------------------------------------------------------------------

#: ``train --data`` options: (flag, argparse keywords). On the train parser they default to
#: ``SUPPRESS``, so that without ``--data`` the ones given before the recipe name go on to the
#: recipe unchanged, as every other option does.
_DATA_OPTIONS: list[tuple[str, dict]] = [
    ("--demonstrator-field", {"metavar": "FIELD", "help": "Minari data: the episode metadata field "
                              "naming each episode's demonstrator (e.g. options/operator); default: "
                              "one dataset per demonstrator"}),
    ("--last-action", {"choices": ["repeat", "drop"], "help": "Minari data: the next action of an "
                       "episode's last transition: repeat its last action (default) or drop that "
                       "transition (docs/own_data.md)"}),
    ("--method", {"metavar": "NAME", "help": "method to train with --data (default droid; any key "
                  "of droid_rl.methods.METHODS)"}),
    ("--iterations", {"type": _positive_int, "help": "training steps with --data (default 1000)"}),
    ("--batch-size", {"type": _positive_int, "help": "transitions per step with --data (default 256)"}),
    ("--lr", {"type": float, "help": "Adam learning rate with --data (default 1e-4, supplement Table 1)"}),
    ("--seed", {"type": int, "help": "seed of the networks and the sampling with --data (default 0)"}),
    ("--out", {"type": Path, "help": "with --data: the model file to write (default out/model.pt)"}),
    ("--quiet", {"action": "store_true", "help": "with --data: print nothing but errors"}),
]
_DATA_DEFAULTS = {"demonstrator_field": None, "last_action": "repeat", "method": "droid",
                  "iterations": 1000, "batch_size": 256, "lr": 1e-4, "seed": 0,
                  "out": Path("out/model.pt"), "quiet": False}


def _load_data(source: str, field: str | None, last_action: str):
    """``(demos, n_actions, names)`` from a demonstration folder or a local Minari dataset id."""
    from droid_rl.data import from_minari, load_demonstrations

    path = Path(source)
    if path.is_dir():
        demos, meta = load_demonstrations(path)
        n_demo = int(demos["demonstrator"].max()) + 1
        names = meta["metadata"].get("demonstrators", list(range(n_demo)))
        return demos, meta["n_actions"], names
    if path.exists():
        raise ConfigError(f"--data: {source} is a file; expected a demonstration folder "
                          "(droid_rl.data.save_demonstrations) or a local Minari dataset id")
    try:
        from minari.storage.datasets_root_dir import get_dataset_path
    except ImportError:
        raise ConfigError(f"--data: {source!r} is not a folder, and Minari is not installed to read "
                          'it as a Minari dataset id (pip install "droid-rl[minari]")') from None
    if not (get_dataset_path(source) / "data").is_dir():
        raise ConfigError(f"--data: {source!r} is neither a demonstration folder nor a local Minari "
                          f"dataset id (Minari looked in {get_dataset_path(source)})")
    demos, info = from_minari(source, demonstrator_field=field, last_action=last_action)
    return demos, info["n_actions"], info["demonstrators"]


def _train_on_data(source: str, opts: dict) -> int:
    """``train --data``: fit a method to the demonstrations and save it (droid_rl.methods.save_method)."""
    import torch

    from droid_rl.methods import get_method, network_inputs, save_method
    from droid_rl.training import TrainingConfig, train_offline

    log = (lambda *a: None) if opts["quiet"] else (lambda *a: print(*a, flush=True))
    method = get_method(opts["method"])
    # the settings, checked before any data is read (a ConfigError names the field)
    training = TrainingConfig(iterations=opts["iterations"], lr=opts["lr"],
                              batch_size=opts["batch_size"], seed=opts["seed"])
    out = Path(opts["out"])
    if out.is_dir():
        raise ConfigError(f"--out: {out} is a folder; expected the path of the model file to write")
    t = time.perf_counter()
    demos, n_actions, names = _load_data(source, opts["demonstrator_field"], opts["last_action"])
    # sizes, and inputs standardised with the data's statistics (they travel with the model)
    net = network_inputs(demos, n_actions=int(n_actions))
    n_demo = net["n_demonstrators"]
    log(f"data: {demos.shape[0]} transitions, {len(torch.unique(demos['episode']))} episodes of "
        f"{n_demo} demonstrators {names}, {n_actions} actions ({time.perf_counter() - t:.1f} s)")
    torch.manual_seed(opts["seed"])
    loss = method.create(**net)
    t = time.perf_counter()
    history = train_offline(loss, demos, training=training, progress=not opts["quiet"],
                            desc=method.name)
    log(f"trained {method.name}: {opts['iterations']} steps of batch {opts['batch_size']} in "
        f"{time.perf_counter() - t:.1f} s, final loss {history[-1]['loss']:.4g}" if history else
        f"trained {method.name}: 0 steps")
    path = save_method(out, loss, domain="own data", data=str(source), seed=opts["seed"],
                       demonstrators=[n if isinstance(n, (int, str)) else str(n) for n in names],
                       iterations=opts["iterations"])
    log(f"wrote {path} (droid_rl.methods.load_method loads it)")
    return 0


def _cmd_train(args) -> int:
    given = {dest: getattr(args, dest) for dest in _DATA_DEFAULTS if hasattr(args, dest)}
    if args.data is None:
        if args.domain is None:
            raise ConfigError("train: give a recipe name (e.g. 'droid-rl train cartpole') or "
                              "--data FOLDER_OR_MINARI_ID")
        forwarded = []  # recipe options written before the recipe name, as they were given
        for flag, spec in _DATA_OPTIONS:
            dest = flag[2:].replace("-", "_")
            if dest in given:
                forwarded += [flag] if spec.get("action") == "store_true" else [flag, str(given[dest])]
        from droid_rl.recipes import run_recipe

        run_recipe(args.domain, [*forwarded, *args.recipe_args])
        return 0
    rest = ([args.domain] if args.domain is not None else []) + list(args.recipe_args)
    if rest:
        raise ConfigError(f"train --data: unrecognized arguments {' '.join(rest)} (see "
                          "'droid-rl train --help' for the --data options)")
    return _train_on_data(args.data, {**_DATA_DEFAULTS, **given})


def _cmd_relabel(args) -> int:
    from droid_rl.relabel_cli import run_relabel

    return run_relabel(args, _load_data)


def _cmd_adapt(args) -> int:
    from droid_rl.adaptation_cli import run_adapt

    return run_adapt(args, _load_data)


def _cmd_benchmark(args) -> int:
    # imported here: the protocol loads the statistics stack, which the other commands never need
    argv = list(args.recipe_args)
    if any(a == "--data" or a.startswith("--data=") for a in argv):  # your own demonstrations
        from droid_rl.protocol.data_benchmark import main as run_benchmark
    else:
        from droid_rl.protocol import main as run_benchmark
    run_benchmark(argv, prog="droid-rl benchmark")
    return 0


# ---- parser ----------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """The ``droid-rl`` argument parser (subcommands recommend, check-attributions, train,
    relabel, adapt, benchmark)."""
    p = _Parser(prog="droid-rl", description="DROID: per-planner rewards and policies learned from "
                "heterogeneous demonstrations; recommend and explain rover paths.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    r = sub.add_parser(
        "recommend", help="recommend a path with alternatives and explanations (PNG + JSON)",
        description="Recommend a three-waypoint path (start -> midpoint -> end) in a planner's "
        "learned style: greedy midpoint, then greedy end, with the top-k alternatives at both "
        "decisions, Shapley attributions of the path's learned reward to feature groups and the "
        "reward-uncertainty map. Writes topk_start.png, topk_midpoint.png, uncertainty.png, "
        "attribution.png and recommendation.json into --out (and recommendation.html with "
        "--html).")
    src = r.add_argument_group("terrain (exactly one of --sol / --terrain)")
    src.add_argument("--sol", type=int, default=None,
                     help="id of a generated sol: its occluded terrain, start and goal (and the "
                          "synthetic expert's path for comparison)")
    src.add_argument("--terrain", type=Path, default=None,
                     help="a real elevation model: .npy / .npz height map in metres with NaN for "
                          "missing data (or a GeoTIFF with rasterio installed)")
    src.add_argument("--cell-size", type=float, default=None,
                     help="metres per cell of --terrain (required for .npy; .npz may store it)")
    r.add_argument("--start", nargs=2, type=_point, metavar=("X", "Y"), default=None,
                   help="start (x, y) in metres in the terrain frame (x along columns, y along "
                        "rows); required with --terrain, default the sol's start")
    r.add_argument("--goal", nargs=2, type=_point, metavar=("X", "Y"), default=None,
                   help="goal (x, y) in metres; required with --terrain, default the sol's goal")
    r.add_argument("--planner", type=_planner, default="task",
                   help="whose style: a planner (demonstrator) id of the model, or 'task' for the "
                        "shared task part alone (default; needs a distilling method)")
    r.add_argument("--model", type=Path, default=None,
                   help="a trained Mars model (.pt from droid_rl.methods.save_method, e.g. by "
                        "recipes/mars.py); default: train a quick small model (see --quick-*)")
    r.add_argument("--k", type=_positive_int, default=10,
                   help="alternatives listed per decision (default 10)")
    r.add_argument("--part", choices=["auto", "total", "strategy", "task"], default="auto",
                   help="reward part explained and mapped: auto = the planner's strategy part when "
                        "the model distils rewards (task part for 'task'), else the total")
    _add_source_arg(r)
    r.add_argument("--out", type=Path, default=Path("out/recommend"),
                   help="output folder (default out/recommend)")
    r.add_argument("--html", action="store_true",
                   help="also write recommendation.html: one self-contained interactive page (3D "
                        "terrain, paths, hoverable top-k, uncertainty layer, Shapley bars, planner "
                        "selector); needs the html extra (pip install 'droid-rl[html]')")
    r.add_argument("--html-planners", nargs="+", type=_planner, default=None, metavar="PLANNER",
                   help="planners the page's selector offers, precomputed (default: every planner "
                        "of the model and 'task'); --planner is always first")
    r.add_argument("--quiet", action="store_true", help="print nothing but errors")
    q = r.add_argument_group("quick model (only without --model)")
    q.add_argument("--quick-sols", type=_positive_int, default=16,
                   help="generated sols on 64x64-cell terrains (default 16)")
    q.add_argument("--quick-iterations", type=int, default=40,
                   help="training steps (default 40; ~10 s on 2 cores)")
    q.add_argument("--quick-batch-size", type=_positive_int, default=8,
                   help="transitions per step (default 8)")
    q.add_argument("--quick-seed", type=int, default=0, help="seed of the quick model's data")
    _add_dataset_args(r)
    r.set_defaults(func=_cmd_recommend)

    c = sub.add_parser(
        "check-attributions",
        help="measure how often a planner's truly most-weighted feature group ranks first",
        description="For every synthetic planner, rank the feature groups by mean |Shapley value| "
        "of its learned action values (or, with --source reward, its learned reward; the strategy "
        "part for distilling methods) and of its true reward, on "
        "the same held-out states and candidates, and count how often the true top group is also "
        "the learned top group. Trains a model on generated sols unless --model is given. Writes "
        "attribution_check.json into --out.")
    c.add_argument("--model", type=Path, default=None,
                   help="a trained Mars model; its dataset is regenerated from the dataset options "
                        "(or --dataset) for the held-out states")
    c.add_argument("--method", default="droid", help="method to train without --model (droid)")
    c.add_argument("--iterations", type=int, default=400, help="training steps (400)")
    c.add_argument("--batch-size", type=_positive_int, default=16, help="batch size (16)")
    c.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (1e-3)")
    c.add_argument("--eval-sols", type=_positive_int, default=16,
                   help="held-out sols to evaluate on (2 states each; default 16)")
    c.add_argument("--n-candidates", type=_positive_int, default=256,
                   help="candidate waypoints explained per state (default 256 of 4096)")
    c.add_argument("--out", type=Path, default=Path("out/attribution_check"),
                   help="output folder (default out/attribution_check)")
    c.add_argument("--quiet", action="store_true", help="print nothing but errors")
    _add_source_arg(c)
    _add_dataset_args(c, n_sols=64, cells=128)
    c.set_defaults(func=_cmd_check)

    from droid_rl.recipes import (
        RECIPES,  # names only: each recipe's module loads when it runs
    )

    names = ", ".join(sorted(RECIPES))
    t = sub.add_parser(
        "train", help="run a training recipe (droid_rl.recipes), or train on your own data (--data)",
        description=f"Run a recipe's main() (droid_rl.recipes) with the remaining arguments "
        f"(available: {names}). Example: droid-rl train cartpole --quick --out out/cartpole. "
        "Use 'droid-rl train DOMAIN --help' for the recipe's own options. "
        "Or train a method on your own demonstrations and write a model file that "
        "droid_rl.methods.load_method (and, for Mars-shaped data, droid-rl recommend --model) loads: "
        "droid-rl train --data FOLDER_OR_MINARI_ID --out model.pt (docs/own_data.md).")
    t.add_argument("domain", nargs="?", default=None, help=f"recipe name: {names}")
    t.add_argument("recipe_args", nargs=argparse.REMAINDER,
                   help="arguments passed on to the recipe unchanged")
    d = t.add_argument_group("training on your own data (instead of a recipe)")
    d.add_argument("--data", default=None, metavar="FOLDER_OR_MINARI_ID",
                   help="a demonstration folder (droid_rl.data.save_demonstrations) or the id of a "
                        "local Minari dataset with Discrete actions (nothing is downloaded)")
    for flag, spec in _DATA_OPTIONS:
        d.add_argument(flag, default=argparse.SUPPRESS, **spec)
    t.set_defaults(func=_cmd_train)

    from droid_rl.relabel_cli import add_relabel_parser

    add_relabel_parser(sub, _DATA_OPTIONS).set_defaults(func=_cmd_relabel, last_action="repeat")

    from droid_rl.adaptation_cli import add_adapt_parser

    add_adapt_parser(sub, _DATA_OPTIONS).set_defaults(func=_cmd_adapt)

    b = sub.add_parser(
        "benchmark", help="run the paper's protocol (droid_rl.protocol; docs/protocol.md)",
        add_help=False,  # --help reaches the benchmark's own flags
        description="Run the paper's protocol with the remaining arguments, the flags of "
        "recipes/benchmark.py. Use 'droid-rl benchmark --help' for them.")
    b.add_argument("recipe_args", nargs=argparse.REMAINDER,
                   help="the benchmark's flags, passed on unchanged")
    b.set_defaults(func=_cmd_benchmark)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``droid-rl``; returns the exit status (0 ok, 2 bad input or usage)."""
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(None if argv is None else list(argv))
        if extra and args.command not in ("train", "benchmark"):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        if extra:  # REMAINDER does not take options that come first: pass them on as well
            args.recipe_args = [*extra, *args.recipe_args]
        return int(args.func(args) or 0)
    except (_UsageError, DroidInputError, EnvInputError) as err:
        msg = " ".join(str(err).split())  # one line, whatever the message held
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except SystemExit as err:  # --help (0) or a recipe's own argparse error (2)
        return err.code if isinstance(err.code, int) else (0 if err.code is None else 2)


if __name__ == "__main__":
    sys.exit(main())
