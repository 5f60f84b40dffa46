"""The job cache (``--cache DIR``, docs/reliability.md, section 4): finished jobs and finished units
on disk, so that a stopped sweep resumes where it stopped and seeds run apart pool into one report.

A cache entry is keyed by its :class:`JobSpec` (which job), the settings it depends on (read from
the :class:`~droid_rl.protocol.config.ProtocolConfig`), the numerical libraries' versions and the
explicit version of its job kind in :data:`JOB_VERSIONS`.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from droid_rl.checkpoint import atomic_write_bytes, load_checkpoint, save_checkpoint
from droid_rl.errors import CheckpointError
from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.results import JobResult, UnitOutput

__all__ = [
    "EXP4_KINDS",
    "EXP4_VERSION",
    "JOB_VERSIONS",
    "RECOVERY_VERSION",
    "UNIT_FORMAT",
    "CacheWarning",
    "JobSpec",
    "job_path",
    "job_settings",
    "load_job",
    "load_unit",
    "save_job",
    "save_unit",
    "unit_path",
]

#: The version of each job kind's code. Bump ``"method"`` when a change alters what a method job
#: returns (its data, training, experiments 1-2 or reward recovery: droid_rl.protocol.jobs and
#: .domains, or the library code they run), ``"cql"`` when a change alters experiment 3 only
#: (droid_rl.downstream, relabelling, the CQL objective, the downstream data), ``"reference"``
#: when a change alters the reference rows (droid_rl.evaluation.reference, the scoring). A CQL
#: job's key holds the method and CQL versions, as it reads a method's model. A bumped version
#: starts fresh entries instead of mixing two codes.
#: History: method 2, cql 2 — Enhancement 1 averaged over actions; experiment 3 on the
#: downstream data (CartPole coverage) with the negated-reward validity runs. method 3 —
#: Enhancement 1 anchored at the demonstrated action's own KL; a method job returns its reward
#: posterior's diagnostic.
JOB_VERSIONS = {"method": 3, "cql": 2, "reference": 1}
#: The version of the shaping-invariant recovery jobs' code (droid_rl.protocol.reward_recovery,
#: droid_rl.evaluation.shaping, .episodic_shaping). Apart from :data:`JOB_VERSIONS`, whose every
#: entry is in every unit's key: a unit without recovery jobs keeps the key it had before they
#: existed.
RECOVERY_VERSION = 1
#: The version of Experiment 4's jobs' code (droid_rl.protocol.experiment4, droid_rl.adaptation),
#: apart from :data:`JOB_VERSIONS` for the same reason.
EXP4_VERSION = 1
#: Experiment 4's job kinds: a method trained on a fold, its adaptation to the fold's new
#: demonstrators, a reference row on their test episodes
EXP4_KINDS = ("fold", "adapt", "exp4_reference")
UNIT_FORMAT = "droid-rl benchmark unit 1"


@dataclass(frozen=True)
class JobSpec:
    """One job of a unit: its data (``"prepare"``, never cached: it takes seconds), one method
    (``"method"``: training, experiments 1-2, reward recovery), one reference row
    (``"reference"``), one method's shaping-invariant reward recovery (``"recovery"``, which reads
    that method's model) or one experiment-3 run (``"cql"``: the method ``name``, or the true
    reward, relabelled for ``demonstrator``)."""

    kind: str
    domain: str
    seed: int
    name: str | None = None
    demonstrator: int | None = None

    @property
    def versions(self) -> dict[str, int]:
        if self.kind in ("method", "reference"):
            return {self.kind: JOB_VERSIONS[self.kind]}
        if self.kind == "recovery":
            return {"method": JOB_VERSIONS["method"], "recovery": RECOVERY_VERSION}
        if self.kind in EXP4_KINDS:
            base = "reference" if self.kind == "exp4_reference" else "method"
            return {base: JOB_VERSIONS[base], "exp4": EXP4_VERSION}
        return {k: JOB_VERSIONS[k] for k in ("method", "cql")}


class CacheWarning(UserWarning):
    """A ``--cache`` entry could not be read and its job (or unit) runs again."""


def library_versions() -> dict[str, str]:
    """The numerical libraries a result depends on, by version."""
    import scipy
    import tensordict
    import torch
    import torchrl

    return {lib.__name__: lib.__version__ for lib in (torch, np, scipy, tensordict, torchrl)}


# the shared settings that say which units a sweep has and how it is analysed, not what a job
# computes
_EXTENT = ("domains", "seeds", "no_ablations", "anchors", "shaping_recovery", "q_reward_row",
           "exp4", "permutations")
# the shared settings that change experiment 3 only
_EXPERIMENT3 = ("no_cql",)


def job_settings(kind: str, domain: str, config: ProtocolConfig) -> dict:
    """The settings a ``kind`` job of ``domain`` depends on: the config's results part without the
    sweep's extent (domains, seeds, which methods run), the statistics' permutations and the other
    domains' settings and, for a method, the downstream CQL's (a rerun with other CQL settings
    reuses the trained methods). Flat, as in results.json's ``config``."""
    method = kind in ("method", "reference", "recovery", *EXP4_KINDS)
    settings = config.settings(domain)
    own = settings.flat(("sizes", "cql", "cql_data"), experiment3=not method)
    domains_keys = {k for s in config.domain_settings.values() for k in s.flat()}
    shared = {
        k: v
        for k, v in config.as_dict().items()
        if k not in domains_keys and k not in _EXTENT and not (method and k in _EXPERIMENT3)
    }
    return {**shared, **own}


