"""One Mars training step, the reference against the fast path (DROID, AVRIL Batch, Mars CQL).

The losses have one path, the fast one: each network evaluated only at the actions its terms read
(docs/speed.md). The reference is the tests' oracle, ``tests/avril_reference.py`` for DROID and
AVRIL Batch (every network at every action, with the ensemble layers' old kernels and, under the
terminal mask, the terminal next states skipped: as the losses ran before the fast path), and
``tests/cql_reference.py`` for CQL, imported from there, so that the benchmark times the very
computation the tests hold the losses to. Both run on the Mars-shaped batch of
``benchmarks/terminal_skip.py`` (16 transitions, 8 demonstrators, 4096 actions, 13 features, every
other transition terminal): one optimisation step is forward, backward and Adam.

Before timing, the two paths compute the loss and its gradient on the same batch and the same
weights; ``max_rel_diff_loss`` / ``max_rel_diff_grad`` are the largest differences, relative to the
largest reference entry (over every loss entry, and over every parameter's gradient). The timed
steps of the two paths are interleaved (other processes slow both alike) after a warm-up, and a
speedup is the median over repeats of (reference time / fast time) of adjacent steps.

    python benchmarks/mars_step.py [--steps 10] [--warmup 2] [--threads 1] [--device cpu]
        [--extra-methods avril_single,msrd] [--variants bf16,compile,reference-kernels]
        [--variant-methods droid,cql] [--profile]

``--variants`` times opt-in variants of the fast step against the plain fast step, interleaved in
the same way, for the methods of ``--variant-methods`` (default DROID): ``bf16`` (the forward under
bfloat16 autocast), ``compile`` (the forward under :func:`torch.compile`) and
``reference-kernels`` (the fast path's evaluations, each network only at the actions its terms
read, run with the reference's kernels: plain matmul and bias add, and BLAS for the narrow
output layers; :func:`droid_rl.modules.ensemble.reference_kernels` on the loss; CQL's network has
no ensemble layers, so this variant leaves it as it is). Which kernels are faster
depends on the CPU and its BLAS (docs/speed.md).

``--profile`` also prints, for one fast DROID and one fast CQL step, the operators by self time
(:mod:`torch.profiler`), and the JSON gains ``profile_ms``: per step, the milliseconds of matmuls,
GELU (forward and backward) and everything else, and ``droid_max_speedup_matmuls_only`` /
``cql_max_speedup_matmuls_only``: the reference step over the fast step's matmul time, the most
a fast path keeping those matmuls could gain.

The last line printed is one JSON object: ``speedup_droid``, ``speedup_cql``,
``speedup_avril_batch``, ``max_rel_diff_loss``, ``max_rel_diff_grad``, the medians in ms,
``droid_gflops_per_s`` (matmul FLOPs of one fast DROID step, counted by
``torch.utils.flop_counter``, over its median time) and ``fp32_matmul_gflops_per_s`` (a 1024^3 fp32
matmul) with ``fp32_layer_gflops_per_s`` (one 64 x 64 layer over 16 x 4096 rows, the shape that
dominates a step); ``droid_floor_ms`` is those FLOPs at the 1024^3 rate and
``droid_max_speedup_at_floor`` the reference DROID step over it: the most an exact float32 fast
path could gain here.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from droid_rl.downstream import return_support
from droid_rl.methods import build_loss
from droid_rl.modules.distributional import make_cql_actor
from droid_rl.modules.ensemble import reference_kernels
from droid_rl.objectives.cql import DistributionalCQLLoss

try:  # run as a script: benchmarks/ is on the path
    from terminal_skip import BATCH, FEATURES, N_ACTIONS, N_DEMO, OBS_DIM, make_batch
except ImportError:  # imported from the repository root
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from terminal_skip import BATCH, FEATURES, N_ACTIONS, N_DEMO, OBS_DIM, make_batch
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
# the reference steps: the tests' oracles
from avril_reference import ReferenceAVRILLoss
from cql_reference import ReferenceCQLLoss


def _total(out: TensorDict) -> torch.Tensor:
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def make_step(loss: torch.nn.Module, *, bf16: bool = False, compiled: bool = False,
              old_kernels: bool = False):
    """One optimisation step; ``bf16``: the forward under bfloat16 autocast; ``compiled``: the
    forward under :func:`torch.compile`; ``old_kernels``: the forward with the reference's
    kernels, which its backward follows (all three opt-in variants of the fast path)."""
    optim = torch.optim.Adam(loss.parameters(), lr=1e-4)
    forward = torch.compile(loss) if compiled else loss

    def step(batch: TensorDict) -> None:
        with contextlib.ExitStack() as stack:  # the kernels are picked in the forward
            if bf16:
                device = batch.device.type if batch.device else "cpu"
                stack.enter_context(torch.autocast(device, dtype=torch.bfloat16))
            if old_kernels:
                stack.enter_context(reference_kernels(loss))
            total = _total(forward(batch))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()

    return step


def differences(reference: torch.nn.Module, fast: torch.nn.Module,
                batch: TensorDict) -> tuple[float, float]:
    """``(max relative loss difference, max relative gradient difference)`` on one batch."""
    outs, grads = [], []
    for loss in (reference, fast):
        out = loss(batch.clone())
        params = [p for p in loss.parameters() if p.requires_grad]
        g = torch.autograd.grad(_total(out), params, allow_unused=True)
        outs.append(out)
        grads.append([torch.zeros_like(p) if gi is None else gi for p, gi in zip(params, g)])
    keys = [k for k in list(outs[0].keys()) if k.startswith("loss_")]
    ref = torch.stack([outs[0][k].detach() for k in keys])
    got = torch.stack([outs[1][k].detach() for k in keys])
    dl = float((ref - got).abs().max() / ref.abs().max())
    scale = max(float(g.abs().max()) for g in grads[0])
    dg = max(float((a - b).abs().max()) for a, b in zip(*grads)) / scale
    return dl, dg


def time_pair(steps: dict, batch: TensorDict, n: int, warmup: int) -> dict:
    """Interleaved timing of ``{"reference": step, "fast": step}``; medians in ms and the median
    of adjacent-step ratios."""
    times = {k: [] for k in steps}
    for i in range(warmup + n):
        for name, step in steps.items():
            t = time.perf_counter()
            step(batch)
            if i >= warmup:
                times[name].append(time.perf_counter() - t)
    ratios = [r / f for r, f in zip(times["reference"], times["fast"])]
    return {
        "reference_ms": round(1000 * statistics.median(times["reference"]), 1),
        "fast_ms": round(1000 * statistics.median(times["fast"]), 1),
        "speedup": round(statistics.median(ratios), 3),
    }


def matmul_gflops(m: int, k: int, n: int, device: str, repeats: int = 10) -> float:
    a, b = torch.randn(m, k, device=device), torch.randn(k, n, device=device)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        if device != "cpu":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return 2 * m * k * n / best / 1e9


def step_flops(loss: torch.nn.Module, batch: TensorDict) -> int:
    """Matmul FLOPs of one forward + backward."""
    with FlopCounterMode(display=False) as counter:
        _total(loss(batch.clone())).backward()
    loss.zero_grad(set_to_none=True)
    return counter.get_total_flops()


def profile_step(step, batch: TensorDict, name: str) -> dict:
    """One profiled step after a warm-up: the top operators printed, and the self time in ms of
    matmuls, of GELU (forward and backward) and of the rest."""
    from torch.profiler import profile

    step(batch)
    with profile() as prof:
        step(batch)
    events = prof.key_averages()
    print(f"profile of one fast {name} step:")
    print(events.table(sort_by="self_cpu_time_total", row_limit=12))
    groups = {"matmul": 0.0, "gelu": 0.0, "other": 0.0}
    for e in events:
        kind = ("matmul" if e.key in ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm",
                                      "aten::addmv_", "aten::addmv")
                else "gelu" if e.key in ("aten::gelu", "aten::gelu_backward") else "other")
        groups[kind] += e.self_cpu_time_total / 1000
    return {k: round(v, 1) for k, v in groups.items()}


def _pair(make) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The reference and the fast loss with the same weights (each its own copy, for its own
    optimiser)."""
    fast = make()
    reference = copy.deepcopy(fast)
    if isinstance(fast, DistributionalCQLLoss):
        return ReferenceCQLLoss(reference), fast
    # terminal next states skipped, as the losses ran before the fast path and as docs/speed.md's
    # figures were measured
    return ReferenceAVRILLoss(reference, skip_terminal=True), fast


