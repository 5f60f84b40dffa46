"""The sweep's jobs and their graph (docs/protocol.md#backends).

A sweep is a list of units, one per (domain, seed). A unit is a small graph of jobs: its data
(``prepare``), then one ``method`` job per method (training, experiments 1-2, reward recovery),
one ``reference`` job per reference row (the ceiling and floor policies, scored in every
experiment), one ``recovery`` job per method with a reward (its shaping-invariant reward recovery,
which needs that method's model), then one ``cql`` job per (paper method, true reward or negated
true reward, demonstrator) for experiment 3, which needs that method's model (on CartPole run in
stacked groups, :func:`cql_groups`). :func:`assemble` turns a unit's job results into the unit's output; a backend
(:mod:`droid_rl.protocol.backends`) decides where the jobs run.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass

import numpy as np
import torch

from droid_rl.data import (
    LearnedRewardTransform,
    learned_reward_fn,
    make_replay_buffer,
    relabel_rewards,
    scale_rewards,
)
from droid_rl.downstream import train_cql, train_cql_stacked
from droid_rl.evaluation.model import LearnedModel
from droid_rl.methods import build_loss
from droid_rl.protocol import cache
from droid_rl.protocol.anchors import anchor_cql_runs, anchor_methods
from droid_rl.protocol.cache import JobSpec
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import Domain, get_domain
from droid_rl.protocol.experiment4 import (
    adapt_job,
    adapt_methods,
    exp4_reference_job,
    fold_job,
    fold_methods,
    fold_rebuild,
)
from droid_rl.protocol.experiments import (
    EXP1,
    EXP2,
    EXP3,
    NEGATED_REWARD,
    REFERENCE_ROWS,
    TRUE_REWARD,
)
from droid_rl.protocol.job_process import (
    released_after,
    seed_unit,
    single_threaded_blas,
)
from droid_rl.protocol.progress import steps_shown
from droid_rl.protocol.q_reward_row import DROID_Q, q_reward_runs
from droid_rl.protocol.results import JobResult, MethodResult, UnitOutput
from droid_rl.protocol.reward_recovery import has_a_reward, recovery_job
from droid_rl.training import TrainingConfig, train_offline

__all__ = [
    "POSTERIOR_DIAGNOSTIC",
    "CurveRecorder",
    "Unit",
    "assemble",
    "build_graph",
    "cql_groups",
    "has_a_reward",
    "run_cql_group",
    "run_job",
    "train_method",
]


@dataclass(frozen=True)
class Unit:
    """One (domain, seed) of a sweep and the jobs it runs."""

    domain: str
    seed: int
    methods: tuple[str, ...]
    cql_runs: tuple[tuple[str, int], ...]
    references: tuple[str, ...] = REFERENCE_ROWS
    #: the methods whose rewards get a shaping-invariant recovery job
    recoveries: tuple[str, ...] = ()
    #: Experiment 4: how many folds, the methods each fold trains and those it adapts
    exp4_folds: int = 0
    exp4_fold_methods: tuple[str, ...] = ()
    exp4_adapt_methods: tuple[str, ...] = ()

    def method_specs(self) -> list[JobSpec]:
        return [JobSpec("method", self.domain, self.seed, name) for name in self.methods]

    def reference_specs(self) -> list[JobSpec]:
        return [JobSpec("reference", self.domain, self.seed, name) for name in self.references]

    def cql_specs(self) -> list[JobSpec]:
        return [JobSpec("cql", self.domain, self.seed, name, i) for name, i in self.cql_runs]

    def recovery_specs(self) -> list[JobSpec]:
        return [JobSpec("recovery", self.domain, self.seed, name) for name in self.recoveries]

    def fold_specs(self) -> list[JobSpec]:
        return [JobSpec("fold", self.domain, self.seed, name, f)
                for f in range(self.exp4_folds) for name in self.exp4_fold_methods]

    def adapt_specs(self) -> list[JobSpec]:
        return [JobSpec("adapt", self.domain, self.seed, name, f)
                for f in range(self.exp4_folds) for name in self.exp4_adapt_methods]

    def exp4_reference_specs(self) -> list[JobSpec]:
        if not self.exp4_folds:
            return []
        return [JobSpec("exp4_reference", self.domain, self.seed, name) for name in self.references]

    def exp4_specs(self) -> list[JobSpec]:
        """Every Experiment 4 job, in the order :func:`assemble` takes their results."""
        return [*self.fold_specs(), *self.adapt_specs(), *self.exp4_reference_specs()]

    def path(self, config: ProtocolConfig):
        """Its unit file (:func:`droid_rl.protocol.cache.unit_path`), or ``None``."""
        return cache.unit_path(
            self.domain, self.seed, config, list(self.methods), list(self.cql_runs),
            list(self.recoveries),
            [(s.kind, s.name, s.demonstrator) for s in self.exp4_specs()],
        )


def build_graph(config: ProtocolConfig) -> list[Unit]:
    """The sweep's units in the order their results are gathered (domains x seeds)."""
    units = []
    for domain, seed in config.units():
        d = get_domain(domain)
        n, able = d.n_demonstrators(config), d.capabilities(config)
        chosen = d.chosen_methods(config)
        if chosen is None:
            # the anchors (when on) after every method and run of the paper's protocol
            methods = [*config.methods_of(domain), *anchor_methods(config)]
            runs = [*config.cql_runs_of(domain, n), *anchor_cql_runs(config, n)]
        else:  # the domain's own choice, in its order; the anchors' runs where they are chosen
            methods = list(chosen)
            runs = config.cql_runs_of(domain, n) + [
                r for r in anchor_cql_runs(config, n) if r[0] in chosen]
        runs += q_reward_runs(config, methods, n)
        if not able.experiment3:  # the anchors' runs too (anchor_cql_runs reads the config only)
            runs = []
        references = tuple(r for r in REFERENCE_ROWS if r in able.references)
        recoveries = ()
        if config.shaping_recovery and able.reward_recovery and d.shaping_metrics:
            recoveries = tuple(m for m in methods if has_a_reward(m))
        folds = len(d.exp4_folds(seed, config)) if config.exp4 else 0
        units.append(Unit(domain, seed, tuple(methods), tuple(runs), references, recoveries,
                          folds, tuple(fold_methods(methods)) if folds else (),
                          tuple(adapt_methods(methods)) if folds else ()))
    return units


