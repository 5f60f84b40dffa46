"""One (domain, seed) unit of the protocol on a device, checked against the same unit of a report.

    python benchmarks/device_seed.py --device cuda [--domain mars] [--seed 0]
        [--reference docs/runs/protocol_full/results.json] [--out out/device_seed]
        [-- any flag of recipes/benchmark.py, e.g. --mars-iterations 100]

Runs the protocol (paper sizes unless flags after ``--`` say otherwise) for that one domain and
seed on ``--device`` in this process, then compares its ``results.json`` with the reference's on
the same (domain, seed) with :func:`droid_rl.protocol.agreement.agreement`: the same verdict of
DROID in every test, the same Experiment 3 validity, every metric mean within the standard error
of the difference (docs/speed.md, "Checking a run that is not bitwise exact"). The reference is the
kept CPU report by default, so ``--device cuda`` answers whether the GPU tells the CPU's story.

Writes the run's outputs and ``agreement.json`` (every verdict and mean, both runs) into ``--out``
and prints the rows that differ. The last line printed is one JSON object: ``device``,
``device_name``, ``wall_s`` (this unit, training to report), ``job_s`` (its jobs' summed time),
``peak_gpu_memory_gb`` (CUDA only), ``agree``, ``same_verdicts``, ``verdicts_differ``,
``verdicts``, ``means_within_se``, ``means_outside``, ``n_means``, ``same_validity``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from droid_rl.errors import ConfigError
from droid_rl.protocol import parse_args, run_protocol
from droid_rl.protocol.agreement import agreement

ROOT = Path(__file__).resolve().parents[1]


def parse(argv=None) -> tuple[argparse.Namespace, list[str]]:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="torch device of every network (default cuda)")
    p.add_argument("--domain", default="mars", choices=["cartpole", "mars"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reference", type=Path, default=ROOT / "docs" / "runs" / "protocol_full" / "results.json",
                   help="the results.json to compare with (default: the kept CPU report)")
    p.add_argument("--out", type=Path, default=Path("out/device_seed"))
    return p.parse_args(own), extra


def main(argv=None) -> dict:
    args, extra = parse(argv)
    if not args.reference.is_file():
        raise ConfigError(f"--reference: {args.reference} is not a results.json file")
    reference = json.loads(args.reference.read_text())
    config = parse_args(["--domains", args.domain, "--seeds", str(args.seed), "--device", args.device,
                         "--out", str(args.out), "--no-progress", *extra])
    cuda = torch.device(args.device).type == "cuda"
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    results = run_protocol(config)
    wall = time.perf_counter() - t
    timings = json.loads((args.out / "timings.json").read_text())
    check = agreement(reference, results)
    (args.out / "agreement.json").write_text(json.dumps(check, indent=1) + "\n")

    differ = [r for r in check["verdicts"] if r["reference"] != r["other"]]
    outside = [r for r in check["means"] if not r["within"]]
    for field, (a, b) in check["config_differences"].items():
        print(f"config differs: {field}: {a!r} (reference) against {b!r}")
    for r in differ:
        print(f"verdict differs: {r['experiment']} {r['method']} {r['metric']}: {r['reference']} "
              f"(p {r['reference_p']:.3g}) -> {r['other']} (p {r['other_p']:.3g})")
    for r in outside:
        print(f"mean outside its s.e.: {r['experiment']} {r['method']} {r['metric']}: "
              f"{r['reference_mean']:.4g} -> {r['other_mean']:.4g} (difference {r['difference']:.3g}, "
              f"s.e. {r['difference_se']:.3g})")
    for domain, seeds in check["validity"].items():
        for seed, v in seeds.items():
            print(f"Experiment 3 validity, {domain} seed {seed}: {v['reference']} -> {v['other']}")
    summary = {
        "device": args.device,
        "device_name": torch.cuda.get_device_name(torch.device(args.device)) if cuda else "cpu",
        "domain": args.domain,
        "seed": args.seed,
        "wall_s": round(wall, 1),
        "job_s": round(timings[args.domain], 1),
        "peak_gpu_memory_gb": round(torch.cuda.max_memory_allocated() / 1e9, 3) if cuda else None,
        "agree": check["agree"],
        "same_verdicts": check["same_verdicts"],
        "verdicts_differ": len(differ),
        "verdicts": len(check["verdicts"]),
        "means_within_se": check["means_within_se"],
        "means_outside": len(outside),
        "n_means": len(check["means"]),
        "same_validity": check["same_validity"],
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    try:
        main()
    except ConfigError as err:
        sys.exit(f"error: {err}")