def _cql_loss(v_min: float, v_max: float, device: torch.device) -> DistributionalCQLLoss:
    """Mars CQL, its target network apart from the online one, as after training."""
    loss = DistributionalCQLLoss(
        make_cql_actor(OBS_DIM, N_ACTIONS, feature_dim=FEATURES, n_atoms=51, v_min=v_min,
                       v_max=v_max),
        gamma=0.99).to(device)
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.01 * torch.randn_like(p))
    return loss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10, help="timed steps per path")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps per path")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    parser.add_argument("--extra-methods", default="", help="also time these presets of "
                        "droid_rl.methods.METHODS (a comma list, e.g. avril_single,msrd)")
    parser.add_argument("--variants", default="", help="also time the fast step with these "
                        "opt-ins against plain fast: a comma list of bf16, compile, "
                        "reference-kernels")
    parser.add_argument("--variant-methods", default="droid", help="the timed methods the "
                        "variants run on (a comma list of droid, avril_batch, cql and the "
                        "--extra-methods)")
    parser.add_argument("--profile", action="store_true", help="also profile one fast DROID and "
                        "one fast CQL step (operators by self time)")
    args = parser.parse_args()
    known = {"bf16", "compile", "reference-kernels"}
    chosen = list(filter(None, args.variants.split(",")))
    if set(chosen) - known:
        parser.error(f"--variants: unknown {sorted(set(chosen) - known)}; known: {sorted(known)}")
    extra = list(filter(None, args.extra_methods.split(",")))
    timed = {"droid", "avril_batch", "cql", *extra}
    on = list(filter(None, args.variant_methods.split(",")))
    if set(on) - timed:
        parser.error(f"--variant-methods: {sorted(set(on) - timed)} not timed; timed: "
                     f"{sorted(timed)}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    warnings.filterwarnings("ignore")
    device = torch.device(args.device)
    batch = make_batch(torch.Generator().manual_seed(0)).to(device)

    v_min, v_max = return_support(batch["next", "reward"].cpu(), 0.99, horizon=2)
    makers = {
        "droid": lambda: build_loss("droid", n_demonstrators=N_DEMO, obs_dim=OBS_DIM,
                                    n_actions=N_ACTIONS, feature_dim=FEATURES, device=device),
        "avril_batch": lambda: build_loss("avril_batch", n_demonstrators=N_DEMO, obs_dim=OBS_DIM,
                                          n_actions=N_ACTIONS, feature_dim=FEATURES, device=device),
        "cql": lambda: _cql_loss(v_min, v_max, device),
    }
    for method in extra:
        makers[method] = lambda method=method: build_loss(
            method, n_demonstrators=N_DEMO, obs_dim=OBS_DIM, n_actions=N_ACTIONS,
            feature_dim=FEATURES, device=device)
    result, diffs, profiles = {}, [], {}
    flops = None
    for name, make in makers.items():
        torch.manual_seed(0)
        reference, fast = _pair(make)
        diffs.append(differences(reference, fast, batch))
        if name == "droid":
            flops = step_flops(fast, batch)
        steps = {"reference": make_step(reference), "fast": make_step(fast)}
        result[name] = r = time_pair(steps, batch, args.steps, args.warmup)
        if args.profile and name in ("droid", "cql"):
            profiles[name] = profile_step(steps["fast"], batch, name)
        print(f"{name}: reference {r['reference_ms']} ms, fast {r['fast_ms']} ms, speedup "
              f"{r['speedup']} (loss diff {diffs[-1][0]:.1e}, grad diff {diffs[-1][1]:.1e})",
              flush=True)
    variants = {}
    for variant in chosen:
        for method in on:
            torch.manual_seed(0)
            plain = makers[method]()
            other = copy.deepcopy(plain)
            kw = {"bf16": variant == "bf16", "compiled": variant == "compile",
                  "old_kernels": variant == "reference-kernels"}
            t = time_pair({"reference": make_step(plain), "fast": make_step(other, **kw)}, batch,
                          args.steps, max(args.warmup, 1))
            v = variants.setdefault(method, {})[variant] = {
                "fast_ms": t["reference_ms"], f"{variant}_ms": t["fast_ms"],
                "speedup_over_fast": t["speedup"]}
            print(f"{method} {variant}: {v}", flush=True)
    matmul_rate = matmul_gflops(1024, 1024, 1024, args.device)
    # the step's matmul FLOPs at the large-matmul rate: no exact fp32 step can be faster, so
    # reference / floor bounds the speedup any such fast path can reach on this machine
    floor_ms = flops / (matmul_rate * 1e9) * 1000
    print(json.dumps({
        "speedup_droid": result["droid"]["speedup"],
        "speedup_cql": result["cql"]["speedup"],
        "speedup_avril_batch": result["avril_batch"]["speedup"],
        "max_rel_diff_loss": max(d[0] for d in diffs),
        "max_rel_diff_grad": max(d[1] for d in diffs),
        "droid_gflops_per_s": round(flops / (result["droid"]["fast_ms"] / 1000) / 1e9, 2),
        "droid_gflop_per_step": round(flops / 1e9, 2),
        "fp32_matmul_gflops_per_s": round(matmul_rate, 1),
        "droid_floor_ms": round(floor_ms, 1),
        "droid_max_speedup_at_floor": round(result["droid"]["reference_ms"] / floor_ms, 2),
        "fp32_layer_gflops_per_s": round(matmul_gflops(BATCH * N_ACTIONS, 64, 64, args.device), 1),
        **{f"speedup_{m}": r["speedup"] for m, r in result.items()
           if m not in ("droid", "cql", "avril_batch")},
        "ms": result,
        "variants": variants,
        **({"profile_ms": profiles,
            # the reference step over the fast step's matmul time alone: what a fast path that
            # kept these matmuls and made everything else free would gain (same run, same load)
            "droid_max_speedup_matmuls_only": round(
                result["droid"]["reference_ms"] / profiles["droid"]["matmul"], 2),
            "cql_max_speedup_matmuls_only": round(
                result["cql"]["reference_ms"] / profiles["cql"]["matmul"], 2)} if profiles else {}),
        "device": args.device,
        "threads": args.threads,
    }))


if __name__ == "__main__":
    main()