class CurveRecorder:
    """A stand-in TorchRL logger that keeps the training curves in memory: a unit returns them with
    its results (from a Ray worker too) and the tracker replays them into the real logger.
    Recording never touches an RNG, so results do not depend on ``--logger``."""

    def __init__(self, prefix: str = ""):
        self.rows: list[tuple[str, int, float]] = []
        self.prefix = prefix

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.rows.append((f"{self.prefix}/{name}", int(step or 0), float(value)))


def train_method(
    name: str,
    net_kwargs: dict,
    train,
    *,
    iterations: int,
    batch_size: int,
    seed: int,
    lr: float = 1e-4,
    logger=None,
    device: str = "cpu",
) -> LearnedModel:
    """One method, trained exactly like every other one (networks, data, iterations, lr, batch,
    seed)."""
    torch.manual_seed(seed)
    loss = build_loss(name, **net_kwargs, device=device)
    buffer = make_replay_buffer(train, batch_size=min(batch_size, len(train)), seed=seed)
    training = TrainingConfig(iterations=iterations, lr=lr, batch_size=buffer.batch_size, seed=seed)
    train_offline(loss, buffer, training=training, progress=steps_shown(), logger=logger,
                  desc="train", device=device)
    return LearnedModel(loss)


def to_records(
    rows: list[dict], domain: Domain, *, seed: int, experiment: str, method: str
) -> list[dict]:
    """Flatten metric rows (one per demonstration) into ``results.json`` records."""
    return [
        {
            "domain": domain.name,
            "seed": seed,
            "experiment": experiment,
            "method": method,
            "demonstration": int(r[domain.demonstration_key]),
            "demonstrator": int(r[domain.demonstrator_key]),
            "metric": m,
            "value": float(r[m]),
        }
        for r in rows
        for m in (*domain.metrics, *domain.extra_metrics)
    ]


