"""Time one optimisation step of DistributionalCQLLoss against TorchRL's DiscreteCQLLoss.

One step = loss forward, backward of ``loss_qvalue + loss_cql``, ``Adam.step()`` and a
``SoftUpdate`` of the target network. Ours: 51 atoms, dueling, double Q. TorchRL's
``DiscreteCQLLoss`` on a ``QValueActor`` around ``torchrl.modules.MLP`` with the same hidden layers
and activation (GELU).
CartPole sizes (obs 4, 2 actions), batch 256, two hidden layers of 64, CPU.

The two steps are interleaved (ours, theirs, ours, ...) after a warm-up so that load from other
processes hits both alike; figures are medians over ``--steps`` steps each.

A third entry, ``ours_foreach``, is our loss with the target update ``train_cql`` uses,
:class:`~droid_rl.objectives.target.ForeachSoftUpdate` (bitwise TorchRL's ``SoftUpdate``, in one
lerp), against our loss with TorchRL's ``SoftUpdate``. ``--compile`` adds ``ours_compiled``: that
step (forward, backward, Adam, target update) as one ``torch.compile`` function, and the JSON gains
``speedup_compiled`` (ours_foreach / ours_compiled, paired like the other speedup) and
``compiled_max_abs_diff_params``: after the same batches in the same order, the largest difference
between the two runs' parameters (compiled kernels round differently, so the runs drift apart;
they are not bitwise equal).

    python benchmarks/cql_step.py [--steps 300] [--warmup 50] [--threads 1] [--compile]

The last line printed is one JSON object:
``{"ratio_vs_torchrl_discrete_cql": ours/theirs (of the medians), "speedup_foreach_soft_update":
ours/ours_foreach (the median of the ratios of steps timed in the same iteration),
"ours_ms": ..., "ours_foreach_ms": ..., "torchrl_ms": ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DiscreteCQLLoss, SoftUpdate

from droid_rl.modules.distributional import make_cql_actor
from droid_rl.objectives.cql import DistributionalCQLLoss
from droid_rl.objectives.target import ForeachSoftUpdate

OBS_DIM, N_ACTIONS, BATCH, HIDDEN = 4, 2, 256, (64, 64)


def make_batch(batch: int, generator: torch.Generator) -> TensorDict:
    """A random CartPole-sized batch of transitions ``[batch]`` with ~5% terminal next states."""
    return TensorDict(
        {
            "observation": torch.randn(batch, OBS_DIM, generator=generator),
            "action": torch.randint(0, N_ACTIONS, (batch,), generator=generator),
            ("next", "observation"): torch.randn(batch, OBS_DIM, generator=generator),
            ("next", "reward"): torch.rand(batch, 1, generator=generator),
            ("next", "terminated"): torch.rand(batch, 1, generator=generator) < 0.05,
            ("next", "done"): torch.rand(batch, 1, generator=generator) < 0.05,
        },
        batch_size=[batch],
    )


def make_step(loss: nn.Module, updater_cls: type = SoftUpdate, compile: bool = False):
    """One optimisation step of ``loss``: forward, backward, Adam, soft target update
    (``compile``: the whole step as one ``torch.compile`` function)."""
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    updater = updater_cls(loss, tau=0.005)

    def step(batch: TensorDict) -> None:
        out = loss(batch)
        total = out["loss_qvalue"] + out["loss_cql"]
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        updater.step()

    return torch.compile(step) if compile else step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="timed steps per loss")
    parser.add_argument("--warmup", type=int, default=50, help="untimed steps per loss")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--compile", action="store_true",
                        help="also time our whole step (with ForeachSoftUpdate) under torch.compile")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    warnings.filterwarnings("ignore")

    def our_loss() -> DistributionalCQLLoss:
        torch.manual_seed(0)
        return DistributionalCQLLoss(
            make_cql_actor(
                OBS_DIM, N_ACTIONS, n_atoms=51, v_min=-10.0, v_max=10.0, dueling=True, hidden=HIDDEN
            ),
            double=True,
        )

    spec = Categorical(N_ACTIONS)
    mlp = MLP(
        in_features=OBS_DIM,
        out_features=N_ACTIONS,
        num_cells=list(HIDDEN),
        activation_class=nn.GELU,
    )
    theirs = DiscreteCQLLoss(
        QValueActor(mlp, in_keys=["observation"], spec=spec), action_space=spec
    )
    losses = {"ours_foreach": our_loss()}
    steps = {"ours": make_step(our_loss()), "torchrl": make_step(theirs),
             "ours_foreach": make_step(losses["ours_foreach"], ForeachSoftUpdate)}
    if args.compile:
        losses["ours_compiled"] = our_loss()
        steps["ours_compiled"] = make_step(losses["ours_compiled"], ForeachSoftUpdate, compile=True)

    gen = torch.Generator().manual_seed(0)
    batches = [make_batch(BATCH, gen) for _ in range(16)]
    times: dict[str, list[float]] = {name: [] for name in steps}
    for i in range(args.warmup + args.steps):
        batch = batches[i % len(batches)]
        # alternate which goes first so that neither always runs right after the other's caches
        order = list(steps) if i % 2 == 0 else list(steps)[::-1]
        for name in order:
            data = batch.clone()
            t0 = time.perf_counter()
            steps[name](data)
            elapsed = time.perf_counter() - t0
            if i >= args.warmup:
                times[name].append(elapsed * 1e3)

    ours_ms = statistics.median(times["ours"])
    torchrl_ms = statistics.median(times["torchrl"])
    foreach_ms = statistics.median(times["ours_foreach"])

    def speedup(slow: str, fast: str) -> float:
        """The median ratio of the two steps timed in the same iteration (robust to load that
        changes during the run, unlike a ratio of medians)."""
        return round(statistics.median(a / b for a, b in zip(times[slow], times[fast], strict=True)), 3)

    extra = {}
    if args.compile:
        compiled_ms = statistics.median(times["ours_compiled"])
        # the same batches in the same order: how far rounding has moved the compiled run
        diff = max(float((a - b).abs().max()) for a, b in zip(
            losses["ours_foreach"].parameters(), losses["ours_compiled"].parameters(), strict=True))
        extra.update({"speedup_compiled": speedup("ours_foreach", "ours_compiled"),
                      "ours_compiled_ms": round(compiled_ms, 3), "compiled_max_abs_diff_params": diff})
    print(
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, cpus={os.cpu_count()}, "
        f"batch={BATCH}, hidden={HIDDEN}, steps={args.steps} (+{args.warmup} warm-up) each"
    )
    for name in steps:
        q = statistics.quantiles(times[name], n=10)
        print(
            f"{name:>12}: median {statistics.median(times[name]):.3f} ms  "
            f"p10 {q[0]:.3f}  p90 {q[-1]:.3f}"
        )
    print(
        json.dumps(
            {
                "ratio_vs_torchrl_discrete_cql": round(ours_ms / torchrl_ms, 3),
                "speedup_foreach_soft_update": speedup("ours", "ours_foreach"),
                "ours_ms": round(ours_ms, 3),
                "ours_foreach_ms": round(foreach_ms, 3),
                "torchrl_ms": round(torchrl_ms, 3),
                **extra,
            }
        )
    )


if __name__ == "__main__":
    main()
