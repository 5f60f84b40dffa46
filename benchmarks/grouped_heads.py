"""Whether DROID's four per-action networks would run faster as one grouped computation.

At a state, DROID evaluates four networks on the same ``[16, 4096, F]`` per-action feature rows:
the reward's task and strategy parts (2 outputs each) and the Q head's task and strategy parts (1
output each); each is ``[state, features] -> 64 -> GELU -> 64 -> GELU -> k`` and a strategy part
has one member per demonstrator. The losses run them one after another
(:meth:`droid_rl.modules.ensemble.EnsembleMLP.forward_shared`, what the fast path runs). Grouped,
the four first layers are one matmul per state into ``[16, 4, 4096, 64]`` (each state's task and
its demonstrator's strategy weights side by side), GELU runs once over that, and the second and
output layers are one batched matmul each over the 64 (state, network) pairs (the output layers
padded to 2 columns), the biases added in place as the fast path does. Same arithmetic, fewer
and larger kernels, the rows read once.

This times, interleaved on one thread, forward and backward (the sum of every output) of both,
with the same weights, and checks that they compute the same outputs.

    python benchmarks/grouped_heads.py [--repeats 20] [--threads 1] [--profile]

``--profile`` also prints each variant's operators by self time (one forward and backward,
:mod:`torch.profiler`) and adds ``profile_ms`` (operator -> ms, the top 6 of each) to the JSON.

The last line printed is one JSON object: ``separate_ms``, ``grouped_ms`` (medians),
``speedup_grouped`` (the median ratio of adjacent runs, separate / grouped) and
``max_abs_diff_outputs``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch.nn.functional import gelu

from droid_rl.modules.ensemble import EnsembleMLP

STATES, ACTIONS, FEATURES, OBS, DEMOS, HIDDEN = 16, 4096, 13, 4, 8, (64, 64)
OUTPUTS = (2, 2, 1, 1)  # reward task, reward strategy, Q task, Q strategy
MEMBERS = (1, DEMOS, 1, DEMOS)


def grouped(nets: list[EnsembleMLP], obs: torch.Tensor, rows: torch.Tensor, member: torch.Tensor) -> list[torch.Tensor]:
    """The four networks as one computation: ``[B, 4, A, H]`` activations, one kernel per layer."""
    def stack(layer: int, k: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        ws, bs = [], []
        for net in nets:
            lin = net.layers[layer]
            w, b = lin.weight, lin.bias  # [E, in, out], [E, out]
            w, b = (w[member], b[member]) if lin.n_members > 1 else (w[0].expand(len(member), -1, -1),
                                                                      b[0].expand(len(member), -1))
            if k is not None and w.shape[-1] < k:  # pad a narrow output layer with zero columns
                w = torch.nn.functional.pad(w, (0, k - w.shape[-1]))
                b = torch.nn.functional.pad(b, (0, k - b.shape[-1]))
            ws.append(w)
            bs.append(b)
        return torch.stack(ws, 1), torch.stack(bs, 1)  # [B, 4, in, out], [B, 4, out]

    w1, b1 = stack(0)
    d = obs.shape[-1]
    base = torch.einsum("bd,bgdh->bgh", obs, w1[:, :, :d]) + b1  # the state part, [B, 4, H]
    h = torch.matmul(rows.unsqueeze(1), w1[:, :, d:]).add_(base.unsqueeze(2))  # [B, 4, A, H]
    h = gelu(h)
    w2, b2 = stack(1)
    h = gelu(torch.matmul(h, w2).add_(b2.unsqueeze(2)))
    w3, b3 = stack(2, k=max(OUTPUTS))
    out = torch.matmul(h, w3).add_(b3.unsqueeze(2))  # [B, 4, A, 2]
    return [out[:, g, :, :k] for g, k in enumerate(OUTPUTS)]


def separate(nets: list[EnsembleMLP], obs: torch.Tensor, rows: torch.Tensor, member: torch.Tensor) -> list[torch.Tensor]:
    return [net.forward_shared(obs, rows, member if net.n_members > 1 else None) for net in nets]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--profile", action="store_true", help="also print each variant's operators by self time")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    nets = [EnsembleMLP(e, OBS + FEATURES, k, HIDDEN) for e, k in zip(MEMBERS, OUTPUTS)]
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(STATES, OBS, generator=g)
    rows = torch.randn(STATES, ACTIONS, FEATURES, generator=g)
    member = torch.randint(0, DEMOS, (STATES,), generator=g)

    with torch.no_grad():
        diff = max(float((a - b).abs().max()) for a, b in zip(
            separate(nets, obs, rows, member), grouped(nets, obs, rows, member), strict=True))

    def run(fn) -> float:
        for net in nets:
            net.zero_grad(set_to_none=True)
        t = time.perf_counter()
        sum(o.sum() for o in fn(nets, obs, rows, member)).backward()
        return (time.perf_counter() - t) * 1e3

    for fn in (separate, grouped):
        run(fn)  # warm-up
    times = {"separate": [], "grouped": []}
    for i in range(args.repeats):
        order = ("separate", "grouped") if i % 2 == 0 else ("grouped", "separate")
        for name in order:
            times[name].append(run(separate if name == "separate" else grouped))
    profiles = {}
    if args.profile:
        from torch.profiler import profile

        for name, fn in (("separate", separate), ("grouped", grouped)):
            with profile() as prof:
                run(fn)
            top = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:6]
            profiles[name] = {e.key: round(e.self_cpu_time_total / 1000, 1) for e in top}
            print(name, profiles[name])
    out = {
        "separate_ms": round(statistics.median(times["separate"]), 2),
        "grouped_ms": round(statistics.median(times["grouped"]), 2),
        "speedup_grouped": round(statistics.median(
            a / b for a, b in zip(times["separate"], times["grouped"], strict=True)), 3),
        "max_abs_diff_outputs": diff,
        "threads": args.threads,
        **({"profile_ms": profiles} if profiles else {}),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