#: The reward posterior's diagnostic a method job keeps from its training log: the mean log-std at
#: the demonstrated pairs and the share of them at the bound
#: (docs/method.md#the-posterior-diagnostic).
POSTERIOR_DIAGNOSTIC = ("reward_log_std", "reward_log_std_at_bound")


def posterior_record(curves: CurveRecorder, domain: Domain, *, seed: int, method: str) -> dict:
    """The posterior diagnostic at the last logged training step (the final iteration's batch),
    read from the method's training curves."""
    last = {}
    for name, step, value in curves.rows:  # in step order
        for key in POSTERIOR_DIAGNOSTIC:
            if name == f"{curves.prefix}/train/{key}":
                last[key], last["step"] = value, step
    return {"domain": domain.name, "seed": seed, "method": method, **last}


def recovery_records(rr: dict, domain: Domain, *, seed: int, method: str) -> list[dict]:
    out = [
        {
            "domain": domain.name,
            "seed": seed,
            "method": method,
            "demonstrator": int(i),
            "value": float(v),
        }
        for i, v in sorted(rr["per_demonstrator"].items())
    ]
    if "task" in rr:
        out.append(
            {
                "domain": domain.name,
                "seed": seed,
                "method": method,
                "demonstrator": "task",
                "value": float(rr["task"]),
            }
        )
    return out


def imitation_records(
    domain: Domain, policy, name: str, data: dict, seed: int, config: ProtocolConfig
) -> tuple[list[dict], dict]:
    """Experiments 1-2 of any policy in the domain's calling convention (a method's, or one of
    :meth:`Domain.reference_policies`): rolled out against every training, then every held-out
    demonstration and scored. Returns its records (under ``name``) and what the domain keeps of
    its held-out paths."""
    records, paths = [], {}
    for experiment, split in ((EXP1, data["train"]), (EXP2, data["heldout"])):
        rows = domain.score(policy, split, data, seed=seed, config=config)
        if experiment == EXP2:
            paths = domain.kept_paths(rows)
        records += to_records(rows, domain, seed=seed, experiment=experiment, method=name)
    return records, paths


def method_job(spec: JobSpec, data: dict, config: ProtocolConfig) -> MethodResult:
    """Train one method; experiments 1-2 and reward recovery. Returns its records, its reward
    posterior's diagnostic, the model (for experiment 3) and what the domain keeps of its held-out
    paths for the figures."""
    domain, seed, name = get_domain(spec.domain), spec.seed, spec.name
    curves = CurveRecorder(f"{domain.name}/seed{seed}/{name}")
    train, heldout = data["train"], data["heldout"]
    iterations, batch = domain.training_sizes(config)
    model = train_method(
        name,
        data["net"],
        train,
        iterations=iterations,
        batch_size=batch,
        seed=seed,
        lr=config.lr,
        logger=curves,
        device=config.device,
    )
    records, paths = imitation_records(
        domain, (model.act, model.log_probs), name, data, seed, config
    )
    # the anchors have no reward posterior to correlate (docs/method.md#anchors), and a domain
    # without a true reward nothing to correlate it with
    recovery = recovery_records(
        domain.reward_recovery(model, heldout, config), domain, seed=seed, method=name
    ) if model.has_reward and domain.capabilities(config).reward_recovery else []
    return MethodResult(
        records,
        curves.rows,
        recovery=recovery,
        posterior=posterior_record(curves, domain, seed=seed, method=name),
        paths=paths,
        model=model,
    )


def reference_job(spec: JobSpec, data: dict, config: ProtocolConfig) -> JobResult:
    """One reference row (``spec.name``: ``"ceiling"`` or ``"floor"``) scored exactly like a
    method, on the training demonstrations (experiment 1) and the held-out ones (experiment 2).
    Nothing is trained. :func:`assemble` repeats the held-out rows for experiment 3, whose CQL
    policies are scored on the same held-out demonstrations."""
    domain, seed, name = get_domain(spec.domain), spec.seed, spec.name
    policy = domain.reference_policies(data, seed)[name]
    records, _ = imitation_records(domain, policy, name, data, seed, config)
    return JobResult(records)


