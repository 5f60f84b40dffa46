"""Benchmark your own demonstrations: ``droid-rl benchmark --data ID [ID ...]``
(docs/own_data.md#benchmark-your-data).

The data is read and checked (:func:`droid_rl.data.load_demonstration_set`, and
:func:`droid_rl.data.check_env` against the environment), the methods are checked
(:func:`droid_rl.methods.check_methods`) and the settings made before anything is written: a
refused input leaves the output folder and the cache untouched. The sweep then runs the protocol
(:func:`droid_rl.protocol.run_protocol`) on the data-set domain alone
(:class:`~droid_rl.protocol.domains.dataset.DataSet`), with every chosen method trained on the same
data with the same iterations, batch size, learning rate and networks, and writes the same
``report.md``, ``results.json`` and figures as the built-in protocol.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from droid_rl.data.env_check import check_env
from droid_rl.data.sources import DemonstrationSet, load_demonstration_set
from droid_rl.errors import DemonstrationError
from droid_rl.methods import ANCHORS, check_methods
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import only_registered
from droid_rl.protocol.domains.dataset import DEFAULT_METHODS, DataSet, DataSetSettings
from droid_rl.protocol.experiments import BACKENDS, LOGGERS

__all__ = ["build_parser", "main", "run_data_benchmark"]


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """The flags of ``droid-rl benchmark --data``."""
    s = DataSetSettings()
    p = argparse.ArgumentParser(
        prog=prog, description="Benchmark the methods on your own demonstrations "
        "(docs/own_data.md#benchmark-your-data): Experiments 1-2 score each method's "
        "log-likelihood of every demonstrator's training and held-out actions; a PERMANOVA tells "
        "whether the demonstrators differ.")
    p.add_argument("--data", nargs="+", required=True, metavar="ID",
                   help="local Minari dataset ids, folders of Minari datasets, demonstration "
                        "folders (droid_rl.data.save_demonstrations) or saved TensorDicts; one per "
                        "demonstrator unless --demonstrator-field names them")
    p.add_argument("--demonstrator-field", default=None, metavar="FIELD",
                   help="the episode metadata field naming each episode's demonstrator (e.g. "
                        "options/operator)")
    p.add_argument("--n-actions", type=int, default=None,
                   help="the action count, for a TensorDict of index actions")
    p.add_argument("--env", default=None, metavar="ENV_ID",
                   help="a Gymnasium env id whose spaces the data must fit, to roll the "
                        "policies out in (default: the env a Minari dataset was recorded in; "
                        "'none': no rollouts)")
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS),
                   help=f"the methods to train (default: {' '.join(DEFAULT_METHODS)})")
    p.add_argument("--feature-keys", nargs="+", default=s.feature_keys.split(), metavar="KEY",
                   help="the fields the heterogeneity test summarises per episode (default: "
                        "observation; e.g. action, next/reward)")
    p.add_argument("--out", type=Path, default=Path("out/benchmark"), help="output folder")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2],
                   help="seeds: each one splits the episodes and trains every method anew "
                        "(default 0 1 2)")
    p.add_argument("--train-fraction", type=float, default=s.train_fraction,
                   help="share of each demonstrator's episodes trained on (default 0.8; at least "
                        "one held out)")
    p.add_argument("--iterations", type=int, default=s.iterations,
                   help="training iterations of every method (default 1000, the paper's budget)")
    p.add_argument("--batch-size", type=int, default=s.batch_size,
                   help="transitions per step of every method (default 256)")
    p.add_argument("--max-steps", type=int, default=s.max_steps,
                   help="with an environment: rollout length cap (default: the data's longest "
                        "episode; a rollout also ends where the env ends it)")
    g = p.add_argument_group("experiment 3's downstream CQL (with an environment and rewards; "
                             "defaults: CartPole's calibrated settings, docs/protocol.md)")
    g.add_argument("--cql-iterations", type=int, default=s.cql_iterations,
                   help="downstream CQL iterations (50000)")
    g.add_argument("--cql-lr", type=float, default=s.cql_lr, help="Adam learning rate (1e-3)")
    g.add_argument("--cql-weight", type=float, default=s.cql_weight,
                   help="weight of the conservative term (0.001)")
    g.add_argument("--cql-reward-scale", choices=("none", "max"), default=s.cql_reward_scale,
                   help="rescale every relabelled reward into [-1, 1] ('max') or not ('none')")
    p.add_argument("--exp4", action=argparse.BooleanOptionalAction, default=True,
                   help="Experiment 4 with 3 demonstrators or more: each held out in turn, the "
                        "methods trained on the others, scored zero-shot and after adapting to 1, "
                        "3 and 10 of its episodes (docs/protocol.md \"Experiment 4\"; default: on)")
    g.add_argument("--q-reward-row", action=argparse.BooleanOptionalAction, default=True,
                   help="with droid among --methods: also run CQL on DROID's Q-implied reward "
                        "r_Q, a row of its own beside DROID's reward head (docs/protocol.md "
                        "\"Which reward to hand on\"; default: on)")
    p.add_argument("--lr", type=float, default=1e-4,
                   help="Adam learning rate of every method (default 1e-4, supplement Table 1)")
    p.add_argument("--permutations", type=int, default=999, help="PERMANOVA permutations (999)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1)")
    p.add_argument("--device", default="cpu", help="torch device of every network ('cpu')")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    g = p.add_argument_group("execution and tracking (never change results.json)")
    g.add_argument("--cache", type=Path, default=None,
                   help="keep every finished job in this folder and reuse it on a rerun with the "
                        "same data (by content) and settings")
    g.add_argument("--backend", choices=BACKENDS, default="local",
                   help="local (default) or ray (docs/scale_out.md)")
    g.add_argument("--address", default=None, help="--backend ray: an existing cluster")
    g.add_argument("--ray-cpus", type=int, default=None,
                   help="--backend ray without --address: CPUs of the local Ray")
    g.add_argument("--logger", choices=LOGGERS, default="none", help="training curves")
    g.add_argument("--cql-stack", type=int, default=12, metavar="N",
                   help="train this many of a seed's Experiment-3 CQL runs together on the CPU, "
                        "each bitwise its own run (12; 1: one at a time)")
    return p


def _source_name(source: str) -> str:
    """A folder as an absolute path (a Ray worker may run elsewhere), a Minari id as it is."""
    path = Path(source)
    return str(path.resolve()) if path.exists() else str(source)


def data_settings(dataset: DemonstrationSet, sources: Sequence[str], *,
                  demonstrator_field: str | None = None, n_actions: int | None = None,
                  env: str | None = None, methods: Sequence[str] = DEFAULT_METHODS,
                  feature_keys: Sequence[str] = ("observation",), train_fraction: float = 0.8,
                  iterations: int = 1000, batch_size: int = 256,
                  **more) -> DataSetSettings:
    """The :class:`DataSetSettings` of a checked data set read from ``sources`` (``more``: its
    other fields, e.g. ``max_steps``, ``cql_iterations``)."""
    return DataSetSettings(
        sources=json.dumps([_source_name(s) for s in sources]),
        demonstrator_field=demonstrator_field or "", n_actions=n_actions or 0,
        methods=" ".join(methods), feature_keys=" ".join(feature_keys),
        fingerprint=dataset.fingerprint(), env=env or "", train_fraction=train_fraction,
        iterations=iterations, batch_size=batch_size, **more)


def run_data_benchmark(settings: DataSetSettings, dataset: DemonstrationSet | None = None,
                       **shared) -> dict:
    """Run the protocol on a user's data set alone and write its outputs into ``shared["out"]``;
    returns results.json's content. ``shared``: the shared fields of
    :class:`~droid_rl.protocol.config.ProtocolConfig` (seeds, lr, out, cache, backend, ...);
    ``dataset``: the data ``settings`` name, where it is read already."""
    from droid_rl.protocol.sweep import run_protocol

    domain = DataSet(dataset if dataset is not None else settings.load(), env=settings.env or None)
    anchors = any(m in ANCHORS for m in settings.methods.split())
    with only_registered(domain):
        # a user's data has no true reward to recover (the data set's capabilities say so)
        config = ProtocolConfig.paper(domains=(domain.name,), anchors=anchors,
                                      shaping_recovery=False,
                                      domain_settings={domain.name: settings}, **shared)
        return run_protocol(config)


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> dict:
    """Parse the flags, check the methods, the data and the environment, then run the sweep.
    Every refusal (a :class:`~droid_rl.errors.DroidInputError` naming the field) comes before
    anything is written."""
    a = build_parser(prog).parse_args(argv)
    methods = check_methods(a.methods)
    dataset = load_demonstration_set(a.data, demonstrator_field=a.demonstrator_field,
                                     n_actions=a.n_actions)
    from droid_rl.stats.heterogeneity import episode_features

    episode_features(dataset.demos, a.feature_keys)  # names a field the data lacks, here
    env = None if a.env == "none" else a.env or dataset.env_id
    if env is not None:
        check_env(dataset, env).close()
        if dataset.feature_shape is not None:  # score_rollouts steps Box observations only
            raise DemonstrationError(
                f"env: the data has per-action features {dataset.feature_shape}, which rollouts "
                "cannot take; benchmark without an environment (--env none)")
    settings = data_settings(dataset, a.data, demonstrator_field=a.demonstrator_field,
                             n_actions=a.n_actions, env=env, methods=methods,
                             feature_keys=a.feature_keys, train_fraction=a.train_fraction,
                             iterations=a.iterations, batch_size=a.batch_size,
                             max_steps=a.max_steps, cql_iterations=a.cql_iterations,
                             cql_lr=a.cql_lr, cql_weight=a.cql_weight,
                             cql_reward_scale=a.cql_reward_scale)
    shared = {"seeds": tuple(a.seeds), "lr": a.lr, "permutations": a.permutations,
              "threads": a.threads, "device": a.device, "out": a.out,
              "no_progress": a.no_progress, "cache": a.cache, "backend": a.backend,
              "address": a.address, "ray_cpus": a.ray_cpus, "logger": a.logger,
              "cql_stack": a.cql_stack, "q_reward_row": a.q_reward_row, "exp4": a.exp4}
    # the shared settings are checked before anything is written, too
    with only_registered(DataSet(dataset, env=env)):
        ProtocolConfig.paper(domains=("dataset",), domain_settings={"dataset": settings}, **shared)
    return run_data_benchmark(settings, dataset, **shared)
