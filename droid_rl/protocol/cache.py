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
from droid_rl.protocol.experiments import DOMAINS

__all__ = [
    "JOB_VERSIONS",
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
UNIT_FORMAT = "droid-rl benchmark unit 1"


@dataclass(frozen=True)
class JobSpec:
    """One job of a unit: its data (``"prepare"``, never cached: it takes seconds), one method
    (``"method"``: training, experiments 1-2, reward recovery) or one experiment-3 run (``"cql"``:
    the method ``name``, or the true reward, relabelled for ``demonstrator``)."""

    kind: str
    domain: str
    seed: int
    name: str | None = None
    demonstrator: int | None = None

    @property
    def versions(self) -> dict[str, int]:
        if self.kind in ("method", "reference"):
            return {self.kind: JOB_VERSIONS[self.kind]}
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


def job_settings(kind: str, domain: str, config: ProtocolConfig) -> dict:
    """The settings a ``kind`` job of ``domain`` depends on: the config's results part without the
    sweep's extent (domains, seeds, which presets run), the statistics' permutations, the other
    domain's sizes and, for a method, the downstream CQL's (a rerun with other CQL settings reuses
    the trained methods)."""
    other = tuple(f"{d}_" for d in DOMAINS if d != domain)  # the other domains' sizes
    extent = ("domains", "seeds", "no_ablations", "cartpole_ablations", "anchors", "permutations")
    return {
        k: v
        for k, v in config.as_dict().items()
        if k not in extent
        and not k.startswith(other)
        and not (kind in ("method", "reference") and "cql" in k)
    }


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
) -> Path | None:
    """``CACHE/<domain>/seed<seed>/unit-<key>.json.gz``, or ``None`` without a cache. The key holds
    what the unit's output depends on: its settings (experiment 3's included), which methods and
    downstream runs it has, the job versions and the libraries' versions."""
    if config.cache is None:
        return None
    key = _key(
        {
            "domain": domain,
            "seed": seed,
            "settings": job_settings("cql", domain, config),
            "methods": methods,
            "cql_jobs": [list(r) for r in cql_runs],
            "versions": dict(JOB_VERSIONS),
            "libraries": library_versions(),
        }
    )
    return config.cache / domain / f"seed{seed}" / f"unit-{key}.json.gz"


def save_job(path: Path, out: dict) -> None:
    """Write a finished job's plain-data result atomically (a droid-rl checkpoint file:
    checksummed, loaded without pickled code)."""
    save_checkpoint(path, {"job": out})


def load_job(path: Path, rebuild=None) -> dict | None:
    """A cached job's result (``rebuild(out)`` applied, e.g. to turn a stored state dict back into
    a model), or ``None`` with a :class:`CacheWarning` when the file is damaged, so the job runs
    again and replaces it."""
    try:
        out = load_checkpoint(path)["job"]
        if rebuild is not None:
            out = rebuild(out)
    except (CheckpointError, KeyError, RuntimeError) as err:
        warnings.warn(
            f"--cache: ignoring the damaged entry {path} ({err}); running the job again",
            CacheWarning,
            stacklevel=2,
        )
        return None
    out["curves"] = [tuple(c) for c in out["curves"]]
    out["cached"] = True
    return out


# Finished units: beside its jobs' files, each (domain, seed) unit's output is kept as one small
# gzipped JSON file. A unit read back needs none of its jobs, so these files alone (git ignores the
# .pt job files) let a later run, on another day or machine, pool seeds that ran apart into one
# report: docs/reliability.md#running-the-protocol-in-pieces-unit-files.


def save_unit(path: Path, output: dict) -> None:
    """Write a unit's output (:func:`droid_rl.protocol.jobs.assemble`) as gzipped JSON, atomically:
    everything the results, report and figures use (the feature arrays keep their dtype), but not
    the training curves, which run to megabytes at full size and only feed ``--logger``."""
    plain = {k: v for k, v in output.items() if k not in ("features", "cached_jobs", "curves")}
    plain["features"] = [
        {"dtype": str(a.dtype), "shape": list(a.shape), "data": a.ravel().tolist()}
        for a in output["features"]
    ]
    body = json.dumps({"format": UNIT_FORMAT, "unit": plain}).encode()
    atomic_write_bytes(path, gzip.compress(body, mtime=0))


def load_unit(path: Path) -> dict | None:
    """A finished unit's output (with no training curves), or ``None`` with a
    :class:`CacheWarning` when the file is damaged, so the unit's jobs run (or are read from their
    own cache files) again and the file is replaced."""
    try:
        doc = json.loads(gzip.decompress(path.read_bytes()).decode("utf-8"))
        if doc.get("format") != UNIT_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {UNIT_FORMAT!r}")
        out = doc["unit"]
        out["features"] = tuple(
            np.asarray(f["data"], dtype=f["dtype"]).reshape(f["shape"]) for f in out["features"]
        )
        out["curves"], out["cached_jobs"] = [], out["jobs"]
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
