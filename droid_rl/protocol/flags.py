"""The benchmark's command-line flags (``recipes/benchmark.py``, ``droid-rl benchmark``) and
their translation into a :class:`~droid_rl.protocol.config.ProtocolConfig`: ``--quick`` picks the
:meth:`~ProtocolConfig.quick` preset, otherwise :meth:`~ProtocolConfig.paper`, and every flag
given overrides its field. Each registered domain's flags, ``--<domain>-<field>``, are made from
its settings dataclass (:func:`domain_flags`): names, types, choices, defaults and help."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path

from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import (
    CQL_FIELDS,
    DomainSettings,
    check_cql_settings,
    domain_names,
    get_domain,
)
from droid_rl.protocol.experiments import BACKENDS, LOGGERS

__all__ = ["build_parser", "parse_args"]

DESCRIPTION = (
    "The paper's experimental protocol (docs/protocol.md, supplement §§2-3): every "
    "method, three experiments, Friedman/Nemenyi and PERMANOVA statistics, one report. "
    "On your own demonstrations: droid-rl benchmark --data ID [ID ...] (its flags: "
    "droid-rl benchmark --data x --help; docs/own_data.md)."
)


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """Every flag; a size left unset (``None``) takes the chosen preset's value."""
    p = argparse.ArgumentParser(prog=prog, description=DESCRIPTION)
    p.add_argument(
        "--quick",
        action="store_true",
        help="small sizes and few iterations (a few minutes on 2 cores)",
    )
    p.add_argument("--out", type=Path, default=Path("out/benchmark"), help="output folder")
    p.add_argument("--domains", nargs="+", choices=domain_names(), default=None)
    p.add_argument(
        "--seeds", nargs="+", type=int, default=None, help="seeds (default 0 1 2; quick 0)"
    )
    p.add_argument("--no-ablations", action="store_true", help="Mars: skip Ablations 1-6")
    p.add_argument(
        "--no-cql",
        action="store_true",
        help="skip experiment 3 (the downstream CQL): experiments 1-2, ablations, "
        "heterogeneity and reward recovery only",
    )
    p.add_argument(
        "--anchors",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="train the anchors beyond the paper (bc, bc_pooled, iq_learn) on every domain and "
        "seed and compare DROID with them in a section of their own (default: on at the paper's "
        "sizes, off with --quick)",
    )
    p.add_argument(
        "--shaping-recovery",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="beyond the paper: score every learned reward, the reward head and the Q-implied "
        "reward r_Q alike, by figures that potential shaping cannot move (CartPole: EPIC "
        "distance and episode-return r; Mars: path-return r and the demonstrated path's rank), "
        "with their own Friedman / Nemenyi tests (default: on; --no-shaping-recovery rebuilds "
        "reports kept from before it existed)",
    )
    p.add_argument(
        "--q-reward-row",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="beyond the paper: experiment 3's row 'DROID (Q-implied reward)', CQL on DROID's "
        "r_Q, compared with DROID's reward head and IQ-Learn's reward apart from the paper's "
        "counts (default: on; --no-q-reward-row rebuilds reports kept from before it existed)",
    )
    p.add_argument(
        "--exp4",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="beyond the paper: Experiment 4, a new demonstrator: demonstrators held out in folds, "
        "the task parts scored zero-shot and every method adapted to 1, 3 and 10 of the new "
        "demonstrator's episodes (default: on; --no-exp4 rebuilds reports kept from before it "
        "existed)",
    )
    for name in domain_names():
        domain = get_domain(name)
        domain_flags(
            p.add_argument_group(f"{domain.label} settings (defaults: full / quick)"),
            domain.settings_type,
        )
    p.add_argument(
        "--lr",
        type=float,
        default=None,
        help="Adam learning rate of every method, baselines and DROID alike (Table 1: 1e-4)",
    )
    g = p.add_argument_group(
        "experiment 3's downstream CQL (each flag sets every domain's; --<domain>-cql-... one "
        "domain's; defaults: docs/protocol.md, Calibration)")
    g.add_argument("--cql-lr", type=float, default=None, help="Adam learning rate")
    g.add_argument("--cql-weight", type=float, default=None,
                   help="weight of the conservative term, for every reward of a domain alike")
    g.add_argument("--cql-reward-scale", choices=("none", "max"), default=None,
                   help="rescale every relabelled reward (learned or true) into [-1, 1] before "
                        "CQL ('max'), or use it as learned ('none')")
    p.add_argument(
        "--permutations", type=int, default=None, help="PERMANOVA permutations (999 / 199)"
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (1: measured faster on shared cores for these networks)",
    )
    p.add_argument(
        "--device",
        default=None,
        help="torch device of every network, methods and CQL alike ('cpu', the default; 'cuda')",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    g = p.add_argument_group("execution and tracking (never change results.json)")
    g.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="keep every finished job (a method, a downstream CQL run) in this folder and "
        "reuse it on a rerun with the same settings and code: a stopped sweep resumes "
        "where it stopped. Each finished (domain, seed) unit is also kept there as a "
        "small unit-*.json.gz file that alone stands for all its jobs (training "
        "curves aside), so seeds run apart can be pooled into one report (default: "
        "no cache)",
    )
    g.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="local: one process, one unit after another (default); ray: every job as a "
        "Ray task (needs the ray extra; docs/scale_out.md)",
    )
    g.add_argument(
        "--address",
        default=None,
        help="--backend ray: an existing cluster ('auto', 'host:6379' or "
        "'ray://host:10001'); default: start a local Ray with --ray-cpus CPUs",
    )
    g.add_argument(
        "--ray-cpus",
        type=int,
        default=None,
        help="--backend ray without --address: CPUs of the local Ray (default: this machine's)",
    )
    g.add_argument(
        "--cql-stack",
        type=int,
        default=None,
        help="experiment 3: train this many of a unit's CartPole CQL runs together, on the CPU "
        "(the same results, bit for bit, about twice as fast; default 12; 1: one at a time)",
    )
    g.add_argument(
        "--logger",
        choices=LOGGERS,
        default="none",
        help="training curves (and for wandb the metrics, report tables and figures): "
        "csv under OUT/logs, wandb under OUT/wandb (offline unless WANDB_MODE says "
        "otherwise)",
    )
    return p