def _with_experiment3(records: list[dict]) -> list[dict]:
    """A reference row's records with its held-out rows repeated under experiment 3."""
    return records + [{**r, "experiment": EXP3} for r in records if r["experiment"] == EXP2]


def _downstream_reward(domain: Domain, name: str, i: int, method: MethodResult | None):
    """Experiment 3's relabelling function of one run (see :func:`cql_job`)."""
    if name == TRUE_REWARD:
        return domain.true_reward(i)
    if name == NEGATED_REWARD:
        return domain.negated_true_reward(i)
    if name == DROID_Q:  # DROID's Q-implied reward, which reads each transition's next state
        return LearnedRewardTransform(method.model, i, source="q")
    if not method.model.has_reward:  # IQ-Learn: its reward reads each transition's next state
        return LearnedRewardTransform(method.model, i)
    return learned_reward_fn(method.model, i)


def _relabelled(domain: Domain, spec: JobSpec, data: dict, method: MethodResult | None,
                config: ProtocolConfig):
    """Experiment 3's data of one run: the unit's downstream transitions relabelled with its
    reward (see :func:`cql_job`), rescaled where the domain's setting says so."""
    relabelled = relabel_rewards(
        data["downstream"], _downstream_reward(domain, spec.name, spec.demonstrator, method))
    return scale_rewards(relabelled) if config.cql_settings(domain.name)[2] == "max" else relabelled


def _cql_curves(domain: Domain, spec: JobSpec) -> CurveRecorder:
    return CurveRecorder(f"{domain.name}/seed{spec.seed}/{spec.name}/{domain.demonstrator_key}{spec.demonstrator}")


def _cql_result(domain: Domain, spec: JobSpec, policy, data: dict, config: ProtocolConfig,
                curves: CurveRecorder) -> JobResult:
    """One run's records (its policy scored on its demonstrator's held-out demonstrations) and
    curves."""
    rows = domain.score(domain.cql_policy(policy), data["heldout"], data, seed=spec.seed,
                        config=config, demonstrators=[spec.demonstrator])
    return JobResult(to_records(rows, domain, seed=spec.seed, experiment=EXP3, method=spec.name),
                     curves.rows)


def cql_job(spec: JobSpec, data: dict, method: MethodResult | None,
            config: ProtocolConfig) -> JobResult:
    """Experiment 3 for one (method, demonstrator ``i``): CQL on every transition of the unit's
    downstream data relabelled with the method's learned reward of ``i`` (``method.model``,
    from :func:`method_job`; the true reward for ``TRUE_REWARD`` and its negation for
    ``NEGATED_REWARD``, the validity check, with ``method=None``), rescaled into [-1, 1] with
    the domain's ``<domain>_cql_reward_scale="max"``, scored on ``i``'s held-out demonstrations."""
    domain = get_domain(spec.domain)
    curves = _cql_curves(domain, spec)
    relabelled = _relabelled(domain, spec, data, method, config)
    lr, weight, _ = config.cql_settings(domain.name)
    iterations, batch = domain.cql_sizes(config)
    policy = train_cql(
        relabelled,
        n_actions=domain.n_actions,
        iterations=iterations,
        batch_size=batch,
        seed=spec.seed,
        lr=lr,
        cql_weight=weight,
        support=domain.cql_support(config),
        logger=curves,
        device=config.device,
        progress=steps_shown(),
    )
    return _cql_result(domain, spec, policy, data, config, curves)


def cql_groups(unit: Unit, config: ProtocolConfig) -> list[list[JobSpec]]:
    """Experiment 3's jobs of ``unit`` in the groups :func:`run_cql_group` trains together: runs
    of ``config.cql_stack`` in their order where the domain's CQL stacks and runs on the CPU,
    else one by one."""
    return stacked_groups(unit.cql_specs(), config)


