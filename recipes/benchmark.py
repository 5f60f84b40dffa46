"""The paper's experimental protocol (docs/protocol.md, supplement §§2-3): every method, three experiments,
Friedman/Nemenyi and PERMANOVA statistics, one report.

Top to bottom, for each domain (CartPole, Mars path planning) and seed:

1. generate the demonstrations (known per-demonstrator rewards) and split them into training and
   held-out demonstrations;
2. train every method offline with the same networks, iterations, learning rate, batch and data:
   AVRIL Batch, AVRIL Single, MSRD, DROID, and on Mars also Ablations 1-6 (supplement §3.2.7);
3. Experiment 1, *diverse demonstration modelling*: each method's per-demonstrator policy rolled out
   against every training demonstration (same initial state / same sol), scored with the domain's
   metric functions (``droid_rl.evaluation.cartpole.episode_metrics`` / ``mars.sol_metrics``);
4. Experiment 2, *policy transferability*: the same on the held-out demonstrations;
5. reward recovery: correlation of the learned and true rewards at the held-out states;
6. Experiment 3, *reward generalisability* (paper methods only): for each demonstrator ``i``, offline
   CQL on the training data relabelled with the method's learned reward of ``i``, scored on ``i``'s
   held-out demonstrations with the same metric functions. CQL on the *true* reward of ``i`` is run
   too, as a reference row (not part of the tests);

then, per domain, pooling seeds (a block is one ``(seed, demonstration)``):

7. the Friedman test per experiment and metric with demonstrations as blocks, and the Nemenyi
   post-hoc test of DROID against each baseline (APA tables like supplement Tables 2-3), and of
   DROID against each ablation (experiments 1-2 on Mars, like Tables 4-5);
8. Shapiro-Wilk and Levene checks of the parametric assumptions;
9. the heterogeneity of the demonstrators: pairwise PERMANOVA (Holm) on path features;
10. ``results.json`` (every metric of every demonstration, method, experiment, domain, seed),
    ``report.md`` (tables and a plain-words summary generated from the statistics) and
    ``figures/*.png``.

    python recipes/benchmark.py --quick --out out/benchmark

Choices the paper leaves open are explained in ``docs/protocol.md``.
"""

from __future__ import annotations

import os

# scikit-bio's PERMANOVA runs OpenMP loops that crawl when other processes share the cores; its
# bundled OpenMP runtime reads this once, when skbio is first imported (below, via droid_rl.stats).
os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import random  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

import envs  # noqa: E402,F401  (registers the two environments)
from droid_rl.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from droid_rl.data import learned_reward_fn, make_demonstrations, make_replay_buffer, relabel_rewards  # noqa: E402
from droid_rl.downstream import train_cql  # noqa: E402
from droid_rl.errors import CheckpointError, ConfigError, DroidInputError  # noqa: E402
from droid_rl.evaluation import cartpole as cartpole_eval  # noqa: E402
from droid_rl.evaluation import mars as mars_eval  # noqa: E402
from droid_rl.evaluation.model import LearnedModel  # noqa: E402
from droid_rl.methods import ABLATIONS, PAPER_METHODS, build_loss  # noqa: E402
from droid_rl.stats import apa_table, compare_methods, homoscedasticity, normality, permanova_pairwise  # noqa: E402
from droid_rl.training import make_logger, train_offline  # noqa: E402

DOMAINS = ("cartpole", "mars")
DOMAIN_LABEL = {"cartpole": "CartPole", "mars": "Mars Path Planning"}
# experiment key -> the paper's name; experiments 1 and 2 score the imitation policies, 3 the CQL ones
EXPERIMENTS = {
    "diverse_demonstration_modelling": "Diverse Demonstration Modelling",
    "policy_transferability": "Policy Transferability",
    "reward_generalisability": "Reward Generalisability",
}
EXP1, EXP2, EXP3 = EXPERIMENTS
REFERENCE = "droid"
TRUE_REWARD = "true_reward"  # experiment 3's reference row: CQL on the ground-truth reward
LABEL = {"avril_batch": "AVRIL Batch", "avril_single": "AVRIL Single", "msrd": "MSRD", "droid": "DROID",
         TRUE_REWARD: "true reward", **{a: f"Ablation {a.split('_')[1]}" for a in ABLATIONS}}
# the tested metrics per domain, in the order of supplement Tables 2 and 3 (true return: beyond the paper)
METRICS = {"cartpole": ("kl", "frechet", "hausdorff", "log_likelihood", "true_return"),
           "mars": ("hausdorff", "midpoint_distance", "final_distance", "log_likelihood", "true_return")}
HIGHER_IS_BETTER = {"cartpole": cartpole_eval.HIGHER_IS_BETTER, "mars": mars_eval.HIGHER_IS_BETTER}
METRIC_LABEL = {"kl": "KL Divergence", "frechet": "Fréchet Distance", "hausdorff": "Undirected Hausdorff",
                "log_likelihood": "Log Likelihood", "true_return": "True Return",
                "midpoint_distance": "Distance from Waypoint", "final_distance": "Final Distance"}
# recorded besides the tested metrics (context, not tested)
EXTRA = {"cartpole": ("expert_true_return", "length"), "mars": ("expert_true_return",)}
BACKENDS = ("local", "ray")
LOGGERS = ("none", "csv", "wandb")
# "auto", "host:port" (a head node's GCS) or "ray://host:port" (Ray Client); host: a name or an IPv4 address
RAY_ADDRESS = re.compile(r"auto|(ray://)?[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?:\d{1,5}")


