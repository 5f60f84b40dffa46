"""Peak resident memory of one Mars unit of the protocol (one seed, every job), job by job.

The unit runs through the local backend's own ``run_unit`` (data job, every method, every
downstream CQL run, the reference rows, then the unit's assembly), in this process, at the paper's
data sizes (163 sols of 256 x 256 cells, 8 planners) unless told otherwise. Only the optimiser
steps can be shortened (``--iterations``, ``--cql-iterations``): the memory a job holds is set by
the data, the networks and the batch, not by how many steps it takes (check it by running two
step counts).

Before each job the kernel's high-water mark of this process is reset (``/proc/self/clear_refs``,
Linux), so each job's figure is the most it held while it ran, including everything the jobs
before it left resident. (The reset also resets ``getrusage``'s ``ru_maxrss``, which reads the same
mark.)

    python benchmarks/mars_memory.py [--iterations 20] [--cql-iterations 20] [--seed 0]

The last line printed is one JSON object: ``peak_rss_gb`` (the unit's peak, GB = 1e9 bytes),
``peak_job`` (the job that reached it), ``jobs`` (every job's peak) and the sizes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from droid_rl.protocol import ProtocolConfig, backends
from droid_rl.protocol import jobs as jobs_module
from droid_rl.protocol.cache import JobSpec
from droid_rl.protocol.jobs import build_graph, run_job

_CLEAR_REFS = Path("/proc/self/clear_refs")
_STATUS = Path("/proc/self/status")


def reset_peak() -> None:
    """Set the process's high-water mark (VmHWM) back to its current resident size."""
    _CLEAR_REFS.write_text("5")


def peak_bytes() -> int:
    """The process's resident high-water mark since the last :func:`reset_peak`, in bytes."""
    for line in _STATUS.read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024  # the kernel reports kB
    raise RuntimeError("no VmHWM line in /proc/self/status")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=20, help="method training steps (paper 1000)")
    p.add_argument("--cql-iterations", type=int, default=20, help="CQL steps (paper 1000)")
    p.add_argument("--sols", type=int, default=163)
    p.add_argument("--planners", type=int, default=8)
    p.add_argument("--no-ablations", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    if not _CLEAR_REFS.exists():
        sys.exit(
            "error: this benchmark reads the kernel's high-water mark (/proc/self/clear_refs, Linux)"
        )
    config = ProtocolConfig.paper(
        domains=("mars",),
        seeds=(args.seed,),
        mars_sols=args.sols,
        mars_planners=args.planners,
        mars_iterations=args.iterations,
        mars_cql_iterations=args.cql_iterations,
        no_ablations=args.no_ablations,
        no_progress=True,
    )
    (unit,) = build_graph(config)
    jobs: list[dict] = []
    t0 = time.perf_counter()

    def measured(spec: JobSpec, *inputs) -> dict:
        reset_peak()
        t = time.perf_counter()
        out = run_job(spec, *inputs)
        label = " ".join(str(x) for x in (spec.kind, spec.name, spec.demonstrator) if x is not None)
        jobs.append(
            {
                "job": label,
                "peak_rss_gb": round(peak_bytes() / 1e9, 3),
                "seconds": round(time.perf_counter() - t, 1),
            }
        )
        print(
            f"{label:<32} peak {jobs[-1]['peak_rss_gb']:6.3f} GB  {jobs[-1]['seconds']:7.1f} s",
            flush=True,
        )
        reset_peak()  # what follows the last job is the unit's assembly
        return out

    # the local backend's own unit runner, each of its jobs measured (Mars's CQL runs one at a
    # time, through the job module's run_job)
    backends.run_job = jobs_module.run_job = measured
    try:
        backends.run_unit(unit, config)
    finally:
        backends.run_job = jobs_module.run_job = run_job
    jobs.append({"job": "assemble", "peak_rss_gb": round(peak_bytes() / 1e9, 3), "seconds": 0.0})

    top = max(jobs, key=lambda j: j["peak_rss_gb"])
    result = {
        "peak_rss_gb": top["peak_rss_gb"],
        "peak_job": top["job"],
        "target_gb": 3.0,
        "sols": args.sols,
        "planners": args.planners,
        "iterations": args.iterations,
        "cql_iterations": args.cql_iterations,
        "ablations": not args.no_ablations,
        "seconds": round(time.perf_counter() - t0, 1),
        "jobs": jobs,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