def stacked_groups(specs: list[JobSpec], config: ProtocolConfig) -> list[list[JobSpec]]:
    """Experiment 3 runs of one unit (``specs``, in their order) in groups of
    ``config.cql_stack`` where their domain's CQL stacks and runs on the CPU, else one by one."""
    stack = (config.cql_stack if specs and get_domain(specs[0].domain).cql_stackable
             and config.device == "cpu" else 1)
    return [specs[i : i + stack] for i in range(0, len(specs), stack)]


def cql_group_job(specs: list[JobSpec], data: dict, methods: list[MethodResult | None],
                  config: ProtocolConfig) -> list[JobResult]:
    """:func:`cql_job` of several runs of one unit, their CQL trained stacked
    (:func:`~droid_rl.downstream.train_cql_stacked`). Each run's result is bitwise its
    :func:`cql_job`'s: it is relabelled after :func:`seed_unit`, and it is scored from the RNG
    states its own job would have reached (its relabelling's Python and numpy states; torch's
    after the network initialisation, which the runs share)."""
    domain, seed = get_domain(specs[0].domain), specs[0].seed
    runs, states = [], []
    for spec, method in zip(specs, methods):
        seed_unit(seed)
        runs.append(_relabelled(domain, spec, data, method, config))
        states.append((random.getstate(), np.random.get_state()))
    curves = [_cql_curves(domain, spec) for spec in specs]
    lr, weight, _ = config.cql_settings(domain.name)
    iterations, batch = domain.cql_sizes(config)
    policies = train_cql_stacked(runs, n_actions=domain.n_actions, iterations=iterations,
                                 batch_size=batch, seed=seed, lr=lr, cql_weight=weight, loggers=curves,
                                 support=domain.cql_support(config), progress=steps_shown())
    after_init = torch.get_rng_state()
    outs = []
    for spec, policy, (python_state, numpy_state), recorder in zip(specs, policies, states, curves):
        random.setstate(python_state)
        np.random.set_state(numpy_state)
        torch.set_rng_state(after_init)
        outs.append(_cql_result(domain, spec, policy, data, config, recorder))
    return outs


def _model_back(name: str, data: dict, device: str = "cpu"):
    """A stored method job's result, its model rebuilt from its preset and the unit's network
    sizes."""

    def rebuild(doc: dict) -> MethodResult:
        loss = build_loss(name, **data["net"], device=device)
        loss.load_state_dict(doc["model_state"])
        return MethodResult.from_plain(doc, model=LearnedModel(loss))

    return rebuild


def run_job(
    spec: JobSpec,
    config: ProtocolConfig,
    data: dict | None = None,
    method: MethodResult | None = None,
) -> dict | JobResult:
    """One job; its result depends on its arguments only. Every global RNG is seeded from the
    seed, torch's threads are set and the BLAS is pinned to one thread before it starts, whichever
    jobs ran before it in the same process. With a cache, a finished job is read back instead.

    Returns the unit's data (the domain's :meth:`~Domain.prepare`, with its ``seconds`` and
    ``cached``) for a ``prepare`` job, else its :class:`JobResult` (a method's or a fold's:
    :class:`MethodResult`). ``method``: the method result a ``cql`` or ``recovery`` job reads
    (an ``adapt`` job: its fold's)."""
    torch.set_num_threads(config.threads)
    single_threaded_blas()
    path = cache.job_path(spec, config)
    if path is not None and path.exists():
        rebuild = (_model_back(spec.name, data, config.device) if spec.kind == "method"
                   else fold_rebuild(spec, data, config) if spec.kind == "fold"
                   else JobResult.from_plain)
        out = cache.load_job(path, rebuild)
        if out is not None:
            return out
    seed_unit(spec.seed)
    with released_after():
        t = time.perf_counter()
        if spec.kind == "prepare":
            out = get_domain(spec.domain).prepare(spec.seed, config)
            out["seconds"], out["cached"] = time.perf_counter() - t, False
            return out
        if spec.kind == "method":
            out = method_job(spec, data, config)
        elif spec.kind == "reference":
            out = reference_job(spec, data, config)
        elif spec.kind == "recovery":
            out = recovery_job(spec, data, method, config)
        elif spec.kind == "fold":
            out = fold_job(spec, data, config, train=train_method, recorder=CurveRecorder)
        elif spec.kind == "adapt":
            out = adapt_job(spec, data, method, config)
        elif spec.kind == "exp4_reference":
            out = exp4_reference_job(spec, data, config)
        else:
            out = cql_job(spec, data, method, config)
        out.seconds, out.cached = time.perf_counter() - t, False
        if path is not None:
            cache.save_job(path, out.to_plain())
    return out


