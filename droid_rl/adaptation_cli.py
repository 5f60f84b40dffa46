"""``droid-rl adapt``: a new demonstrator joins a trained model file (droid_rl.adaptation).

The command's parser and body, apart from :mod:`droid_rl.cli` (which wires them in), so that the
command line's module stays one concept: ``add_adapt_parser`` adds the subcommand,
``run_adapt`` runs it. Every check comes before the data is read, and nothing is written before
the end (docs/bad_inputs.md).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

from droid_rl.errors import ConfigError

__all__ = ["add_adapt_parser", "run_adapt"]


def add_adapt_parser(sub, data_options: list[tuple[str, dict]]) -> argparse.ArgumentParser:
    """Add ``adapt`` to the subparsers ``sub``; ``data_options`` are ``train --data``'s
    ``(flag, argparse keywords)``, of which it takes ``--demonstrator-field`` and
    ``--last-action``. Returns the subparser (its ``func`` is for the caller to set)."""
    ad = sub.add_parser(
        "adapt", help="a new demonstrator joins a trained model (a new model file)",
        description="Rank the model's demonstrators by the mean log-likelihood of the new "
        "demonstrator's actions under each one's policy (whose style is the newcomer's closest "
        "to), then train one more member, demonstrator N, on the new data alone with the method's "
        "own loss: a strategy member on the frozen task parts (DROID, MSRD, distilling "
        "ablations), a new member from scratch where a network has no task part (AVRIL Single, "
        "BC, IQ-Learn), or the one pooled model fine-tuned (AVRIL Batch, BC Pooled). The old "
        "members are frozen and --model is not changed; the new model file loads with "
        "droid_rl.methods.load_method and can be adapted again (docs/own_data.md).")
    ad.add_argument("--model", type=Path, required=True,
                    help="the trained model file (droid-rl train --data ... --out model.pt, or "
                         "save_method)")
    ad.add_argument("--data", required=True, metavar="FOLDER_OR_MINARI_ID",
                    help="the new demonstrator's episodes: a demonstration folder or a local "
                         "Minari dataset id (every demonstrator id in it is the newcomer)")
    ad.add_argument("--out", type=Path, required=True, help="the model file to write")
    ad.add_argument("--iterations", type=int, default=300,
                    help="adaptation steps (default 300)")
    ad.add_argument("--batch-size", type=int, default=None,
                    help="transitions per step (default min(256, transitions))")
    ad.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    ad.add_argument("--seed", type=int, default=0,
                    help="seed of the new member's initial weights and of the sampling (default 0)")
    for flag in ("--demonstrator-field", "--last-action"):
        ad.add_argument(flag, **dict(data_options)[flag])
    ad.add_argument("--quiet", action="store_true", help="print nothing but errors")
    ad.set_defaults(last_action="repeat")
    return ad


def run_adapt(args: argparse.Namespace, load_data: Callable) -> int:
    """``adapt``: the closest known demonstrators, then the model with the new one, saved.

    ``load_data(source, demonstrator_field, last_action) -> (demos, n_actions, names)`` reads
    ``--data`` as ``droid-rl train --data`` does (the CLI's ``_load_data``).
    """
    import torch

    from droid_rl.adaptation import (
        ADAPT_BATCH_SIZE,
        adapt_loss,
        check_adaptable,
        closest_demonstrator,
        describe_adaptation,
    )
    from droid_rl.evaluation import LearnedModel
    from droid_rl.methods import load_method, save_method
    from droid_rl.model_file import load_model
    from droid_rl.validation import check_int, check_number, check_positive_int

    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    # everything is checked before the data is read, and nothing is written before the end
    if args.out.is_dir():
        raise ConfigError(f"--out: {args.out} is a folder; expected the path of the model file to "
                          "write")
    if not args.model.is_file():
        raise ConfigError(f"--model: {args.model} is not a file; expected a model file "
                          "(droid-rl train --data ... --out model.pt, or save_method)")
    loss = load_method(args.model)
    cfg = check_adaptable(loss)
    iterations = check_positive_int("--iterations", args.iterations)
    batch_size = None if args.batch_size is None else check_positive_int("--batch-size",
                                                                         args.batch_size)
    lr = check_number("--lr", args.lr, minimum=0.0, min_open=True)
    seed = check_int("--seed", args.seed, minimum=0)
    extra = dict(load_model(args.model)[0].get("extra") or {})
    model = LearnedModel(loss)
    n_old = int(loss.build_config["build"]["n_demonstrators"])
    old_names = extra.get("demonstrators")
    if not isinstance(old_names, list) or len(old_names) != n_old:
        old_names = list(range(n_old))
    t = time.perf_counter()
    demos, n_actions, names = load_data(args.data, args.demonstrator_field, args.last_action)
    if int(n_actions) != model.n_actions:
        raise ConfigError(f"n_actions: --data {args.data} has {int(n_actions)} actions, the model "
                          f"{model.n_actions}; expected demonstrations of the model's action set")
    ranking = closest_demonstrator(model, demos)  # checks the data against the model
    # the data's own name for its one demonstrator, else where it came from
    new_name = names[0] if len(names) == 1 and isinstance(names[0], str) else str(args.data)
    log(f"data: {demos.shape[0]} transitions, {len(torch.unique(demos['episode']))} episodes of "
        f"the new demonstrator {new_name!r} ({time.perf_counter() - t:.1f} s)")
    if cfg.per_demonstrator:
        log("closest known demonstrators (mean log-likelihood per step of the new data's actions "
            "under each one's policy, best first):")
        for member, ll in ranking:
            log(f"  {member} ({old_names[member]}): {ll:.4f}")
    else:
        log(f"{cfg.name} is pooled, one policy for everyone: mean log-likelihood per step of the "
            f"new data's actions {ranking[0][1]:.4f}")
    log(f"adapting: {describe_adaptation(cfg)}")
    t = time.perf_counter()
    batch = batch_size or min(ADAPT_BATCH_SIZE, demos.shape[0])
    new = adapt_loss(loss, demos, iterations=iterations, batch_size=batch, lr=lr, seed=seed,
                     progress=not args.quiet)
    after = closest_demonstrator(LearnedModel(new), demos)
    mine = dict(after)[n_old if cfg.per_demonstrator else 0]  # a pooled model has one member
    history = new.adaptation_history
    log(f"trained demonstrator {n_old} ({new_name}): {iterations} steps of batch {batch} in "
        f"{time.perf_counter() - t:.1f} s, final loss {history[-1]['loss']:.4g}; its mean "
        f"log-likelihood of the new data {mine:.4f}")
    demonstrators = [n if isinstance(n, (int, str)) else str(n) for n in old_names] + [new_name]
    adapted = list(extra.get("adapted") or []) + [
        {"demonstrator": n_old, "data": str(args.data), "iterations": iterations,
         "batch_size": batch, "lr": lr, "seed": seed, "from_model": str(args.model)}]
    path = save_method(args.out, new, **{**extra, "demonstrators": demonstrators,
                                         "adapted": adapted})
    log(f"wrote {path} (droid_rl.methods.load_method loads it)")
    return 0
