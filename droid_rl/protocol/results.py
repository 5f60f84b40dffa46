"""What a sweep's jobs, units and statistics hand on (docs/protocol.md "Execution backends"): a
finished job's result (:class:`JobResult`, :class:`MethodResult`), a finished unit's output
(:class:`UnitOutput`) and one domain's statistics (:class:`DomainAnalysis`).

Their records stay the rows of results.json (``domain``, ``seed``, ``experiment``, ``method``,
``demonstration``, ``demonstrator``, ``metric``, ``value``), which the statistics filter and
pool. Each class reads and writes the plain form the cache keeps on disk (:meth:`to_plain`,
:meth:`from_plain`), so that job and unit files written before these classes existed read back.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # analysis imports this module
    from droid_rl.protocol.analysis import Experiment3Pool

__all__ = ["DomainAnalysis", "JobResult", "MethodResult", "UnitOutput"]

#: a training-curve point: (name, step, value)
Curve = tuple[str, int, float]


@dataclass
class JobResult:
    """A finished reference-row or experiment-3 job: its records and training curves, its own
    run time (seconds; for a job read from the cache, the time it took when it ran), whether it
    was read from the cache and, on Ray, the node that ran it (``ray_jobs.json`` only)."""

    records: list[dict]
    curves: list[Curve] = field(default_factory=list)
    seconds: float = 0.0
    cached: bool = False
    node: str | None = None

    def to_plain(self) -> dict:
        """The job file's content (the node is where it ran, not what it computed: left out)."""
        return {"records": self.records, "curves": self.curves, "seconds": self.seconds,
                "cached": self.cached}

    @classmethod
    def from_plain(cls, doc: dict) -> JobResult:
        return cls(records=doc["records"], curves=[tuple(c) for c in doc["curves"]],
                   seconds=doc["seconds"], cached=doc["cached"])


@dataclass
class MethodResult(JobResult):
    """A finished method job: besides its records (experiments 1-2), its reward-recovery rows,
    its reward posterior's diagnostic (:func:`droid_rl.protocol.jobs.posterior_record`: domain,
    seed, method and the last logged :data:`~droid_rl.protocol.jobs.POSTERIOR_DIAGNOSTIC`
    values), what the domain keeps of its held-out paths for the figures and its trained model (a
    :class:`~droid_rl.evaluation.model.LearnedModel`, which experiment 3 relabels with)."""

    recovery: list[dict] = field(default_factory=list)
    posterior: dict = field(default_factory=dict)
    paths: dict = field(default_factory=dict)
    model: Any = None

    def to_plain(self) -> dict:
        """The job file's content: the model as its loss's state dict, on the CPU (so that a file
        written on a GPU loads anywhere)."""
        state = {k: v.cpu() for k, v in self.model.loss.state_dict().items()}
        return {"records": self.records, "recovery": self.recovery,
                "posterior": self.posterior, "paths": self.paths, "curves": self.curves,
                "seconds": self.seconds, "cached": self.cached, "model_state": state}

    @classmethod
    def from_plain(cls, doc: dict, model: Any = None) -> MethodResult:
        """``model``: the job's model, rebuilt from ``doc["model_state"]`` by the caller. Every
        method job file of this code has its posterior diagnostic (older ones have another
        method version, hence another cache key)."""
        base = JobResult.from_plain(doc)
        return cls(**{f.name: getattr(base, f.name) for f in dataclasses.fields(JobResult)},
                   recovery=doc["recovery"], posterior=doc["posterior"], paths=doc["paths"],
                   model=model)


