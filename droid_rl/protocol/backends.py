"""Where a sweep's jobs run (docs/scale_out.md): one after another in this process (``local``) or
as Ray tasks (``ray``). Both build every unit's output with
:func:`droid_rl.protocol.jobs.assemble` from the same job results, so they write the same
results.json. :func:`run_graph` reads finished units back from their unit files first.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from tqdm.auto import tqdm

from droid_rl.errors import ConfigError
from droid_rl.protocol import cache
from droid_rl.protocol.cache import JobSpec
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import register_from_settings
from droid_rl.protocol.jobs import Unit, assemble, cql_groups, run_cql_group, run_job
from droid_rl.protocol.progress import showing_steps
from droid_rl.protocol.q_reward_row import cql_model_name
from droid_rl.protocol.results import JobResult, MethodResult, UnitOutput

__all__ = ["RAY_MAX_RETRIES", "run_graph", "run_local", "run_ray", "write_ray_jobs"]


def run_graph(units: list[Unit], config: ProtocolConfig) -> list[UnitOutput]:
    """Every unit's output, in order: read from its unit file where the cache has one, the others
    run on ``config.backend`` (and their unit files written)."""
    done = {}
    for unit in units:
        path = unit.path(config)
        if path is not None and path.exists() and (output := cache.load_unit(path)) is not None:
            done[unit] = output
    pending = [unit for unit in units if unit not in done]
    if pending:
        run = run_ray if config.backend == "ray" else run_local
        for unit, output in zip(pending, run(pending, config)):
            done[unit] = output
            if config.cache is not None:
                cache.save_unit(unit.path(config), output)
    return [done[unit] for unit in units]


def run_unit(unit: Unit, config: ProtocolConfig) -> UnitOutput:
    """One unit, its jobs one after another in this process."""
    where = f"{unit.domain} seed {unit.seed}"
    data = run_job(JobSpec("prepare", unit.domain, unit.seed), config)
    methods = [
        run_job(spec, config, data)
        for spec in tqdm(unit.method_specs(), desc=f"{where}: methods", disable=config.no_progress)
    ]
    method_of = dict(zip(unit.methods, methods))
    recoveries = [
        run_job(spec, config, data, method_of[spec.name])
        for spec in tqdm(unit.recovery_specs(), desc=f"{where}: reward recovery",
                         disable=config.no_progress or not unit.recoveries)
    ]
    cqls = [
        out
        for group in tqdm(
            cql_groups(unit, config), desc=f"{where}: downstream CQL", disable=config.no_progress
        )
        for out in run_cql_group(group, config, data,
                                 [method_of.get(cql_model_name(s.name)) for s in group])
    ]
    references = [run_job(spec, config, data) for spec in unit.reference_specs()]
    folds = [run_job(spec, config, data) for spec in tqdm(
        unit.fold_specs(), desc=f"{where}: experiment 4 folds",
        disable=config.no_progress or not unit.exp4_folds)]
    fold_of = {(s.name, s.demonstrator): out for s, out in zip(unit.fold_specs(), folds)}
    adapted = [run_job(spec, config, data, fold_of[(spec.name, spec.demonstrator)])
               for spec in tqdm(unit.adapt_specs(), desc=f"{where}: experiment 4 adaptations",
                                disable=config.no_progress or not unit.exp4_folds)]
    exp4_refs = [run_job(spec, config, data) for spec in unit.exp4_reference_specs()]
    return assemble(unit, data, methods, cqls, references, recoveries,
                    [*folds, *adapted, *exp4_refs])


def run_local(units: list[Unit], config: ProtocolConfig) -> list[UnitOutput]:
    """Every unit with :func:`run_unit`; each job shows its own training steps too (a job can
    take many minutes: one tick of the job bar), unless ``config.no_progress``."""
    with showing_steps(not config.no_progress):
        return [run_unit(unit, config) for unit in units]


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast on a ``host:port`` where nothing listens (Ray itself retries for minutes)."""
    import socket

    host, port = address.removeprefix("ray://").rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConfigError(
            f"--address {address!r}: no Ray head node answers there ({err}); start "
            "one with 'ray start --head' (docs/scale_out.md) or check the host and "
            "port"
        ) from err


