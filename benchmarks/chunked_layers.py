"""Whether evaluating the Mars networks in cache-sized chunks would speed up their elementwise work.

The fast DROID step spends about a third of its time outside matmuls, most of it in GELU over
``[16, 4096, 64]`` activations (docs/speed.md). If that time were memory traffic, evaluating the
network one state at a time (``[4096, 64]``, 1 MB, which stays in cache) would cut it. This times,
interleaved, on one thread:

- GELU over the whole block against GELU over its 16 per-state chunks;
- a per-demonstrator hidden layer + GELU + layer, forward, whole (``bmm``) against per state (``mm``);
- the same forward and backward;
- GELU's tanh approximation over the whole block, for scale only: it is another function, and
  the networks keep the exact GELU.

    python benchmarks/chunked_layers.py [--repeats 30] [--threads 1]

A loop that allocates a fresh 16.7 MB block per call gets it from new pages (glibc hands blocks
that large to ``mmap``), and faulting those pages in costs more than the GELU itself. So that the
loop measures the arithmetic, the benchmark first raises glibc's ``mmap`` threshold
(``mallopt``), where the C library has it, and every variant reuses its memory.

The last line printed is one JSON object with the medians in ms and the ratios ``chunked_gelu``,
``chunked_forward`` and ``chunked_forward_backward`` (chunked / whole: above 1 means chunking is
slower) and ``gelu_bytes_per_ns`` (bytes read and written per ns by the whole-block GELU).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import statistics
import time

import torch
from torch.nn.functional import gelu

STATES, ACTIONS, HIDDEN = 16, 4096, 64
_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def reuse_large_blocks() -> bool:
    """Serve blocks up to 1 GB from the heap rather than fresh ``mmap`` pages (glibc only)."""
    try:
        return bool(ctypes.CDLL(None).mallopt(_M_MMAP_THRESHOLD, 1 << 30))
    except (AttributeError, OSError):
        return False


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    reused = reuse_large_blocks()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(STATES, ACTIONS, HIDDEN, generator=g)
    w = torch.randn(STATES, HIDDEN, HIDDEN, generator=g) / HIDDEN ** 0.5
    xg = x.clone().requires_grad_()

    def fb_whole() -> None:
        torch.bmm(gelu(torch.bmm(xg, w)), w).sum().backward()

    def fb_chunked() -> None:
        for i in range(STATES):
            torch.mm(gelu(torch.mm(xg[i], w[i])), w[i]).sum().backward()

    cases = {
        "gelu_whole": lambda: gelu(x),
        "gelu_chunked": lambda: [gelu(x[i]) for i in range(STATES)],
        "gelu_tanh_whole": lambda: gelu(x, approximate="tanh"),
        "forward_whole": lambda: torch.bmm(gelu(torch.bmm(x, w)), w),
        "forward_chunked": lambda: [torch.mm(gelu(torch.mm(x[i], w[i])), w[i]) for i in range(STATES)],
        "forward_backward_whole": fb_whole,
        "forward_backward_chunked": fb_chunked,
    }
    times = {k: [] for k in cases}
    for f in cases.values():
        f()  # warm-up
    for _ in range(args.repeats):
        for name, f in cases.items():
            t = time.perf_counter()
            f()
            times[name].append((time.perf_counter() - t) * 1e3)
    ms = {k: round(statistics.median(v), 3) for k, v in times.items()}
    for k, v in ms.items():
        print(f"{k:>26}: {v:8.3f} ms")
    out = {
        "ms": ms,
        "chunked_gelu": round(ms["gelu_chunked"] / ms["gelu_whole"], 3),
        "chunked_forward": round(ms["forward_chunked"] / ms["forward_whole"], 3),
        "chunked_forward_backward": round(ms["forward_backward_chunked"] / ms["forward_backward_whole"], 3),
        "gelu_bytes_per_ns": round(2 * x.numel() * 4 / (ms["gelu_whole"] * 1e6), 2),
        "tanh_gelu_speedup": round(ms["gelu_whole"] / ms["gelu_tanh_whole"], 3),
        "threads": args.threads,
        "heap_reused": reused,
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