def _shown(value: object) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def domain_flags(group, settings_type: type[DomainSettings]) -> None:
    """``--<domain>-<field>`` for every field of a domain's settings, into ``group``: its type
    (a ``bool`` is a switch), choices and help, with the paper (and, where it differs, the quick)
    preset's value; unset, a flag is ``None`` and the preset's value holds."""
    types = settings_type.field_types()
    for f in dataclasses.fields(settings_type):
        flag, meta, kind = settings_type.flag(f.name), f.metadata, types[f.name]
        if kind is bool:
            group.add_argument(flag, action="store_true", default=None, help=meta["help"])
            continue
        shown = _shown(f.default)
        if "quick" in meta and meta["quick"] != f.default:
            shown += f" / {_shown(meta['quick'])}"
        group.add_argument(flag, type=kind, default=None, choices=meta.get("choices"),
                           help=f"{meta['help']} ({shown})")


def parse_args(argv: Sequence[str] | None = None, prog: str | None = None) -> ProtocolConfig:
    """The config the flags ``argv`` describe (raises :class:`~droid_rl.errors.ConfigError`
    naming the flag for a bad value; argparse exits with status 2 on an unknown flag)."""
    a = vars(build_parser(prog).parse_args(argv))
    names = {f.name for f in dataclasses.fields(ProtocolConfig)}
    for name in domain_names():
        names |= {f"{name}_{f}" for f in get_domain(name).settings_type.field_types()}
    shared = {key: a.pop(key) for key in CQL_FIELDS}
    if any(v is not None for v in shared.values()):  # checked under their own names
        defaults = ProtocolConfig.paper().cql_settings(domain_names()[0])
        check_cql_settings(*(d if v is None else v for v, d in zip(shared.values(), defaults)),
                           flag="--cql")
    for key, value in shared.items():  # a shared CQL flag sets every domain's
        for d in domain_names():
            if a[f"{d}_{key}"] is None:
                a[f"{d}_{key}"] = value
    given = {k: v for k, v in a.items() if k in names and v is not None}
    preset = ProtocolConfig.quick if a["quick"] else ProtocolConfig.paper
    return preset(**given)