#: How often Ray runs a job again after a *system* failure: its worker process or its node died
#: (docs/reliability.md, "Scale-out"). The same count lets Ray rebuild a finished job's result
#: that was lost with its node (lineage reconstruction), by running the job again, which with
#: ``--cache`` reads its job file back. An exception raised by the job itself is never retried
#: (``retry_exceptions=False``): it would only raise again, a job's result depending on its
#: arguments only.
RAY_MAX_RETRIES = 3


def _ray_job(
    spec: JobSpec,
    config: ProtocolConfig,
    data: dict | None = None,
    method: MethodResult | None = None,
) -> dict | JobResult:
    """:func:`run_job` in a Ray task; its result also names the Ray node that ran it (its
    ``node``, after the job file is written, so the cache never holds it), for
    ``ray_jobs.json``."""
    import ray

    register_from_settings(config.domain_settings)  # a user's data set's domain, rebuilt here
    out = run_job(spec, config, data, method)
    node = ray.get_runtime_context().get_node_id()
    if isinstance(out, JobResult):
        out.node = node
    else:  # the unit's data
        out["node"] = node
    return out


def _ray_cql_group(
    specs: list[JobSpec], config: ProtocolConfig, data: dict, *methods: MethodResult | None
) -> list[JobResult]:
    """:func:`run_cql_group` in a Ray task (the methods' results as arguments of their own, so
    that Ray resolves them), each result naming the node, as :func:`_ray_job`'s."""
    import ray

    register_from_settings(config.domain_settings)
    outs = run_cql_group(specs, config, data, list(methods))
    node = ray.get_runtime_context().get_node_id()
    return [dataclasses.replace(out, node=node) for out in outs]


def _job_row(spec: JobSpec, out: dict | JobResult) -> dict:
    """``out``: the unit's data (a ``prepare`` job's) or a job's result."""
    if isinstance(out, JobResult):
        out = {"node": out.node, "cached": out.cached, "seconds": out.seconds}
    return {
        "kind": spec.kind,
        "domain": spec.domain,
        "seed": spec.seed,
        "name": spec.name,
        "demonstrator": spec.demonstrator,
        "node": out["node"],
        "cached": bool(out["cached"]),
        "seconds": out["seconds"],
    }


def write_ray_jobs(path: Path, rows: list[dict], nodes: list[dict]) -> None:
    """``ray_jobs.json`` beside results.json: which Ray node ran each job (Ray's node id, from
    the task's runtime context), whether it was read from the cache, and the cluster's nodes
    (``head``: the node holding Ray's ``node:__internal_head__`` resource). ``rows``: one per job
    (:func:`_job_row`; ``seconds``: the job's own run time, in seconds); ``nodes``: ``ray.nodes()``.
    Execution records only: results.json does not depend on where a job ran."""
    doc = {
        "nodes": {
            n["NodeID"]: {
                "head": "node:__internal_head__" in n.get("Resources", {}),
                "alive": bool(n.get("Alive")),
                "address": n.get("NodeManagerAddress"),
            }
            for n in nodes
        },
        "jobs": rows,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))


