"""``droid-rl relabel``: a trained model's learned reward written into demonstrations
(``next/reward``), the reward posterior's mean or, with ``--reward-source q``, the Q-implied
reward ``r_Q`` (docs/method.md, "The Q-implied reward r_Q"), for offline RL on it. Its own module,
so that the command line's module stays one concept: ``add_relabel_parser`` adds the subcommand,
``run_relabel`` runs it."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

from droid_rl.errors import ConfigError

__all__ = ["add_relabel_parser", "run_relabel"]


def add_relabel_parser(sub, data_options: list[tuple[str, dict]]) -> argparse.ArgumentParser:
    """The ``relabel`` subcommand's parser, in ``sub`` (``data_options``: the command line's
    shared data flags)."""
    rl = sub.add_parser(
        "relabel", help="write a trained model's learned reward into demonstrations (next/reward)",
        description="Relabel demonstrations with a trained model's learned reward, for offline RL "
        "on it (droid_rl.data.LearnedRewardTransform), and save them as a demonstration folder "
        "(droid_rl.data.load_demonstrations loads it). The reward of each transition is the "
        "reward posterior's mean at its state and action (AVRIL-type methods: droid, avril_single, "
        "...) or, with --reward-source q, the reward the learned Q values imply, "
        "Q(s, a) - gamma (1 - terminated) V(s'), read at the transition's next state "
        "(docs/method.md, 'The Q-implied reward r_Q'; IQ-Learn's only reward).")
    rl.add_argument("--model", type=Path, required=True,
                    help="a model file (droid-rl train --data ... --out model.pt, or save_method)")
    rl.add_argument("--data", required=True, metavar="FOLDER_OR_MINARI_ID",
                    help="the demonstrations to relabel: a demonstration folder or a local Minari "
                         "dataset id")
    rl.add_argument("--out", type=Path, required=True, help="the demonstration folder to write")
    rl.add_argument("--demonstrator", type=_relabel_demonstrator, default="own",
                    help="whose reward: own (each transition's own demonstrator, default), task "
                         "(the shared task part: reward distillation for the posterior, policy "
                         "distillation for q) or an id")
    rl.add_argument("--reward-source", choices=["posterior", "q"], default=None,
                    help="posterior = the reward posterior's mean (the default for AVRIL-type "
                         "methods); q = the Q-implied reward r_Q (the default, and only reward, "
                         "of iq_learn)")
    for flag in ("--demonstrator-field", "--last-action"):
        rl.add_argument(flag, **dict(data_options)[flag])
    rl.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    rl.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return rl


def _relabel_demonstrator(text: str) -> int | str:
    word = text.strip().lower()
    if word in ("own", "task"):
        return word
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 'own', 'task' or a demonstrator id (0, 1, ...), got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a demonstrator id >= 0, 'own' or 'task', got {text!r}")
    return v


def run_relabel(args: argparse.Namespace, load_data: Callable) -> int:
    """``relabel``: the data with ``next/reward`` = the model's learned reward, saved as a folder
    (``load_data``: the command line's data loader, as ``droid-rl train --data`` reads data)."""
    from droid_rl.data import (
        LearnedRewardTransform,
        relabel_rewards,
        save_demonstrations,
    )
    from droid_rl.evaluation import LearnedModel
    from droid_rl.methods import load_method

    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    if args.out.exists() and not args.overwrite:
        raise ConfigError(f"--out: {args.out} already exists; pass --overwrite to replace it")
    if not args.model.is_file():
        raise ConfigError(f"--model: {args.model} is not a file; expected a model file "
                          "(droid-rl train --data ... --out model.pt)")
    model = LearnedModel(load_method(args.model))
    # every reward check (the method has this reward, 'task' is there) before the data is read
    transform = LearnedRewardTransform(model, args.demonstrator, source=args.reward_source)
    t = time.perf_counter()
    demos, n_actions, names = load_data(args.data, args.demonstrator_field, args.last_action)
    relabelled = relabel_rewards(demos, transform)
    meta = {"relabelled_from": str(args.data), "model": str(args.model),
            "method": model.method_name, "reward_source": transform.source,
            "reward_demonstrator": args.demonstrator,
            "demonstrators": [n if isinstance(n, (int, str)) else str(n) for n in names]}
    path = save_demonstrations(relabelled, args.out, n_actions=int(n_actions),
                               overwrite=args.overwrite, metadata=meta)
    reward = relabelled["next", "reward"]
    log(f"relabelled {len(relabelled)} transitions with {model.method_name}'s "
        f"{'posterior-mean' if transform.source == 'posterior' else 'Q-implied'} reward "
        f"(demonstrator {args.demonstrator}): mean {reward.mean().item():.4g}, range "
        f"[{reward.min().item():.4g}, {reward.max().item():.4g}] ({time.perf_counter() - t:.1f} s)")
    log(f"wrote {path} (droid_rl.data.load_demonstrations loads it)")
    return 0