def _key(doc: dict) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:20]


def job_path(spec: JobSpec, config: ProtocolConfig) -> Path | None:
    """``CACHE/<domain>/seed<seed>/<kind>-<method>[-<demonstrator>]-<key>.pt``, or ``None`` without
    a cache (and for a ``prepare`` job)."""
    if config.cache is None or spec.kind == "prepare":
        return None
    who = [] if spec.demonstrator is None else [spec.demonstrator]
    key = _key(
        {
            "kind": spec.kind,
            "domain": spec.domain,
            "seed": spec.seed,
            "name": spec.name,
            "demonstrator": who,
            "settings": job_settings(spec.kind, spec.domain, config),
            "versions": spec.versions,
            "libraries": library_versions(),
        }
    )
    label = "-".join([spec.kind, spec.name, *map(str, who), key])
    return config.cache / spec.domain / f"seed{spec.seed}" / f"{label}.pt"


def unit_path(
    domain: str,
    seed: int,
    config: ProtocolConfig,
    methods: list[str],
    cql_runs: list[tuple[str, int]],
    recoveries: list[str] = (),
    exp4: list = (),
) -> Path | None:
    """``CACHE/<domain>/seed<seed>/unit-<key>.json.gz``, or ``None`` without a cache. The key holds
    what the unit's output depends on: its settings (experiment 3's included), which methods,
    downstream runs and recovery jobs it has, the job versions and the libraries' versions (the
    recovery jobs and their version only where it has some, so that a unit without them keeps its
    earlier key; Experiment 4's jobs likewise)."""
    if config.cache is None:
        return None
    doc = {
        "domain": domain,
        "seed": seed,
        "settings": job_settings("cql", domain, config),
        "methods": methods,
        "cql_jobs": [list(r) for r in cql_runs],
        "versions": dict(JOB_VERSIONS),
        "libraries": library_versions(),
    }
    if recoveries:
        doc["recovery_jobs"] = list(recoveries)
        doc["recovery_version"] = RECOVERY_VERSION
    if exp4:
        doc["exp4_jobs"] = [list(j) for j in exp4]
        doc["exp4_version"] = EXP4_VERSION
    key = _key(doc)
    return config.cache / domain / f"seed{seed}" / f"unit-{key}.json.gz"


def save_job(path: Path, out: dict) -> None:
    """Write a finished job's plain-data result (:meth:`JobResult.to_plain`) atomically (a
    droid-rl checkpoint file: checksummed, loaded without pickled code)."""
    save_checkpoint(path, {"job": out})


def load_job(path: Path, rebuild=JobResult.from_plain) -> JobResult | None:
    """A cached job's result: ``rebuild`` of its plain data (its curves as tuples, marked as read
    from the cache), e.g. :meth:`MethodResult.from_plain` with its model rebuilt from the stored
    state dict; or ``None`` with a :class:`CacheWarning` when the file is damaged, so the job runs
    again and replaces it."""
    try:
        doc = load_checkpoint(path)["job"]
        doc["curves"], doc["cached"] = [tuple(c) for c in doc["curves"]], True
        out = rebuild(doc)
    except (CheckpointError, KeyError, RuntimeError, TypeError) as err:
        warnings.warn(
            f"--cache: ignoring the damaged entry {path} ({err}); running the job again",
            CacheWarning,
            stacklevel=2,
        )
        return None
    return out


# Finished units: beside its jobs' files, each (domain, seed) unit's output is kept as one small
# gzipped JSON file. A unit read back needs none of its jobs, so these files alone (git ignores the
# .pt job files) let a later run, on another day or machine, pool seeds that ran apart into one
# report: docs/reliability.md#running-the-protocol-in-pieces-unit-files.


def save_unit(path: Path, output: UnitOutput) -> None:
    """Write a unit's output (:func:`droid_rl.protocol.jobs.assemble`) as gzipped JSON, atomically:
    everything the results, report and figures use (:meth:`UnitOutput.to_plain`)."""
    body = json.dumps({"format": UNIT_FORMAT, "unit": output.to_plain()}).encode()
    atomic_write_bytes(path, gzip.compress(body, mtime=0))


def load_unit(path: Path) -> UnitOutput | None:
    """A finished unit's output (with no training curves), or ``None`` with a
    :class:`CacheWarning` when the file is damaged, so the unit's jobs run (or are read from their
    own cache files) again and the file is replaced."""
    try:
        doc = json.loads(gzip.decompress(path.read_bytes()).decode("utf-8"))
        if doc.get("format") != UNIT_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {UNIT_FORMAT!r}")
        out = UnitOutput.from_plain(doc["unit"])
    except (
        OSError,
        EOFError,
        zlib.error,
        UnicodeDecodeError,
        ValueError,
        KeyError,
        TypeError,
        AttributeError,
    ) as err:
        warnings.warn(
            f"--cache: ignoring the damaged unit file {path} ({type(err).__name__}: "
            f"{err}); running the unit again",
            CacheWarning,
            stacklevel=2,
        )
        return None
    return out