def run_ray(units: list[Unit], config: ProtocolConfig) -> list[UnitOutput]:
    """Every job of every unit as a Ray task (1 CPU each) on a local Ray or the cluster at
    ``config.address``; ``ray.get`` returns the results in submission order and :func:`assemble`
    builds each unit's output as :func:`run_unit` does, so the report is built exactly as
    locally. Where each job ran goes to ``config.out / "ray_jobs.json"``
    (:func:`write_ray_jobs`)."""
    try:
        import ray
    except ImportError as err:
        raise ConfigError(
            "--backend ray: Ray is not installed; install the ray extra: "
            "pip install 'droid-rl[ray]' (or pip install 'ray>=2.9')"
        ) from err
    import logging

    started_here = not ray.is_initialized()
    if started_here and config.address not in (None, "auto"):
        check_reachable(config.address)
    if started_here:
        # the workers read OMP_NUM_THREADS when torch / scikit-bio load, as this process did
        env_vars = {"OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
        if config.address is None:
            # a local Ray's workers import the very droid_rl (and envs) this process runs, not
            # whichever one their own sys.path would find first
            package = os.path.dirname(os.path.dirname(os.path.abspath(cache.__file__)))
            env_vars["PYTHONPATH"] = os.pathsep.join(
                [os.path.dirname(package), *filter(None, [os.environ.get("PYTHONPATH")])]
            )
        common = {
            "logging_level": logging.WARNING,
            "log_to_driver": False,
            "runtime_env": {"env_vars": env_vars},
        }
        try:
            if config.address is None:
                ray.init(
                    num_cpus=config.ray_cpus or os.cpu_count() or 1,
                    include_dashboard=False,
                    **common,
                )
            else:
                ray.init(address=config.address, **common)
        except Exception as err:  # ConnectionError, RuntimeError, ValueError: Ray's wording follows
            where = (
                f"the Ray cluster at --address {config.address!r}"
                if config.address
                else "a local Ray"
            )
            raise ConfigError(
                f"--backend ray: could not start or join {where} ({type(err).__name__}: {err})"
            ) from err
    try:
        # SPREAD: jobs over every node of a cluster rather than packed onto the first ones
        task = ray.remote(
            num_cpus=1,
            max_retries=RAY_MAX_RETRIES,
            retry_exceptions=False,
            scheduling_strategy="SPREAD",
        )
        task, group_task = task(_ray_job), task(_ray_cql_group)
        # every job of every unit is submitted at once; a job waits only for the results it takes
        # (its unit's data and, for experiment 3, its method's model), so Ray runs what is ready
        submitted = []
        for unit in units:
            data = task.remote(JobSpec("prepare", unit.domain, unit.seed), config)
            methods = [task.remote(spec, config, data) for spec in unit.method_specs()]
            method_of = dict(zip(unit.methods, methods))
            cqls = [
                group_task.remote(group, config, data,
                                  *[method_of.get(cql_model_name(s.name)) for s in group])
                for group in cql_groups(unit, config)
            ]
            references = [task.remote(spec, config, data) for spec in unit.reference_specs()]
            recoveries = [task.remote(spec, config, data, method_of[spec.name])
                          for spec in unit.recovery_specs()]
            folds = [task.remote(spec, config, data) for spec in unit.fold_specs()]
            fold_of = {(s.name, s.demonstrator): f for s, f in zip(unit.fold_specs(), folds)}
            exp4 = [*folds,
                    *[task.remote(spec, config, data, fold_of[(spec.name, spec.demonstrator)])
                      for spec in unit.adapt_specs()],
                    *[task.remote(spec, config, data) for spec in unit.exp4_reference_specs()]]
            submitted.append((unit, data, methods, cqls, references, recoveries, exp4))
        fetched = _gather_with_progress(
            [ref for _, data, *lists in submitted for ref in [data, *(r for refs in lists for r in refs)]],
            config,
        )

        def get(refs: list) -> list:  # what the bar fetched; ray.get raises a failed task's error
            return [fetched[r] if r in fetched else ray.get(r) for r in refs]

        outputs, rows = [], []
        for unit, data, methods, cqls, references, recoveries, exp4 in submitted:
            (data,), methods = get([data]), get(methods)
            cqls = [out for group in get(cqls) for out in group]
            references, recoveries, exp4 = get(references), get(recoveries), get(exp4)
            outputs.append(assemble(unit, data, methods, cqls, references, recoveries, exp4))
            specs = [
                JobSpec("prepare", unit.domain, unit.seed),
                *unit.method_specs(),
                *unit.cql_specs(),
                *unit.reference_specs(),
                *unit.recovery_specs(),
                *unit.exp4_specs(),
            ]
            done = [data, *methods, *cqls, *references, *recoveries, *exp4]
            rows += [_job_row(s, o) for s, o in zip(specs, done)]
        write_ray_jobs(config.out / "ray_jobs.json", rows, ray.nodes())
        return outputs
    finally:
        if started_here:
            ray.shutdown()


def _gather_with_progress(refs: list, config: ProtocolConfig) -> dict:
    """Every submitted Ray task's result, fetched as it finishes, with one bar of finished tasks
    out of all (a stacked CQL group is one task), its rate and the time left: the workers
    themselves draw no bars. Stops at the first failed task, whose error the caller's ``ray.get``
    then raises; returns ``{ref: result}`` of those fetched."""
    import ray

    fetched, pending = {}, list(refs)
    with tqdm(total=len(pending), desc="ray: jobs", unit="job", disable=config.no_progress) as bar:
        while pending:
            (ref,), pending = ray.wait(pending, num_returns=1)
            bar.update()
            try:
                fetched[ref] = ray.get(ref)
            except ray.exceptions.RayError:  # a task's error, or a worker lost
                break
    return fetched
