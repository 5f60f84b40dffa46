"""How the cost of a DROID step grows with the number of demonstrators N.

Times one forward + backward of the DROID loss (batch 256, CartPole sizes: obs 4, 2 actions, two
hidden layers of 64) for N = 1, 4, 16 and 64, and a naive baseline of 16 separate AVRIL models
stepped in a Python loop, all interleaved in one run (medians over repeats). Also reports the
achieved GFLOP/s of the N = 64 step next to a large fp32 matmul measured in the same run.

    python benchmarks/strategy_scaling.py [--repeats 200]

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict

from droid_rl.methods import build_loss
from droid_rl.training import total_loss

BATCH, OBS, ACTIONS, HIDDEN = 256, 4, 2, (64, 64)


def batch(n_demonstrators: int, generator: torch.Generator) -> TensorDict:
    def obs():
        return torch.randn(BATCH, OBS, generator=generator)

    def act():
        return torch.randint(0, ACTIONS, (BATCH,), generator=generator)

    return TensorDict(
        {
            "observation": obs(),
            "action": act(),
            "demonstrator": torch.randint(0, n_demonstrators, (BATCH,), generator=generator),
            "next": {
                "observation": obs(),
                "action": act(),
                "terminated": torch.zeros(BATCH, 1, dtype=torch.bool),
                "done": torch.zeros(BATCH, 1, dtype=torch.bool),
            },
        },
        batch_size=[BATCH],
    )


def step(loss, data) -> None:
    loss.zero_grad(set_to_none=True)
    total_loss(loss(data)).backward()


def mlp_flops(n_rows: int, widths: list[int]) -> int:
    """Forward multiply-adds x 2 of an MLP on ``n_rows`` inputs."""
    return sum(2 * n_rows * a * b for a, b in zip(widths[:-1], widths[1:]))


def droid_step_flops() -> int:
    """Forward + backward (~3x forward) flops of one DROID step: 4 networks at s, 2 Q nets at s'."""
    reward = mlp_flops(BATCH, [OBS, *HIDDEN, 2 * ACTIONS])
    q = mlp_flops(BATCH, [OBS, *HIDDEN, ACTIONS])
    forward = 2 * reward + 2 * q + 2 * q  # task + strategy reward; task + strategy Q at s and s'
    return 3 * forward


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)

    cases = {}
    for n in (1, 4, 16, 64):
        cases[f"droid_n{n}"] = (build_loss("droid", n_demonstrators=n, obs_dim=OBS, n_actions=ACTIONS), batch(n, gen))
    loop_models = [build_loss("avril_batch", n_demonstrators=1, obs_dim=OBS, n_actions=ACTIONS) for _ in range(16)]
    loop_data = batch(16, gen)
    loop_parts = [loop_data[loop_data["demonstrator"] == i] for i in range(16)]

    def loop_step() -> None:
        # the naive way: one model per demonstrator, each on its own demonstrator's transitions
        for model, part in zip(loop_models, loop_parts):
            step(model, part)

    big = torch.randn(2048, 2048)
    timings: dict[str, list[float]] = {name: [] for name in [*cases, "loop_n16", "matmul"]}
    for _ in range(10):  # warm-up
        for loss, data in cases.values():
            step(loss, data)
        loop_step()
    for _ in range(args.repeats):
        for name, (loss, data) in cases.items():
            t = time.perf_counter()
            step(loss, data)
            timings[name].append(time.perf_counter() - t)
        t = time.perf_counter()
        loop_step()
        timings["loop_n16"].append(time.perf_counter() - t)
    for _ in range(max(5, args.repeats // 20)):
        t = time.perf_counter()
        big @ big
        timings["matmul"].append(time.perf_counter() - t)

    ms = {name: 1e3 * statistics.median(v) for name, v in timings.items()}
    for name, value in ms.items():
        print(f"{name:>10}: {value:8.3f} ms")
    result = {
        "ratio_n64_over_n1": ms["droid_n64"] / ms["droid_n1"],
        "loop_over_vectorized_n16": ms["loop_n16"] / ms["droid_n16"],
        "step_ms": {k: round(v, 4) for k, v in ms.items() if k != "matmul"},
        "gflops_n64_step": droid_step_flops() / (ms["droid_n64"] * 1e-3) / 1e9,
        "gflops_matmul_2048": 2 * 2048**3 / (ms["matmul"] * 1e-3) / 1e9,
        "threads": torch.get_num_threads(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
