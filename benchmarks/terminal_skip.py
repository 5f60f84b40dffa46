"""What skipping terminal next states saves on Mars-sized batches (CQL and DROID training steps).

Both losses multiply the value of a terminal next state by 0, so they run their next-state networks
on the non-terminal rows only. Mars episodes are 2 steps, so half the transitions end an episode,
and each row is 4096 actions wide. This script times one optimisation step (forward, backward,
Adam) on a Mars-shaped batch (obs 9, 4096 actions, 13 features, batch 16, every other transition
terminal) against the same batch with every transition marked non-terminal, which costs what
evaluating every row costs (the implementation before the skip). The two are interleaved after a
warm-up; figures are medians.

    python benchmarks/terminal_skip.py [--steps 15] [--warmup 3] [--threads 1]

The last line printed is one JSON object with ``speedup_cql`` and ``speedup_droid`` (time with
every row evaluated / time with the skip) and the milliseconds behind them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings

import torch
from tensordict import TensorDict

from droid_rl.downstream import return_support
from droid_rl.methods import build_loss
from droid_rl.modules.distributional import make_cql_actor
from droid_rl.objectives.cql import DistributionalCQLLoss

OBS_DIM, N_ACTIONS, FEATURES, BATCH, N_DEMO = 9, 4096, 13, 16, 8


def make_batch(generator: torch.Generator) -> TensorDict:
    """A Mars-shaped batch ``[16]``: every other transition ends its (2-step) episode."""
    done = (torch.arange(BATCH) % 2 == 1).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.randn(BATCH, OBS_DIM, generator=generator),
            "action_features": torch.randn(BATCH, N_ACTIONS, FEATURES, generator=generator),
            "action": torch.randint(0, N_ACTIONS, (BATCH,), generator=generator),
            "demonstrator": torch.arange(BATCH) % N_DEMO,
            ("next", "observation"): torch.randn(BATCH, OBS_DIM, generator=generator),
            ("next", "action_features"): torch.randn(BATCH, N_ACTIONS, FEATURES, generator=generator),
            ("next", "action"): torch.randint(0, N_ACTIONS, (BATCH,), generator=generator),
            ("next", "reward"): torch.rand(BATCH, 1, generator=generator),
            ("next", "terminated"): done,
            ("next", "done"): done,
        },
        batch_size=[BATCH],
    )


def all_live(batch: TensorDict) -> TensorDict:
    out = batch.clone()
    out["next", "terminated"] = torch.zeros_like(out["next", "terminated"])
    out["next", "done"] = torch.zeros_like(out["next", "done"])
    return out


def make_step(loss: torch.nn.Module):
    optim = torch.optim.Adam(loss.parameters(), lr=1e-4)

    def step(batch: TensorDict) -> None:
        out = loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()

    return step


def median_ms(step, batches: dict[str, TensorDict], steps: int, warmup: int) -> dict[str, float]:
    times = {k: [] for k in batches}
    for i in range(warmup + steps):
        for name, batch in batches.items():  # interleaved: load from other processes hits both
            t = time.perf_counter()
            step(batch)
            if i >= warmup:
                times[name].append(time.perf_counter() - t)
    return {k: 1000 * statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=15, help="timed steps per variant")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps per variant")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    warnings.filterwarnings("ignore")
    g = torch.Generator().manual_seed(0)
    batch = make_batch(g)
    batches = {"skip": batch, "every_row": all_live(batch)}

    v_min, v_max = return_support(batch["next", "reward"], 0.99, horizon=2)
    actor = make_cql_actor(OBS_DIM, N_ACTIONS, feature_dim=FEATURES, n_atoms=51, v_min=v_min, v_max=v_max)
    cql = median_ms(make_step(DistributionalCQLLoss(actor, gamma=0.99)), batches, args.steps, args.warmup)
    droid = build_loss("droid", n_demonstrators=N_DEMO, obs_dim=OBS_DIM, n_actions=N_ACTIONS, feature_dim=FEATURES)
    dro = median_ms(make_step(droid), batches, args.steps, args.warmup)
    for name, ms in (("cql", cql), ("droid", dro)):
        print(f"{name}: {ms['every_row']:.0f} ms evaluating every row, {ms['skip']:.0f} ms skipping terminal rows")
    print(json.dumps({
        "speedup_cql": round(cql["every_row"] / cql["skip"], 3),
        "speedup_droid": round(dro["every_row"] / dro["skip"], 3),
        "cql_ms": {k: round(v, 1) for k, v in cql.items()},
        "droid_ms": {k: round(v, 1) for k, v in dro.items()},
    }))


if __name__ == "__main__":
    main()