@dataclass
class UnitOutput:
    """One (domain, seed) unit's output, assembled from its jobs' results
    (:func:`droid_rl.protocol.jobs.assemble`).

    ``posterior``: each method job's posterior diagnostic (:attr:`MethodResult.posterior`), in
    the order of the unit's methods (empty for a unit file written before it existed);
    ``features``: the heterogeneity test's ``[n, d]`` features and ``[n]`` demonstrator ids;
    ``seconds``: its jobs' time added up, ``stage_seconds`` the same per stage; ``jobs`` and
    ``cached_jobs``: how many jobs it has and how many were read from the cache;
    ``figure_summary``: what the domain keeps for its own figures
    (:meth:`~droid_rl.protocol.domains.Domain.figure_summary`), or ``None``; ``shaping``: the
    shaping-invariant reward recovery's records (droid_rl.protocol.reward_recovery), empty for a
    unit without recovery jobs; ``exp4``: Experiment 4's records (droid_rl.protocol.experiment4),
    likewise."""

    records: list[dict]
    recovery: list[dict]
    features: tuple[np.ndarray, np.ndarray]
    curves: list[Curve]
    seconds: float
    cached_jobs: int
    jobs: int
    stage_seconds: dict[str, float]
    figure_summary: dict | None = None
    posterior: list[dict] = field(default_factory=list)
    shaping: list[dict] = field(default_factory=list)
    exp4: list[dict] = field(default_factory=list)

    def to_plain(self) -> dict:
        """The unit file's content: everything but the training curves (they run to megabytes
        at full size and only feed ``--logger``), the feature arrays with their dtype. The figure
        summary keeps the key the first unit files (Mars's sols) gave it; ``shaping`` is there only
        where the unit has recovery jobs."""
        out = {"records": self.records, "recovery": self.recovery, "posterior": self.posterior,
               "seconds": self.seconds, "jobs": self.jobs, "stage_seconds": self.stage_seconds}
        if self.shaping:
            out["shaping"] = self.shaping
        if self.exp4:
            out["exp4"] = self.exp4
        if self.figure_summary is not None:
            out["sol_figure"] = self.figure_summary
        out["features"] = [
            {"dtype": str(a.dtype), "shape": list(a.shape), "data": a.ravel().tolist()}
            for a in self.features
        ]
        return out

    @classmethod
    def from_plain(cls, doc: dict) -> UnitOutput:
        """A unit read back from its file: no curves, every job counted as read from the
        cache; no posterior diagnostics where the file was written before they existed."""
        features = tuple(
            np.asarray(f["data"], dtype=f["dtype"]).reshape(f["shape"]) for f in doc["features"]
        )
        return cls(records=doc["records"], recovery=doc["recovery"], features=features,
                   curves=[], seconds=doc["seconds"], cached_jobs=doc["jobs"], jobs=doc["jobs"],
                   stage_seconds=doc["stage_seconds"], figure_summary=doc.get("sol_figure"),
                   posterior=doc.get("posterior", []), shaping=doc.get("shaping", []),
                   exp4=doc.get("exp4", []))


@dataclass
class DomainAnalysis:
    """Every statistic of one domain over its seeds (:func:`droid_rl.protocol.analysis.analyse`).

    ``paper`` / ``ablation``: experiment -> metric -> the Friedman + Nemenyi comparison
    (:class:`droid_rl.stats.MetricComparison`) of DROID with the baselines / the ablations;
    ``tables``: (experiment, "paper" or "ablation") -> metric -> its ``[blocks, methods]`` table;
    ``notes``: what the tests left out and why; ``assumptions``: experiment -> the Shapiro-Wilk
    and Levene rows; ``validity``: seed -> Experiment 3's validity check; ``experiment3_pool``:
    which seeds Experiment 3 pools and whether it counts
    (:class:`~droid_rl.protocol.analysis.Experiment3Pool`), ``experiment3_valid`` whether it
    counts (both ``None`` without Experiment 3); ``headroom``: experiment -> metric -> ceiling,
    floor, their separation and each method's share of the gap; ``heterogeneity``: the pairwise
    PERMANOVA; ``records``: the pooled records of every seed (Experiment 3's from the pooled seeds
    only); ``posterior``: the reward-posterior diagnostics, one per seed and method with a reward
    posterior (:attr:`UnitOutput.posterior`; none for units kept from before they were
    recorded)."""

    paper: dict
    ablation: dict
    tables: dict
    notes: list[str]
    assumptions: dict
    validity: dict
    experiment3_valid: bool | None
    experiment3_pool: Experiment3Pool | None
    headroom: dict
    heterogeneity: Any
    records: list[dict]
    posterior: list[dict]