def run_cql_group(
    specs: list[JobSpec], config: ProtocolConfig, data: dict, methods: list[MethodResult | None]
) -> list[JobResult]:
    """One group of :func:`cql_groups`: :func:`run_job` for a single run; else the runs the cache
    does not hold, trained together by :func:`cql_group_job` and each saved to its own job file,
    so that a cache written one way is read back the other. Each run's ``seconds`` is an equal
    share of the group's time."""
    if len(specs) == 1:
        return [run_job(specs[0], config, data, methods[0])]
    torch.set_num_threads(config.threads)
    single_threaded_blas()
    paths = [cache.job_path(spec, config) for spec in specs]
    outs = [cache.load_job(p, JobResult.from_plain) if p is not None and p.exists() else None
            for p in paths]
    todo = [j for j, out in enumerate(outs) if out is None]
    if todo:
        with released_after():
            t = time.perf_counter()
            results = cql_group_job([specs[j] for j in todo], data, [methods[j] for j in todo], config)
            share = (time.perf_counter() - t) / len(todo)
        for j, out in zip(todo, results):
            out.seconds, out.cached = share, False
            if paths[j] is not None:
                cache.save_job(paths[j], out.to_plain())
            outs[j] = out
    return outs


def assemble(
    unit: Unit,
    data: dict,
    methods: list[MethodResult],
    cqls: list[JobResult],
    references: list[JobResult],
    recoveries: list[JobResult] = (),
    exp4: list[JobResult] = (),
) -> UnitOutput:
    """A unit's output from its jobs' results, in a fixed order: the methods' records, then
    experiment 3's, then the reference rows'; the recovery jobs' records apart (``shaping``).
    ``seconds`` adds up the jobs' run times (a stage "reward recovery" only where there are
    recovery jobs)."""
    jobs = [*methods, *cqls, *references, *recoveries, *exp4]
    stages = {"reward recovery": sum(out.seconds for out in recoveries)} if recoveries else {}
    if exp4:  # its folds' training and its adaptations apart (docs/protocol.md "Experiment 4")
        kinds = [s.kind for s in unit.exp4_specs()]
        for kind, stage in (("fold", "experiment 4: folds"), ("adapt", "experiment 4: adaptations"),
                            ("exp4_reference", "experiment 4: reference rows")):
            stages[stage] = sum(out.seconds for k, out in zip(kinds, exp4) if k == kind)
    reference_records = [r for out in references for r in out.records]
    return UnitOutput(
        records=[r for out in (*methods, *cqls) for r in out.records]
        + (_with_experiment3(reference_records) if unit.cql_runs else reference_records),
        recovery=[r for out in methods for r in out.recovery],
        posterior=[out.posterior for out in methods],
        features=data["features"],
        curves=[c for out in jobs for c in out.curves],
        seconds=data["seconds"] + sum(out.seconds for out in jobs),
        cached_jobs=sum(out.cached for out in jobs),
        jobs=len(jobs),
        stage_seconds={
            "data": data["seconds"],
            "methods": sum(out.seconds for out in methods),
            "downstream CQL": sum(out.seconds for out in cqls),
            "reference rows": sum(out.seconds for out in references),
            **stages,
        },
        figure_summary=get_domain(unit.domain).figure_summary(
            data, {name: out.paths for name, out in zip(unit.methods, methods)}
        ),
        shaping=[r for out in recoveries for r in out.records],
        exp4=[r for out in exp4 for r in out.records],
    )