# ------------------------------------------------------------------------------------------------
# configuration


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes and few iterations (a few minutes on 2 cores)")
    p.add_argument("--out", type=Path, default=Path("out/benchmark"), help="output folder")
    p.add_argument("--domains", nargs="+", choices=DOMAINS, default=list(DOMAINS))
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="seeds (default 0 1 2; quick 0)")
    p.add_argument("--no-ablations", action="store_true", help="Mars: skip Ablations 1-6")
    # absent unless given (SUPPRESS), so that the settings of a run without it, and its --cache keys,
    # stay what they were before the flag existed; a method's key leaves out every "cql" setting
    p.add_argument("--no-cql", action="store_true", default=argparse.SUPPRESS,
                   help="skip experiment 3 (the downstream CQL): experiments 1-2, ablations, heterogeneity "
                        "and reward recovery only")
    p.add_argument("--cartpole-ablations", action="store_true",
                   help="CartPole: run Ablations 1-6 as well (experiments 1-2; beyond the paper, which has them on Mars)")
    g = p.add_argument_group("CartPole sizes (defaults: full / quick)")
    g.add_argument("--cartpole-train", type=int, default=40, help="training episodes (40)")
    g.add_argument("--cartpole-heldout", type=int, default=20, help="held-out episodes (20)")
    g.add_argument("--cartpole-max-steps", type=int, default=None, help="episode length cap (500 / 200)")
    g.add_argument("--cartpole-iterations", type=int, default=None, help="training iterations (1000 / 500)")
    g.add_argument("--cartpole-batch-size", type=int, default=256, help="transitions per step (256)")
    g.add_argument("--cartpole-cql-iterations", type=int, default=None, help="downstream CQL iterations (1000 / 300)")
    g = p.add_argument_group("Mars sizes (defaults: full / quick)")
    g.add_argument("--mars-sols", type=int, default=None, help="sols (163 / 32)")
    g.add_argument("--mars-planners", type=int, default=None, help="rover planners (8 / 4)")
    g.add_argument("--mars-iterations", type=int, default=None, help="training iterations (1000 / 100)")
    g.add_argument("--mars-batch-size", type=int, default=None, help="transitions per step (16 / 8)")
    g.add_argument("--mars-cql-iterations", type=int, default=None, help="downstream CQL iterations (1000 / 10)")
    g.add_argument("--mars-cql-batch-size", type=int, default=None, help="downstream CQL batch (16 / 8)")
    p.add_argument("--lr", type=float, default=1e-4,
                   help="Adam learning rate of every method, baselines and DROID alike (Table 1: 1e-4)")
    p.add_argument("--cql-lr", type=float, default=1e-4, help="Adam learning rate of the downstream CQL (1e-4)")
    p.add_argument("--cql-weight", type=float, default=1.0,
                   help="weight of the downstream CQL's conservative term, for every reward alike (1)")
    p.add_argument("--cql-reward-scale", choices=("none", "max"), default="none",
                   help="experiment 3: rescale every relabelled reward (learned or true) into [-1, 1] before CQL "
                        "('max'), or use it as learned ('none', the default); see docs/protocol.md")
    p.add_argument("--permutations", type=int, default=None, help="PERMANOVA permutations (999 / 199)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (1: measured faster on shared cores for these networks)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    g = p.add_argument_group("execution and tracking (never change results.json)")
    g.add_argument("--cache", type=Path, default=None,
                   help="keep every finished job (a method, a downstream CQL run) in this folder and reuse "
                        "it on a rerun with the same settings and code: a stopped sweep resumes where it "
                        "stopped. Each finished (domain, seed) unit is also kept there as a small "
                        "unit-*.json.gz file that alone stands for all its jobs (training curves aside), so "
                        "seeds run apart can be pooled into one report (default: no cache)")
    g.add_argument("--backend", choices=BACKENDS, default="local",
                   help="local: one process, one unit after another (default); ray: every (domain, seed) "
                        "unit as a Ray task (needs the ray extra; docs/scale_out.md)")
    g.add_argument("--address", default=None,
                   help="--backend ray: an existing cluster ('auto', 'host:6379' or 'ray://host:10001'); "
                        "default: start a local Ray with --ray-cpus CPUs")
    g.add_argument("--ray-cpus", type=int, default=None,
                   help="--backend ray without --address: CPUs of the local Ray (default: this machine's)")
    g.add_argument("--logger", choices=LOGGERS, default="none",
                   help="training curves (and for wandb the metrics, report tables and figures): "
                        "csv under OUT/logs, wandb under OUT/wandb (offline unless WANDB_MODE says otherwise)")
    a = p.parse_args(argv)
    if a.cache is not None:
        if a.cache.exists() and not a.cache.is_dir():
            raise ConfigError(f"--cache: {a.cache} is a file; expected a folder (it is created if missing)")
        a.cache = a.cache.resolve()  # Ray workers need not share the driver's working directory
    a.code = code_fingerprints() if a.cache is not None else None

    def pick(value, full, quick):
        return value if value is not None else (quick if a.quick else full)

    a.seeds = pick(a.seeds, [0, 1, 2], [0])
    a.cartpole_max_steps = pick(a.cartpole_max_steps, 500, 200)
    a.cartpole_iterations = pick(a.cartpole_iterations, 1000, 500)
    a.cartpole_cql_iterations = pick(a.cartpole_cql_iterations, 1000, 300)
    a.mars_sols = pick(a.mars_sols, 163, 32)
    a.mars_planners = pick(a.mars_planners, 8, 4)
    a.mars_iterations = pick(a.mars_iterations, 1000, 100)
    a.mars_batch_size = pick(a.mars_batch_size, 16, 8)
    a.mars_cql_iterations = pick(a.mars_cql_iterations, 1000, 10)
    a.mars_cql_batch_size = pick(a.mars_cql_batch_size, 16, 8)
    a.permutations = pick(a.permutations, 999, 199)
    positive = ("cartpole_iterations", "cartpole_batch_size", "cartpole_cql_iterations", "mars_iterations",
                "mars_batch_size", "mars_cql_iterations", "mars_cql_batch_size", "permutations", "threads")
    for name in positive:
        if getattr(a, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(a, name)}")
    for name in ("lr", "cql_lr"):
        if not math.isfinite(getattr(a, name)) or getattr(a, name) <= 0:
            raise ConfigError(f"--{name.replace('_', '-')}: expected a finite number > 0, got {getattr(a, name)}")
    if not math.isfinite(a.cql_weight) or a.cql_weight < 0:
        raise ConfigError(f"--cql-weight: expected a finite number >= 0, got {a.cql_weight}")
    if a.cartpole_max_steps < 2:
        raise ConfigError("--cartpole-max-steps: expected >= 2")
    if min(a.cartpole_train, a.cartpole_heldout) < 8:
        raise ConfigError("--cartpole-train/--cartpole-heldout: expected >= 8 (2 per demonstrator)")
    if a.mars_planners < 2 or a.mars_sols < 2 * a.mars_planners:
        raise ConfigError(f"--mars-planners >= 2 and --mars-sols >= 2 * planners, got "
                          f"{a.mars_planners} planners, {a.mars_sols} sols")
    if len(set(a.seeds)) != len(a.seeds) or min(a.seeds) < 0:
        raise ConfigError(f"--seeds: expected distinct integers >= 0, got {a.seeds}")
    if a.backend != "ray" and (a.address is not None or a.ray_cpus is not None):
        raise ConfigError("--address/--ray-cpus: only with --backend ray")
    if a.address is not None:
        a.address = a.address.strip()
        if not RAY_ADDRESS.fullmatch(a.address):
            raise ConfigError(f"--address: expected 'auto', 'host:port' or 'ray://host:port', got {a.address!r}")
    if a.ray_cpus is not None and a.address is not None:
        raise ConfigError("--ray-cpus: only for a local Ray (an existing cluster has its own CPUs)")
    if a.ray_cpus is not None and a.ray_cpus < 1:
        raise ConfigError(f"--ray-cpus: expected an integer >= 1, got {a.ray_cpus}")
    if a.address is not None and a.address != "auto" and not 1 <= int(a.address.rsplit(":", 1)[1]) <= 65535:
        raise ConfigError(f"--address: port out of range in {a.address!r}")
    return a


def methods_of(domain: str, args) -> list[str]:
    """Experiments 1-2: the paper methods, plus the ablations on Mars (supplement Tables 4-5) and,
    with ``--cartpole-ablations``, on CartPole."""
    if (domain == "mars" and not args.no_ablations) or (domain == "cartpole" and args.cartpole_ablations):
        return [*PAPER_METHODS, *ABLATIONS]
    return list(PAPER_METHODS)


# ------------------------------------------------------------------------------------------------
# one domain and seed: data, training, the three experiments


class CurveRecorder:
    """A stand-in TorchRL logger that keeps the training curves in memory: a unit returns them with
    its results (from a Ray worker too) and :func:`log_curves` replays them into the real logger.
    Recording never touches an RNG, so results do not depend on ``--logger``."""

    def __init__(self):
        self.rows: list[tuple[str, int, float]] = []
        self.prefix = ""

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.rows.append((f"{self.prefix}/{name}", int(step or 0), float(value)))


def seed_unit(seed: int) -> None:
    """Every global RNG a unit may touch, seeded from the unit's own seed: a unit's results depend on
    its inputs only, not on which units ran before it in the same process (local backend, or a
    reused Ray worker)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def single_threaded_blas() -> None:
    """numpy's and scipy's BLAS on one thread in this process, whatever ``OMP_NUM_THREADS`` was when
    they loaded: a multi-threaded BLAS sums in another order and changes the last digit of, e.g., the
    reward correlations, so a unit run inside another program (a test, a notebook) that loaded numpy
    first would not match a Ray worker. threadpoolctl where installed; otherwise OpenBLAS's own
    setter, found among the loaded libraries (Linux); elsewhere the environment variable is all."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        pass
    else:
        threadpool_limits(1)
        return
    import ctypes

    try:
        maps = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return
    libs = {line.split()[-1] for line in maps if "openblas" in line.rsplit("/", 1)[-1].lower()}
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for symbol in ("openblas_set_num_threads", "scipy_openblas_set_num_threads",
                       "scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_"):
            setter = getattr(lib, symbol, None)
            if setter is not None:
                setter(1)
                break


def train_method(name: str, net_kwargs: dict, train, *, iterations: int, batch_size: int, seed: int,
                 lr: float = 1e-4, logger=None) -> LearnedModel:
    """One method, trained exactly like every other one (networks, data, iterations, lr, batch, seed)."""
    torch.manual_seed(seed)
    loss = build_loss(name, **net_kwargs)
    buffer = make_replay_buffer(train, batch_size=min(batch_size, len(train)), seed=seed)
    train_offline(loss, buffer, iterations=iterations, lr=lr, progress=False, logger=logger, desc="train")
    return LearnedModel(loss)


def to_records(rows: list[dict], *, domain: str, seed: int, experiment: str, method: str) -> list[dict]:
    """Flatten metric rows (one per demonstration) into ``results.json`` records."""
    demo_key, who_key = ("episode", "demonstrator") if domain == "cartpole" else ("sol", "planner")
    return [{"domain": domain, "seed": seed, "experiment": experiment, "method": method,
             "demonstration": int(r[demo_key]), "demonstrator": int(r[who_key]), "metric": m, "value": float(r[m])}
            for r in rows for m in (*METRICS[domain], *EXTRA[domain])]


def recovery_records(rr: dict, *, domain: str, seed: int, method: str) -> list[dict]:
    out = [{"domain": domain, "seed": seed, "method": method, "demonstrator": int(i), "value": float(v)}
           for i, v in sorted(rr["per_demonstrator"].items())]
    if "task" in rr:
        out.append({"domain": domain, "seed": seed, "method": method, "demonstrator": "task",
                    "value": float(rr["task"])})
    return out


def generate_cartpole(seed: int, args) -> dict:
    from envs.cartpole import generate_demonstrations

    raw = generate_demonstrations(n_train=args.cartpole_train, n_heldout=args.cartpole_heldout, seed=seed,
                                  max_steps=args.cartpole_max_steps)
    return {"train": make_demonstrations(raw["train"], n_actions=2),
            "heldout": make_demonstrations(raw["heldout"], n_actions=2), "initial_state": raw["initial_state"]}


def cartpole_features(*splits) -> tuple[np.ndarray, np.ndarray]:
    """Per episode: mean and standard deviation of each state dimension (8 features), and its
    demonstrator. CartPole has no "path features"; these summarise where and how much the expert
    moves (cart position, velocity, pole angle, angular velocity), which is what tells the
    demonstrators' strategies apart."""
    x, groups = [], []
    for demos in splits:
        obs, episode, who = demos["observation"].numpy(), demos["episode"].numpy(), demos["demonstrator"].numpy()
        for e in np.unique(episode):
            sel = episode == e
            x.append(np.concatenate([obs[sel].mean(0), obs[sel].std(0)]))
            groups.append(int(who[sel][0]))
    return np.stack(x), np.array(groups)


def prepare(domain: str, seed: int, args) -> dict:
    """A unit's data: the demonstrations, the network sizes and input standardisation every method
    shares, the heterogeneity features and (Mars) the sols."""
    if domain == "cartpole":
        data = generate_cartpole(seed, args)
        train, heldout = data["train"], data["heldout"]
        obs = train["observation"]
        data["net"] = dict(n_demonstrators=n_demonstrators(domain, args), obs_dim=4, n_actions=2,
                           obs_loc=obs.mean(0), obs_scale=obs.std(0).clamp_min(1e-3))
        data["features"] = cartpole_features(train, heldout)
        return data
    from envs.mars import generate_demonstrations, generate_sols
    from envs.mars.features import F
    from envs.mars.grid import N_ACTIONS

    sols = generate_sols(args.mars_sols, args.mars_planners, seed)
    raw = generate_demonstrations(sols)
    train = make_demonstrations(raw["train"], n_actions=N_ACTIONS, n_demonstrators=args.mars_planners)
    heldout = make_demonstrations(raw["heldout"], n_actions=N_ACTIONS, n_demonstrators=args.mars_planners)
    obs, feats = train["observation"], train["action_features"].reshape(-1, F)
    net = dict(n_demonstrators=args.mars_planners, obs_dim=9, n_actions=N_ACTIONS, feature_dim=F,
               obs_loc=obs.mean(0), obs_scale=obs.std(0).clamp_min(1e-3),
               feature_loc=feats.mean(0), feature_scale=feats.std(0).clamp_min(1e-3))
    x_train, g_train = mars_eval.path_features(train)
    x_held, g_held = mars_eval.path_features(heldout)
    return {"sols": sols, "train": train, "heldout": heldout, "net": net,
            "features": (np.concatenate([x_train, x_held]), np.concatenate([g_train, g_held]))}


def n_demonstrators(domain: str, args) -> int:
    return 4 if domain == "cartpole" else args.mars_planners  # envs.cartpole's 4 demonstrators


def method_job(domain: str, seed: int, name: str, data: dict, args) -> dict:
    """Train one method; experiments 1-2 and reward recovery. Returns its records, the model (for
    experiment 3) and (Mars) its held-out paths."""
    curves = CurveRecorder()
    curves.prefix = f"{domain}/seed{seed}/{name}"
    train, heldout = data["train"], data["heldout"]
    its, batch = ((args.cartpole_iterations, args.cartpole_batch_size) if domain == "cartpole"
                  else (args.mars_iterations, args.mars_batch_size))
    model = train_method(name, data["net"], train, iterations=its, batch_size=batch, seed=seed, lr=args.lr,
                         logger=curves)
    records, paths = [], {}
    for experiment, split in ((EXP1, train), (EXP2, heldout)):
        if domain == "cartpole":
            rows = cartpole_eval.episode_metrics(model.act, model.log_probs, split, data["initial_state"],
                                                 max_steps=args.cartpole_max_steps, seed=seed)
        else:
            rows = mars_eval.sol_metrics(model.act, model.log_probs, split, data["sols"], seed=seed)
            if experiment == EXP2:
                paths = {int(r["sol"]): r["path"] for r in rows}
        records += to_records(rows, domain=domain, seed=seed, experiment=experiment, method=name)
    evaluation = cartpole_eval if domain == "cartpole" else mars_eval
    recovery = recovery_records(evaluation.reward_recovery(model, heldout, n_demonstrators(domain, args)),
                                domain=domain, seed=seed, method=name)
    return {"records": records, "recovery": recovery, "model": model, "paths": paths, "curves": curves.rows}


def cql_job(domain: str, seed: int, name: str, i: int, data: dict, method: dict | None, args) -> dict:
    """Experiment 3 for one (method, demonstrator): CQL on every training transition relabelled with
    the method's learned reward of demonstrator ``i`` (``method["model"]``, from :func:`method_job`;
    the true reward for ``TRUE_REWARD``, with ``method=None``), rescaled into [-1, 1] with
    ``--cql-reward-scale max``, scored on ``i``'s held-out demonstrations."""
    curves = CurveRecorder()
    who = "demonstrator" if domain == "cartpole" else "planner"
    curves.prefix = f"{domain}/seed{seed}/{name}/{who}{i}"
    train, heldout = data["train"], data["heldout"]
    if name == TRUE_REWARD and domain == "cartpole":
        from envs.cartpole import true_reward

        reward = lambda obs, who, feats: true_reward(obs, i)  # noqa: E731
    elif name == TRUE_REWARD:
        from envs.mars.planners import true_reward

        reward = lambda obs, who, f: true_reward(f, obs, i)  # noqa: E731
    else:
        reward = learned_reward_fn(method["model"], i)
    relabelled = relabel_rewards(train, reward)
    if args.cql_reward_scale == "max":
        from droid_rl.data import scale_rewards  # here: only experiment 3's cache key covers it

        relabelled = scale_rewards(relabelled)
    common = dict(seed=seed, lr=args.cql_lr, cql_weight=args.cql_weight, logger=curves)
    if domain == "cartpole":
        policy = train_cql(relabelled, n_actions=2, iterations=args.cartpole_cql_iterations,
                           batch_size=args.cartpole_batch_size, **common)
        rows = cartpole_eval.episode_metrics(lambda o, w: policy.act(o), lambda o, w: policy.log_probs(o),
                                             heldout, data["initial_state"], demonstrators=[i],
                                             max_steps=args.cartpole_max_steps, seed=seed)
    else:
        from envs.mars.grid import N_ACTIONS

        policy = train_cql(relabelled, n_actions=N_ACTIONS, iterations=args.mars_cql_iterations,
                           batch_size=args.mars_cql_batch_size, **common)
        rows = mars_eval.sol_metrics(lambda s, p, f: policy.act(s, f), lambda s, p, f: policy.log_probs(s, f),
                                     heldout, data["sols"], seed=seed, planners=[i])
    return {"records": to_records(rows, domain=domain, seed=seed, experiment=EXP3, method=name),
            "curves": curves.rows}


# ------------------------------------------------------------------------------------------------
# execution: the sweep's jobs, one after another or as Ray tasks


def units_of(args) -> list[tuple[str, int]]:
    """The sweep's units, in the order their results are gathered: one per (domain, seed). A unit is
    a small graph of jobs: its data, then one job per method (training, experiments 1-2, reward
    recovery), then one job per (paper method or true reward, demonstrator) for experiment 3, which
    needs that method's model."""
    return [(domain, seed) for domain in args.domains for seed in args.seeds]


def runs_experiment3(args) -> bool:
    return not getattr(args, "no_cql", False)  # --no-cql leaves the attribute out unless given


def cql_jobs_of(domain: str, args) -> list[tuple[str, int]]:
    if not runs_experiment3(args):
        return []
    return [(name, i) for name in (*PAPER_METHODS, TRUE_REWARD) for i in range(n_demonstrators(domain, args))]


def run_job(kind: str, domain: str, seed: int, *job_args) -> dict:
    """One job; its result depends on its arguments only. Every global RNG is seeded from the seed,
    torch's threads are set and numpy's BLAS is pinned to one thread before it starts, whichever
    jobs ran before it in the same process (local backend, or a reused Ray worker)."""
    args = job_args[-1]
    torch.set_num_threads(args.threads)
    single_threaded_blas()
    path = cache_path(kind, domain, seed, job_args) if kind != "prepare" else None
    if path is not None and path.exists():
        out = load_job(path, kind, job_args)
        if out is not None:
            return out
    seed_unit(seed)
    t = time.perf_counter()
    job = {"prepare": prepare, "method": method_job, "cql": cql_job}[kind]
    out = job(domain, seed, *job_args)
    out["seconds"] = time.perf_counter() - t
    out["cached"] = False
    if path is not None:
        save_job(path, kind, out)
    return out


# ------------------------------------------------------------------------------------------------
# the job cache (--cache): finished jobs on disk, so that a stopped sweep resumes where it stopped


# The code a cached job's result can depend on. In this file: the module-level statements (imports,
# constants) and these functions (tests/test_benchmark.py traces the jobs of a tiny sweep and checks
# that they call nothing else here). In the library: every module, except that a method job does not
# depend on the modules only Experiment 3 uses (the same test checks that it calls nothing in them),
# so a change to the downstream CQL leaves the trained methods in the cache.
JOB_FUNCTIONS = {"method": ("run_job", "cache_path", "job_settings", "config_of", "load_job", "save_job",
                            "seed_unit", "single_threaded_blas", "prepare", "generate_cartpole",
                            "cartpole_features", "n_demonstrators", "CurveRecorder", "method_job",
                            "train_method", "to_records", "recovery_records")}
JOB_FUNCTIONS["cql"] = (*JOB_FUNCTIONS["method"], "cql_job")
EXPERIMENT3_MODULES = ("droid_rl/downstream.py", "droid_rl/data/relabel.py", "droid_rl/objectives/cql.py",
                       "droid_rl/modules/distributional.py")


def code_fingerprints() -> dict[str, str]:
    """Per job kind, the SHA-256 of the code its result may depend on besides its settings (see
    ``JOB_FUNCTIONS``), and of the numerical libraries' versions. Code in this file is hashed by its
    syntax tree, so comments and layout do not count; library modules by their bytes. An edit to that
    code starts fresh cache entries for the kinds it concerns instead of mixing two versions."""
    import ast

    import scipy
    import tensordict
    import torchrl

    import droid_rl

    versions = "".join(f"{lib.__name__}={lib.__version__}\n" for lib in (torch, np, scipy, tensordict, torchrl))
    tree = ast.parse(Path(__file__).read_text())
    defs = {node.name: node for node in tree.body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
    top = [node for node in tree.body if not isinstance(node, (ast.FunctionDef, ast.ClassDef))]
    roots = [Path(droid_rl.__file__).parent, Path(envs.__file__).parent]
    modules = {f.relative_to(root.parent).as_posix(): f.read_bytes()
               for root in roots for f in sorted(root.rglob("*.py"))}
    out = {}
    for kind, names in JOB_FUNCTIONS.items():
        h = hashlib.sha256(versions.encode())
        for node in [*top, *(defs[name] for name in names)]:
            h.update(ast.dump(node).encode() + b"\0")
        for name, source in modules.items():
            if not (kind == "method" and name in EXPERIMENT3_MODULES):
                h.update(name.encode() + b"\0" + source + b"\0")
        out[kind] = h.hexdigest()
    return out


def job_settings(kind: str, domain: str, args) -> dict:
    """The settings a ``kind`` job of ``domain`` depends on: :func:`config_of` without the sweep's
    extent (domains, seeds, which presets run), the statistics' permutations, the other domain's
    sizes and, for a method, the downstream CQL's (a rerun with other CQL settings reuses the
    trained methods)."""
    other = "mars_" if domain == "cartpole" else "cartpole_"
    extent = ("domains", "seeds", "no_ablations", "cartpole_ablations", "permutations")  # not in any job
    return {k: v for k, v in config_of(args).items()
            if k not in extent and not k.startswith(other) and not (kind == "method" and "cql" in k)}


def cache_path(kind: str, domain: str, seed: int, job_args: tuple) -> Path | None:
    """``CACHE/<domain>/seed<seed>/<kind>-<method>[-<demonstrator>]-<key>.pt``, or ``None`` without
    ``--cache``. The key hashes the job, its settings and its kind's :func:`code_fingerprints` (taken
    once, by :func:`parse_args`, so that Ray workers elsewhere need not see this file)."""
    args = job_args[-1]
    if args.cache is None:
        return None
    name = job_args[0]
    who = [job_args[1]] if kind == "cql" else []
    job = {"kind": kind, "domain": domain, "seed": seed, "name": name, "demonstrator": who,
           "settings": job_settings(kind, domain, args), "code": args.code[kind]}
    key = hashlib.sha256(json.dumps(job, sort_keys=True, default=str).encode()).hexdigest()[:20]
    label = "-".join([kind, name, *map(str, who), key])
    return args.cache / domain / f"seed{seed}" / f"{label}.pt"


def save_job(path: Path, kind: str, out: dict) -> None:
    """Write a finished job atomically (a droid-rl checkpoint file: checksummed, plain data, loaded
    without pickled code). A method's model is kept as its loss's state dict."""
    keep = {k: v for k, v in out.items() if k != "model"}
    if kind == "method":
        keep["model_state"] = dict(out["model"].loss.state_dict())
    save_checkpoint(path, {"job": keep})


def load_job(path: Path, kind: str, job_args: tuple) -> dict | None:
    """A cached job's result, or ``None`` (with a warning) when the file is damaged, so the job runs
    again and replaces it. A method's model is rebuilt from its preset and the unit's network sizes."""
    try:
        out = load_checkpoint(path)["job"]
        if kind == "method":
            name, data = job_args[0], job_args[1]
            loss = build_loss(name, **data["net"])
            loss.load_state_dict(out.pop("model_state"))
            out["model"] = LearnedModel(loss)
    except (CheckpointError, KeyError, RuntimeError) as err:
        warnings.warn(f"--cache: ignoring the damaged entry {path} ({err}); running the job again",
                      CacheWarning, stacklevel=2)
        return None
    out["curves"] = [tuple(c) for c in out["curves"]]
    out["cached"] = True
    return out


class CacheWarning(UserWarning):
    """A ``--cache`` entry could not be read and its job (or unit) runs again."""


# Finished units (--cache): beside its jobs' files, each (domain, seed) unit's output is kept as one
# small gzipped JSON file. A unit read back needs none of its jobs, so these files alone (git ignores the
# .pt job files) let a later run, on another day or machine, pool seeds that ran apart into one
# report: docs/protocol.md, "Running the protocol in pieces".


def unit_path(domain: str, seed: int, args) -> Path | None:
    """``CACHE/<domain>/seed<seed>/unit-<key>.json.gz``, or ``None`` without ``--cache``. The key hashes
    what the unit's output depends on: its settings (:func:`job_settings`, experiment 3's included),
    which methods and downstream runs it has, and the code fingerprints of both job kinds."""
    if args.cache is None:
        return None
    unit = {"domain": domain, "seed": seed, "settings": job_settings("cql", domain, args),
            "methods": methods_of(domain, args), "cql_jobs": cql_jobs_of(domain, args), "code": args.code}
    key = hashlib.sha256(json.dumps(unit, sort_keys=True, default=str).encode()).hexdigest()[:20]
    return args.cache / domain / f"seed{seed}" / f"unit-{key}.json.gz"


def save_unit(path: Path, output: dict) -> None:
    """Write a unit's output (:func:`assemble`) as gzipped JSON, atomically: everything the results,
    report and figures use (the feature arrays keep their dtype), but not the training curves, which
    run to megabytes at full size and only feed ``--logger``."""
    import gzip

    from droid_rl.checkpoint import atomic_write_bytes

    plain = {k: v for k, v in output.items() if k not in ("features", "cached_jobs", "curves")}
    plain["features"] = [{"dtype": str(a.dtype), "shape": list(a.shape), "data": a.ravel().tolist()}
                         for a in output["features"]]
    body = json.dumps({"format": "droid-rl benchmark unit 1", "unit": plain}).encode()
    atomic_write_bytes(path, gzip.compress(body, mtime=0))


def load_unit(path: Path) -> dict | None:
    """A finished unit's output (with no training curves), or ``None`` (with a warning) when the file
    is damaged, so the unit's jobs run (or are read from their own cache files) again and the file
    is replaced."""
    import gzip
    import zlib

    try:
        doc = json.loads(gzip.decompress(path.read_bytes()).decode("utf-8"))
        if doc.get("format") != "droid-rl benchmark unit 1":
            raise ValueError(f"format {doc.get('format')!r}, expected 'droid-rl benchmark unit 1'")
        out = doc["unit"]
        out["features"] = tuple(np.asarray(f["data"], dtype=f["dtype"]).reshape(f["shape"]) for f in out["features"])
        out["curves"], out["cached_jobs"] = [], out["jobs"]
    except (OSError, EOFError, zlib.error, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as err:
        warnings.warn(f"--cache: ignoring the damaged unit file {path} ({type(err).__name__}: {err}); "
                      "running the unit again", CacheWarning, stacklevel=2)
        return None
    return out


def assemble(domain: str, args, data: dict, methods: list[dict], cqls: list[dict]) -> dict:
    """A unit's output from its jobs' results, in a fixed order: the methods' records, then
    experiment 3's. ``seconds`` adds up the jobs' run times."""
    jobs = [*methods, *cqls]
    output = {"records": [r for out in jobs for r in out["records"]],
              "recovery": [r for out in methods for r in out["recovery"]],
              "features": data["features"], "curves": [c for out in jobs for c in out["curves"]],
              "seconds": data["seconds"] + sum(out["seconds"] for out in jobs),
              "cached_jobs": sum(out["cached"] for out in jobs), "jobs": len(jobs),
              "stage_seconds": {"data": data["seconds"], "methods": sum(out["seconds"] for out in methods),
                                "downstream CQL": sum(out["seconds"] for out in cqls)}}
    if domain == "mars":  # what sol_figures draws: the first held-out sol, as plain data
        sol_id, demo = sorted(mars_eval.demonstrated_paths(data["heldout"]).items())[0]
        paths = {name: out["paths"][sol_id] for name, out in zip(methods_of(domain, args), methods)}
        output["sol_figure"] = {"sol": sol_id, "planner": demo["planner"], "waypoints": demo["waypoints"].tolist(),
                                "paths": paths}
    return output


def run_unit(domain: str, seed: int, args) -> dict:
    """One (domain, seed) unit, its jobs one after another in this process."""
    names = methods_of(domain, args)
    data = run_job("prepare", domain, seed, args)
    methods = [run_job("method", domain, seed, name, data, args)
               for name in tqdm(names, desc=f"{domain} seed {seed}: methods", disable=args.no_progress)]
    method_of = dict(zip(names, methods))
    jobs = cql_jobs_of(domain, args)
    cqls = [run_job("cql", domain, seed, name, i, data, method_of.get(name), args)
            for name, i in tqdm(jobs, desc=f"{domain} seed {seed}: downstream CQL", disable=args.no_progress)]
    return assemble(domain, args, data, methods, cqls)


def run_local(units, args) -> list[dict]:
    return [run_unit(domain, seed, args) for domain, seed in units]


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast on a ``host:port`` where nothing listens (Ray itself retries for minutes)."""
    import socket

    host, port = address.removeprefix("ray://").rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConfigError(f"--address {address!r}: no Ray head node answers there ({err}); start one with "
                          "'ray start --head' (docs/scale_out.md) or check the host and port") from err


def run_ray(units, args) -> list[dict]:
    """Every job of every unit as a Ray task (1 CPU each) on a local Ray or the cluster at
    ``--address``; ``ray.get`` returns the results in submission order and :func:`assemble` builds
    each unit's output as :func:`run_unit` does, so the report is built exactly as locally."""
    try:
        import ray
    except ImportError as err:
        raise ConfigError("--backend ray: Ray is not installed; install the ray extra: "
                          "pip install 'droid-rl[ray]' (or pip install 'ray>=2.9')") from err
    import logging

    started_here = not ray.is_initialized()
    if started_here and args.address not in (None, "auto"):
        check_reachable(args.address)
    if started_here:
        # the workers read OMP_NUM_THREADS when torch / scikit-bio load, as this process did above
        runtime_env = {"env_vars": {"OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}}
        common = dict(logging_level=logging.WARNING, log_to_driver=False, runtime_env=runtime_env)
        try:
            if args.address is None:
                ray.init(num_cpus=args.ray_cpus or os.cpu_count() or 1, include_dashboard=False, **common)
            else:
                ray.init(address=args.address, **common)
        except Exception as err:  # ConnectionError, RuntimeError, ValueError: Ray's own wording follows
            where = f"the Ray cluster at --address {args.address!r}" if args.address else "a local Ray"
            raise ConfigError(f"--backend ray: could not start or join {where} "
                              f"({type(err).__name__}: {err})") from err
    try:
        module = sys.modules.get(__name__)
        if module is not None and __name__ != "__main__":
            # the recipe is no installed module: ship its functions to the workers by value
            ray.cloudpickle.register_pickle_by_value(module)
        task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        # every job of every unit is submitted at once; a job waits only for the results it takes
        # (its unit's data and, for experiment 3, its method's model), so Ray runs whatever is ready
        submitted = []
        for domain, seed in units:
            data = task.remote("prepare", domain, seed, args)
            names = methods_of(domain, args)
            methods = [task.remote("method", domain, seed, name, data, args) for name in names]
            method_of = dict(zip(names, methods))
            cqls = [task.remote("cql", domain, seed, name, i, data, method_of.get(name), args)
                    for name, i in cql_jobs_of(domain, args)]
            submitted.append((domain, data, methods, cqls))
        return [assemble(domain, args, ray.get(data), ray.get(methods), ray.get(cqls))
                for domain, data, methods, cqls in submitted]
    finally:
        if started_here:
            ray.shutdown()


# ------------------------------------------------------------------------------------------------
# tracking: training curves (csv / wandb), and for wandb the metrics, the report tables and figures


def make_tracker(args):
    """The ``--logger`` (``droid_rl.training.make_logger``), made before the sweep so that a missing
    wandb fails fast; ``None`` for ``--logger none``."""
    if args.logger == "none":
        return None
    log_dir = args.out / ("wandb" if args.logger == "wandb" else "logs")
    if args.logger == "wandb":
        os.environ.setdefault("WANDB_SILENT", "true")  # no run summary of every key on the console
    logger = make_logger(args.logger, log_dir=log_dir, exp_name="benchmark")
    if args.logger == "wandb":
        logger.log_hparams(json.loads(json.dumps(config_of(args), default=str)))
    return logger


def log_curves(logger, runs: dict) -> int:
    """Replay the units' training curves into the logger (``domain/seed/method[/demonstrator]/...``)."""
    n = 0
    for domain_runs in runs.values():
        for run in domain_runs:
            for name, step, value in run["curves"]:
                logger.log_scalar(name, value, step=step)
                n += 1
    return n


def metric_means(records: list[dict]) -> list[tuple]:
    """(domain, experiment, method, metric, mean, s.e.m., n) over every seed and demonstration."""
    cells: dict[tuple, list[float]] = {}
    for r in records:
        cells.setdefault((r["domain"], r["experiment"], r["method"], r["metric"]), []).append(r["value"])
    out = []
    for key, values in cells.items():
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        sem = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
        out.append((*key, float(v.mean()) if len(v) else float("nan"), sem, int(len(v))))
    return out


def comparison_rows(stats: dict) -> list[tuple]:
    """The report's DROID-vs tables as rows: Friedman and Nemenyi per domain, kind, experiment, metric."""
    rows = []
    for domain, st in stats.items():
        for kind in ("paper", "ablation"):
            for experiment, comps in st[kind].items():
                for metric, c in comps.items():
                    for baseline, post in c.posthoc.items():
                        rows.append((domain, kind, experiment, metric, baseline, float(c.friedman.statistic),
                                     float(c.friedman.p_value), bool(c.friedman.significant),
                                     float(post.statistic), float(post.p_value), bool(post.significant),
                                     verdict(c, baseline)))
    return rows


def log_wandb_summary(logger, results: dict, stats: dict, report: str, figures: list[Path], out: Path) -> None:
    """The final metrics (run summary + a table), the report tables (tables + the report as HTML)
    and the figures (images) of a ``--logger wandb`` run; then the run is finished."""
    import html

    import wandb

    run = logger.experiment
    means = metric_means(results["records"])
    for domain, experiment, method, metric, mean, _, _ in means:
        run.summary[f"final/{domain}/{experiment}/{method}/{metric}"] = mean
    for r in results["reward_recovery"]:
        run.summary[f"reward_recovery/{r['domain']}/seed{r['seed']}/{r['method']}/{r['demonstrator']}"] = r["value"]
    payload = {
        "tables/metric_means": wandb.Table(
            columns=["domain", "experiment", "method", "metric", "mean", "sem", "n"], data=[list(m) for m in means]),
        "tables/comparisons": wandb.Table(
            columns=["domain", "kind", "experiment", "metric", "versus", "friedman_chi2", "friedman_p",
                     "friedman_significant", "nemenyi_statistic", "nemenyi_p", "nemenyi_significant", "verdict"],
            data=[list(r) for r in comparison_rows(stats)]),
        "report": wandb.Html(f"<pre>{html.escape(report)}</pre>"),
        **{f"figures/{Path(f).stem}": wandb.Image(str(f)) for f in figures},
    }
    run.log(payload)
    for name in ("report.md", "results.json", "tables.tex"):
        run.save(str(out / name), base_path=str(out), policy="now")
    run.finish()


# ------------------------------------------------------------------------------------------------
# statistics


def block_table(records: list[dict], domain: str, experiment: str, metric: str, methods: list[str]):
    """``[n_blocks, n_methods]`` table of one metric, a block per ``(seed, demonstration)`` that every
    method has a finite value for; the number of blocks dropped for a non-finite value."""
    cell = {(r["seed"], r["demonstration"], r["method"]): r["value"] for r in records
            if r["domain"] == domain and r["experiment"] == experiment and r["metric"] == metric}
    blocks = sorted({(s, d) for s, d, _ in cell})
    rows = [[cell.get((s, d, m), np.nan) for m in methods] for s, d in blocks]
    table = np.asarray(rows, dtype=float).reshape(len(blocks), len(methods))
    keep = np.isfinite(table).all(axis=1)
    return table[keep], int((~keep).sum())


def compare(records, domain: str, experiment: str, methods: list[str]) -> tuple[dict, dict, list[str]]:
    """Friedman + Nemenyi (DROID vs each other method) per metric of one experiment.

    Returns ``(comparisons, tables, notes)``: metric -> MetricComparison (a metric whose test is
    undefined — fewer than 3 blocks, or every block tied — is left out and explained in ``notes``),
    metric -> its block table, and the notes.
    """
    comparisons, tables, notes = {}, {}, []
    for metric in METRICS[domain]:
        table, dropped = block_table(records, domain, experiment, metric, methods)
        tables[metric] = table
        if dropped:
            notes.append(f"{METRIC_LABEL[metric]}: {dropped} block(s) with a non-finite value left out")
        try:
            comparisons[metric] = compare_methods(table, [LABEL[m] for m in methods], reference=LABEL[REFERENCE],
                                                  higher_is_better=HIGHER_IS_BETTER[domain][metric])
        except DroidInputError as err:
            notes.append(f"{METRIC_LABEL[metric]}: not tested ({err})")
    return comparisons, tables, notes


def verdict(comparison, baseline_label: str) -> str:
    """'win' / 'tie' / 'loss' of DROID against one baseline: significant post-hoc test after a
    significant Friedman test, in DROID's favour or not; everything else is a tie."""
    post = comparison.posthoc[baseline_label]
    if not (comparison.friedman.significant and post.significant):
        return "tie"
    return "win" if post.statistic > 0 else "loss"


def assumption_rows(tables: dict, methods: list[str]) -> list[dict]:
    """Shapiro-Wilk per method sample and Levene across methods, for each metric's block table."""
    out = []
    for metric, table in tables.items():
        if len(table) < 3:
            continue
        shapiro = []
        for j in range(table.shape[1]):
            try:
                shapiro.append(normality(table[:, j]))
            except DroidInputError:  # a constant sample: Shapiro-Wilk is undefined
                pass
        try:
            levene = homoscedasticity(list(table.T))
        except DroidInputError:
            levene = None
        out.append({"metric": metric, "n_samples": len(shapiro),
                    "non_normal": sum(c.rejected for c in shapiro),
                    "min_shapiro_p": min((c.p_value for c in shapiro), default=float("nan")),
                    "levene_p": levene.p_value if levene else float("nan"),
                    "levene_rejected": bool(levene and levene.rejected)})
    return out


def experiments_of(args) -> list[str]:
    """The experiments a sweep runs: all three, or experiments 1-2 with ``--no-cql``."""
    return list(EXPERIMENTS) if runs_experiment3(args) else [EXP1, EXP2]


def analyse(domain: str, runs: list[dict], args) -> dict:
    """Every statistic of one domain, from the pooled records of its seeds."""
    records = [r for run in runs for r in run["records"]]
    paper = list(PAPER_METHODS)
    out = {"paper": {}, "ablation": {}, "tables": {}, "notes": [], "assumptions": {}}
    for experiment in experiments_of(args):
        comps, tables, notes = compare(records, domain, experiment, paper)
        out["paper"][experiment], out["tables"][(experiment, "paper")] = comps, tables
        out["notes"] += [f"{EXPERIMENTS[experiment]}: {n}" for n in notes]
        out["assumptions"][experiment] = assumption_rows(tables, paper)
    ablations = [m for m in methods_of(domain, args) if m not in PAPER_METHODS]
    if ablations:
        for experiment in (EXP1, EXP2):
            comps, tables, notes = compare(records, domain, experiment, [*ablations, REFERENCE])
            out["ablation"][experiment], out["tables"][(experiment, "ablation")] = comps, tables
            out["notes"] += [f"ablations, {EXPERIMENTS[experiment]}: {n}" for n in notes]
    x = np.concatenate([run["features"][0] for run in runs])
    groups = np.concatenate([run["features"][1] for run in runs])
    out["heterogeneity"] = permanova_pairwise(x, groups, permutations=args.permutations, seed=args.seeds[0])
    out["records"] = records
    return out


# ------------------------------------------------------------------------------------------------
# figures


def bar_chart(stats: dict, domain: str, kind: str, methods: list[str], experiments: list[str], path: Path) -> None:
    """Mean ± s.e.m. over blocks of each metric per method (supplement Figures 1-2); a star over each
    method whose Nemenyi test against DROID is significant (after a significant Friedman test)."""
    metrics = METRICS[domain]
    fig, axes = plt.subplots(len(experiments), len(metrics), figsize=(3.2 * len(metrics), 2.8 * len(experiments)),
                             squeeze=False)
    colours = ["tab:red" if m == REFERENCE else "tab:grey" if m.startswith("ablation") else "tab:blue" for m in methods]
    for row, experiment in enumerate(experiments):
        comps, tables = stats[kind][experiment], stats["tables"][(experiment, kind)]
        for col, metric in enumerate(metrics):
            ax, table = axes[row, col], tables[metric]
            if len(table) == 0:
                ax.set_axis_off()
                continue
            mean = table.mean(0)
            sem = table.std(0, ddof=1) / np.sqrt(len(table)) if len(table) > 1 else np.zeros(len(methods))
            xs = np.arange(len(methods))
            ax.bar(xs, mean, yerr=sem, color=colours, capsize=3)
            comp = comps.get(metric)
            lo, hi = ax.get_ylim()
            ax.set_ylim(lo, hi + 0.15 * (hi - lo))  # headroom for the stars, above positive and negative bars
            for j, m in enumerate(methods):
                if comp is not None and m != REFERENCE and verdict(comp, LABEL[m]) != "tie":
                    ax.annotate("*", (j, 0.99), xycoords=("data", "axes fraction"), ha="center", va="top",
                                fontsize=14)
            ax.set_xticks(xs, [LABEL[m] for m in methods], rotation=60, ha="right", fontsize=7)
            arrow = "↑" if HIGHER_IS_BETTER[domain][metric] else "↓"
            ax.set_title(f"{METRIC_LABEL[metric]} {arrow}", fontsize=9)
            if col == 0:
                ax.set_ylabel(EXPERIMENTS[experiment], fontsize=8)
    fig.suptitle(f"{DOMAIN_LABEL[domain]}: mean ± s.e.m. over (seed, demonstration); "
                 f"* = significantly different from DROID (Friedman + Nemenyi, α = 0.05)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def heterogeneity_figure(result, domain: str, path: Path) -> None:
    """Heat map of the Holm-adjusted pairwise PERMANOVA p-values between demonstrators."""
    p = result.p_adjusted.to_numpy()
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * len(p), 0.6 + 0.6 * len(p)))
    im = ax.imshow(p, vmin=0, vmax=1, cmap="viridis_r")
    for i in range(len(p)):
        for j in range(len(p)):
            if i != j:
                ax.text(j, i, f"{p[i, j]:.3f}" + ("*" if p[i, j] < result.alpha else ""), ha="center",
                        va="center", fontsize=7, color="white" if p[i, j] < 0.5 else "black")
    who = "planner" if domain == "mars" else "demonstrator"
    ax.set_xticks(range(len(p)), result.labels)
    ax.set_yticks(range(len(p)), result.labels)
    ax.set_xlabel(who)
    ax.set_ylabel(who)
    ax.set_title(f"{DOMAIN_LABEL[domain]}: PERMANOVA p (Holm); * < {result.alpha:g}", fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def sol_figures(sol_figure: dict, seed: int, figures: Path, args) -> list[Path]:
    """The first held-out sol with the planner's path and every method's (experiment 2) path:
    the paper methods in one figure, DROID and the ablations in another. ``sol_figure`` is the
    unit's plain-data summary (:func:`assemble`); the terrain is regenerated from the seed."""
    from envs.mars import generate_sols
    from envs.mars.grid import build_grid
    from envs.mars.render import render_paths

    sol_id = sol_figure["sol"]
    terrain = generate_sols(args.mars_sols, args.mars_planners, seed).terrain(sol_id)
    grid = build_grid(terrain)
    groups = {"mars_sol.png": [m for m in PAPER_METHODS if m in sol_figure["paths"]],
              "mars_sol_ablations.png": [m for m in (REFERENCE, *ABLATIONS[:4]) if m in sol_figure["paths"]],
              "mars_sol_ablations_5_6.png": [m for m in (REFERENCE, *ABLATIONS[4:]) if m in sol_figure["paths"]]}
    written = []
    for filename, names in groups.items():
        if filename != "mars_sol.png" and len(names) < 2:
            continue  # no ablations were run
        # render_paths has six distinct colours: the expert plus at most five methods per figure
        paths = {"planner (expert)": sol_figure["waypoints"], **{LABEL[m]: sol_figure["paths"][m] for m in names}}
        written.append(render_paths(terrain, grid, paths, figures / filename,
                                    title=f"seed {seed}, held-out sol {sol_id} (planner {sol_figure['planner']})"))
    return written


# ------------------------------------------------------------------------------------------------
# report


def fmt(x: float, d: int = 3) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.{d}f}"


def num(x: float) -> str:
    """Three decimals, or four significant digits for large values (CartPole KL can reach 1e5)."""
    return f"{x:.3f}" if abs(x) < 1000 else f"{x:.4g}"


def means_table(stats: dict, domain: str, experiment: str, kind: str, methods: list[str]) -> list[str]:
    """Mean ± s.e.m. per method and metric (best mean in bold), like supplement Tables 4-5."""
    tables = stats["tables"][(experiment, kind)]
    head = "| Method | " + " | ".join(f"{METRIC_LABEL[m]} {'↑' if HIGHER_IS_BETTER[domain][m] else '↓'}"
                                       for m in METRICS[domain]) + " |"
    lines = [head, "|:---|" + "---:|" * len(METRICS[domain])]
    cells = {}
    for metric in METRICS[domain]:
        t = tables[metric]
        if len(t) == 0:
            continue
        mean = t.mean(0)
        sem = t.std(0, ddof=1) / np.sqrt(len(t)) if len(t) > 1 else np.zeros(len(methods))
        best = int(np.argmax(mean) if HIGHER_IS_BETTER[domain][metric] else np.argmin(mean))
        for j in range(len(methods)):
            text = f"{num(mean[j])} ± {num(sem[j])}"
            cells[(j, metric)] = f"**{text}**" if j == best else text
    for j, m in enumerate(methods):
        lines.append(f"| {LABEL[m]} | " + " | ".join(cells.get((j, metric), "—") for metric in METRICS[domain]) + " |")
    return lines


def summary_lines(domain: str, stats: dict) -> list[str]:
    """The plain-words summary of one domain, generated from the tests: a win / tie / loss grid and
    the list of every significant win and loss."""
    het = stats["heterogeneity"]
    n_pairs = len(het.labels) * (len(het.labels) - 1) // 2
    n_sig = int(np.triu(het.significant.to_numpy(), 1).sum())
    who = "planner" if domain == "mars" else "demonstrator"
    lines = [f"**{DOMAIN_LABEL[domain]}.** Heterogeneity: {n_sig} of {n_pairs} {who} pairs differ significantly "
             "(pairwise PERMANOVA, Holm)" + (" — the demonstrators are heterogeneous." if n_sig else
                                             " — no evidence here that the demonstrators differ."), "",
             "| Experiment | DROID vs | " + " | ".join(METRIC_LABEL[m] for m in METRICS[domain]) + " |",
             "|:---|:---|" + ":---:|" * len(METRICS[domain])]
    total, wins, losses = {"win": 0, "tie": 0, "loss": 0}, [], []
    for kind, methods, experiments in (("paper", PAPER_METHODS, list(EXPERIMENTS)), ("ablation", ABLATIONS, [EXP1, EXP2])):
        for experiment in experiments:
            comps = stats[kind].get(experiment)
            if not comps:
                continue
            for m in (m for m in methods if m != REFERENCE):
                cells = []
                for metric in METRICS[domain]:
                    if metric not in comps:
                        cells.append("—")
                        continue
                    v = verdict(comps[metric], LABEL[m])
                    total[v] += 1
                    where = f"{METRIC_LABEL[metric]} ({EXPERIMENTS[experiment]}, vs {LABEL[m]})"
                    (wins if v == "win" else losses if v == "loss" else []).append(where)
                    cells.append({"win": "win", "tie": "tie", "loss": "**loss**"}[v])
                lines.append(f"| {EXPERIMENTS[experiment]} | {LABEL[m]} | " + " | ".join(cells) + " |")
    lines += ["", f"DROID wins {total['win']}, ties {total['tie']} and loses {total['loss']} of {sum(total.values())} "
              "comparisons (win / loss: significant Nemenyi test after a significant Friedman test, in DROID's "
              "favour / against it; tie: either test not significant)."]
    lines.append("Significantly better: " + ("; ".join(wins) if wins else "nowhere") + ".")
    lines.append("Significantly worse: " + ("; ".join(losses) if losses else "nowhere") + ".")
    if n_sig and total["win"] <= total["loss"]:
        lines.append("DROID does not beat the other methods here although the demonstrators are heterogeneous; "
                     "docs/protocol.md discusses what limits this run.")
    return lines + [""]


def render_report(domains_stats: dict, recovery: list[dict], args, seconds: dict, figures: list[str],
                  cached: int = 0) -> str:
    # a domain's job time is stored with each job, so it can far exceed this run's wall time when the
    # jobs were read back; the two are stated apart so that the line does not read as a contradiction
    domains = [k for k in seconds if k in args.domains]
    stages = [k for k in seconds if k not in domains and k != "total"]
    reused = (f" {cached} jobs were read from the cache; their times are those measured when they ran."
              if cached else "")
    lines = ["# DROID benchmark: the paper's protocol", "",
             f"Mode: {mode_of(args)}; seeds {args.seeds}. "
             f"This run: {seconds['total']:.0f} s wall time ({', '.join(f'{k} {seconds[k]:.0f} s' for k in stages)}). "
             f"Job time: {', '.join(f'{k} {seconds[k]:.0f} s' for k in domains)}." + reused,
             "", "Sizes: " + ", ".join(f"`{k}={v}`" for k, v in config_of(args).items() if k not in ("quick", "seeds")), "",
             "Blocks are (seed, demonstration) pairs: the seeds' demonstrations are pooled into one Friedman "
             "test per experiment and metric. "
             + ("Experiment 3 scores, for each held-out demonstration, the CQL policy trained on its own "
                "demonstrator's learned reward." if runs_experiment3(args) else "Experiment 3 was not run (--no-cql)."),
             ""]
    summary = ["## Summary (generated from the tests, α = 0.05)", ""]
    for domain, stats in domains_stats.items():
        summary += summary_lines(domain, stats)
    lines += summary

    for domain, stats in domains_stats.items():
        lines += [f"## {DOMAIN_LABEL[domain]}", ""]
        paper_results = {f"{EXPERIMENTS[e]}": stats["paper"][e] for e in experiments_of(args) if stats["paper"][e]}
        if paper_results:
            lines += [apa_table({k: {METRIC_LABEL[m]: c for m, c in v.items()} for k, v in paper_results.items()},
                                title=f"{DOMAIN_LABEL[domain]}: DROID vs baselines (cf. supplement Tables 2-3)"), ""]
        for experiment in experiments_of(args):
            lines += [f"Means ± s.e.m., {EXPERIMENTS[experiment]}:", ""]
            lines += means_table(stats, domain, experiment, "paper", list(PAPER_METHODS)) + [""]
        exp3 = [r for r in stats["records"] if r["experiment"] == EXP3 and r["method"] == TRUE_REWARD]
        if exp3:
            lines += ["Reference (not tested): CQL on the *true* reward of each demonstrator, held-out: "
                      + ", ".join(f"{METRIC_LABEL[m]} {np.mean([r['value'] for r in exp3 if r['metric'] == m]):.3f}"
                                  for m in METRICS[domain]) + ".", ""]
        if stats["ablation"]:
            methods = [*ABLATIONS, REFERENCE]
            lines += [apa_table({EXPERIMENTS[e]: {METRIC_LABEL[m]: c for m, c in v.items()}
                                 for e, v in stats["ablation"].items() if v},
                                title=f"{DOMAIN_LABEL[domain]}: DROID vs ablations (cf. supplement Tables 4-5)",
                                first_column="Ablation"), ""]
            for experiment in (EXP1, EXP2):
                lines += [f"Ablation means ± s.e.m., {EXPERIMENTS[experiment]} (bold: best; cf. Tables 4-5):", ""]
                lines += means_table(stats, domain, experiment, "ablation", methods) + [""]
        if stats["notes"]:
            lines += ["Notes: " + "; ".join(stats["notes"]) + ".", ""]

        lines += [f"### Assumption checks ({DOMAIN_LABEL[domain]}, paper methods)", "",
                  "| Experiment | Metric | Shapiro–Wilk: non-normal samples | min p | Levene p |",
                  "|:---|:---|---:|---:|---:|"]
        n_tests = n_nonnormal = n_lev = n_lev_rej = 0
        for experiment, rows in stats["assumptions"].items():
            for r in rows:
                n_tests += r["n_samples"]
                n_nonnormal += r["non_normal"]
                n_lev += int(np.isfinite(r["levene_p"]))
                n_lev_rej += int(r["levene_rejected"])
                lines.append(f"| {EXPERIMENTS[experiment]} | {METRIC_LABEL[r['metric']]} | "
                             f"{r['non_normal']} / {r['n_samples']} | {fmt(r['min_shapiro_p'], 4)} | "
                             f"{fmt(r['levene_p'], 4)} |")
        lines += ["", f"Shapiro–Wilk rejects normality for {n_nonnormal} of {n_tests} method samples and Levene "
                  f"rejects equal variances for {n_lev_rej} of {n_lev} metric families"
                  + (": the parametric ANOVA assumptions do not hold throughout, hence the non-parametric "
                     "Friedman test (supplement §3)." if n_nonnormal + n_lev_rej else
                     ": no violation detected at this size; the non-parametric tests remain valid."), ""]

        het = stats["heterogeneity"]
        who = "planner" if domain == "mars" else "demonstrator"
        feats = ("path features (the 13 features of the chosen midpoint and of the chosen end waypoint)"
                 if domain == "mars" else "per-episode mean and standard deviation of each state dimension")
        lines += [f"### Heterogeneity ({DOMAIN_LABEL[domain]})", "",
                  f"Pairwise PERMANOVA ({het.permutations} permutations, Euclidean distance on standardised {feats}) "
                  f"between {who}s over every demonstration of every seed; Holm-adjusted p-values (* < {het.alpha:g}).", "",
                  f"| {who} | " + " | ".join(het.labels) + " |", "|---|" + "---:|" * len(het.labels)]
        p = het.p_adjusted.to_numpy()
        for i, a in enumerate(het.labels):
            lines.append(f"| {a} | " + " | ".join("—" if i == j else f"{p[i, j]:.3f}" + ("*" if p[i, j] < het.alpha else "")
                                                for j in range(len(het.labels))) + " |")
        lines.append("")

        lines += [f"### Reward recovery ({DOMAIN_LABEL[domain]})", "",
                  "Pearson r between learned (posterior mean) and true rewards at every action of the held-out "
                  "states; mean over seeds (± s.d. over seeds where there are several).", "",
                  f"| Method | mean over {who}s | task part |", "|:---|---:|---:|"]
        for m in methods_of(domain, args):
            rows = [r for r in recovery if r["domain"] == domain and r["method"] == m]
            per_seed = [np.nanmean([r["value"] for r in rows if r["seed"] == s and r["demonstrator"] != "task"])
                        for s in args.seeds]
            task = [r["value"] for r in rows if r["demonstrator"] == "task"]
            spread = f" ± {np.std(per_seed, ddof=1):.3f}" if len(per_seed) > 1 else ""
            lines.append(f"| {LABEL[m]} | {fmt(float(np.mean(per_seed)))}{spread} | "
                         f"{fmt(float(np.nanmean(task))) if task else 'n/a'} |")
        lines.append("")

    lines += ["## Figures", ""] + [f"![{Path(f).stem}](figures/{Path(f).name})" for f in figures] + [""]
    return "\n".join(lines)


def mode_of(args) -> str:
    """"quick" or "full", and which sizes were overridden (a report must not pass for another size)."""
    base = config_of(parse_args(["--quick"] if args.quick else []))
    changed = [k for k, v in config_of(args).items() if k not in ("domains", "seeds") and base.get(k) != v]
    return ("quick" if args.quick else "full") + (f" with overrides ({', '.join(changed)})" if changed else "")


def config_of(args) -> dict:
    """The settings that determine the results (not the output folder or the display)."""
    skip = ("out", "no_progress", "backend", "address", "ray_cpus", "logger", "cache", "code")
    return {k: v for k, v in vars(args).items() if k not in skip}


# ------------------------------------------------------------------------------------------------


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    figures_dir = args.out / "figures"
    figures_dir.mkdir(parents=True, exist_ok=True)
    logger = make_tracker(args)
    t0 = time.perf_counter()
    seconds, runs = {}, {d: [] for d in args.domains}

    units = units_of(args)
    done = {}
    for unit in units:
        path = unit_path(*unit, args)
        if path is not None and path.exists() and (output := load_unit(path)) is not None:
            done[unit] = output
    pending = [unit for unit in units if unit not in done]
    if pending:
        for unit, output in zip(pending, (run_ray if args.backend == "ray" else run_local)(pending, args)):
            done[unit] = output
            if args.cache is not None:
                save_unit(unit_path(*unit, args), output)
    for unit in units:
        runs[unit[0]].append(done[unit])
    for domain in args.domains:  # CPU seconds of the domain's units (wall time, for the local backend)
        seconds[domain] = sum(run["seconds"] for run in runs[domain])
    seconds[f"sweep ({args.backend})"] = time.perf_counter() - t0
    cached = sum(run["cached_jobs"] for d in args.domains for run in runs[d])
    if args.cache is not None:  # a cached job's seconds are those measured when it ran
        print(f"--cache: {cached} of {sum(run['jobs'] for d in args.domains for run in runs[d])} jobs "
              f"read from {args.cache}", file=sys.stderr)
    # where the time goes, per domain and stage (summed over seeds): timings.json only, not the report
    stages = {f"{domain}: {stage}": sum(run["stage_seconds"][stage] for run in runs[domain])
              for domain in args.domains for stage in runs[domain][0]["stage_seconds"]}

    t = time.perf_counter()
    stats = {domain: analyse(domain, runs[domain], args) for domain in args.domains}
    figures = []
    for domain, st in stats.items():
        path = figures_dir / f"{domain}_methods.png"
        bar_chart(st, domain, "paper", list(PAPER_METHODS), experiments_of(args), path)
        figures.append(path)
        if st["ablation"]:
            path = figures_dir / f"{domain}_ablations.png"
            bar_chart(st, domain, "ablation", [*ABLATIONS, REFERENCE], [EXP1, EXP2], path)
            figures.append(path)
        path = figures_dir / f"{domain}_heterogeneity.png"
        heterogeneity_figure(st["heterogeneity"], domain, path)
        figures.append(path)
    if "mars" in runs:
        figures += sol_figures(runs["mars"][0]["sol_figure"], args.seeds[0], figures_dir, args)
    seconds["statistics and figures"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t0

    records = [r for d in args.domains for run in runs[d] for r in run["records"]]
    recovery = [r for d in args.domains for run in runs[d] for r in run["recovery"]]
    results = {
        "config": config_of(args),
        "experiments": {e: EXPERIMENTS[e] for e in experiments_of(args)},
        "metrics": {d: {m: {"label": METRIC_LABEL[m], "higher_is_better": HIGHER_IS_BETTER[d][m]}
                        for m in METRICS[d]} for d in args.domains},
        "records": records,
        "reward_recovery": recovery,
        "heterogeneity": {d: {"labels": list(st["heterogeneity"].labels),
                              "p_adjusted": st["heterogeneity"].p_adjusted.to_numpy().tolist(),
                              "p_raw": st["heterogeneity"].p_raw.to_numpy().tolist(),
                              "statistic": st["heterogeneity"].statistic.to_numpy().tolist()}
                          for d, st in stats.items()},
    }
    # timings live apart from the results, so two runs with the same seed give identical results.json
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    (args.out / "timings.json").write_text(json.dumps({**seconds, **stages, "jobs from the cache": cached}, indent=1))
    report = render_report(stats, recovery, args, seconds, [str(f) for f in figures], cached)
    (args.out / "report.md").write_text(report)
    latex = [apa_table({EXPERIMENTS[e]: {METRIC_LABEL[m]: c for m, c in v.items()} for e, v in st[kind].items() if v},
                       fmt="latex", title=f"{DOMAIN_LABEL[d]} ({kind})")
             for d, st in stats.items() for kind in ("paper", "ablation") if any(st[kind].values())]
    (args.out / "tables.tex").write_text("\n".join(latex))
    if logger is not None:
        n_points = log_curves(logger, runs)
        if args.logger == "wandb":
            log_wandb_summary(logger, results, stats, report, figures, args.out)
        print(f"logged {n_points} training-curve points to {logger.log_dir}", file=sys.stderr)
    print(report)
    return results


if __name__ == "__main__":
    try:
        main()
    except ConfigError as err:
        sys.exit(f"error: {err}")
