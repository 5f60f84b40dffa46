"""The sweep's configuration: one dataclass, with the paper's sizes (:meth:`ProtocolConfig.paper`)
and small ones for a first look (:meth:`ProtocolConfig.quick`), and what a configuration implies:
its units, the methods and downstream runs of each unit, its experiments (docs/protocol.md).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

from droid_rl.errors import ConfigError
from droid_rl.methods import ABLATIONS, PAPER_METHODS
from droid_rl.protocol.experiments import (
    BACKENDS,
    DOMAINS,
    EXP1,
    EXP2,
    EXPERIMENTS,
    LOGGERS,
    NEGATED_REWARD,
    TRUE_REWARD,
)

__all__ = ["ProtocolConfig", "check_cql_settings"]

# "auto", "host:port" (a head node's GCS) or "ray://host:port" (Ray Client); host: a name or an IPv4
# address
RAY_ADDRESS = re.compile(r"auto|(ray://)?[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?:\d{1,5}")
# the settings that shape a sweep's execution and display, never its results (left out of
# results.json's "config" and of every cache key)
# the training sizes, each an integer >= 1
_SIZES = (
    "cartpole_iterations",
    "cartpole_batch_size",
    "cartpole_cql_iterations",
    "mars_iterations",
    "mars_batch_size",
    "mars_cql_iterations",
    "mars_cql_batch_size",
)
EXECUTION_FIELDS = ("out", "no_progress", "cache", "backend", "address", "ray_cpus", "logger",
                    "cql_stack")


def check_cql_settings(lr: object, weight: object, reward_scale: object, *, flag: str) -> None:
    """Experiment 3's CQL settings of a domain (``flag``: the flags' common prefix, e.g.
    ``--mars-cql``, named in the error): an Adam learning rate > 0, a weight >= 0, a reward scale
    'none' or 'max'."""
    for key, value in (("lr", lr), ("weight", weight)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{flag}-{key}: expected a number, got {value!r}")
    if not math.isfinite(lr) or lr <= 0:
        raise ConfigError(f"{flag}-lr: expected a finite number > 0, got {lr}")
    if not math.isfinite(weight) or weight < 0:
        raise ConfigError(f"{flag}-weight: expected a finite number >= 0, got {weight}")
    if reward_scale not in ("none", "max"):
        raise ConfigError(f"{flag}-reward-scale: expected 'none' or 'max', got {reward_scale!r}")


@dataclass(frozen=True)
class ProtocolConfig:
    """Every setting of a sweep. The fields up to ``no_cql`` determine the results (they are
    results.json's ``config``, in this order, ``preset`` as ``quick``: true or false); the rest
    only say where and how it runs.

    Sizes are counts (episodes, sols, planners, optimiser steps, transitions per step); ``lr`` and
    ``<domain>_cql_lr`` are Adam learning rates; ``permutations`` is the PERMANOVA's permutation count.
    """

    preset: str = "paper"  # which preset the sizes start from: "paper" or "quick"
    domains: tuple[str, ...] = DOMAINS
    seeds: tuple[int, ...] = (0, 1, 2)
    no_ablations: bool = False  # Mars: skip Ablations 1-6
    cartpole_ablations: bool = False  # CartPole: Ablations 1-6 as well (experiments 1-2)
    cartpole_train: int = 40
    cartpole_heldout: int = 20
    cartpole_max_steps: int = 500
    cartpole_iterations: int = 1000
    cartpole_batch_size: int = 256
    cartpole_cql_iterations: int = 50_000  # the calibration's (docs/findings/calibration.md)
    mars_sols: int = 163
    mars_planners: int = 8
    mars_iterations: int = 1000
    mars_batch_size: int = 16
    mars_cql_iterations: int = 1000
    mars_cql_batch_size: int = 16
    lr: float = 1e-4
    # experiment 3's downstream CQL, per domain: Adam learning rate, weight of the conservative
    # term and reward rescaling ("none" or "max"), the same for every reward of a domain
    # (docs/findings/calibration.md): on each domain the calibration's choice, the one setting
    # tried that passes the validity check on both calibration seeds (CartPole's also needs
    # cartpole_cql_iterations = 50 000)
    cartpole_cql_lr: float = 1e-3
    cartpole_cql_weight: float = 0.001
    cartpole_cql_reward_scale: str = "none"
    mars_cql_lr: float = 1e-3
    mars_cql_weight: float = 0.01
    mars_cql_reward_scale: str = "none"
    # experiment 3's CartPole data: the demonstrations plus this many perturbed expert rollouts
    # (each action random with the given probability), so that the data shows failing
    cartpole_cql_coverage_episodes: int = 40
    cartpole_cql_random_action_share: float = 0.3
    permutations: int = 999
    threads: int = 1
    no_cql: bool = False  # experiments 1-2 only
    # the anchors beyond the paper (behavioural cloning, IQ-Learn; docs/protocol.md "Anchors"),
    # trained like every method and compared with DROID in a section of their own; on at the
    # paper's sizes, off in the quick preset
    anchors: bool = True
    # where the networks train and run ("cpu", "cuda", "cuda:1"); another device may change the
    # last digits of the results, so it enters results.json's config (and the cache keys) when
    # it is not the CPU
    device: str = "cpu"
    # execution and tracking (never change results.json)
    out: Path = Path("out/benchmark")
    no_progress: bool = False
    cache: Path | None = None
    backend: str = "local"
    address: str | None = None
    ray_cpus: int | None = None
    logger: str = "none"
    # experiment 3's CPU runs of a unit trained together, this many at a time, where the domain's
    # CQL takes vector observations (CartPole): bitwise the results of one run at a time, about
    # twice as fast (docs/speed.md "Stacked CartPole CQL runs"); 1: one at a time
    cql_stack: int = 12

    @classmethod
    def paper(cls, **overrides) -> ProtocolConfig:
        """The paper's protocol: 3 seeds and the paper's sizes (Table 1), every experiment."""
        return cls(**overrides)

    @classmethod
    def quick(cls, **overrides) -> ProtocolConfig:
        """One seed and small sizes: the whole protocol in a few minutes on 2 cores."""
        small = {
            "preset": "quick",
            "seeds": (0,),
            "cartpole_max_steps": 200,
            "cartpole_iterations": 500,
            "cartpole_cql_iterations": 300,
            "mars_sols": 32,
            "mars_planners": 4,
            "mars_iterations": 100,
            "mars_batch_size": 8,
            "mars_cql_iterations": 10,
            "mars_cql_batch_size": 8,
            "permutations": 199,
            "anchors": False,
        }
        return cls(**{**small, **overrides})

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # a frozen dataclass normalises its own fields here
        set_(self, "domains", tuple(self.domains))
        set_(self, "seeds", tuple(int(s) for s in self.seeds))
        set_(self, "out", Path(self.out))
        if self.cache is not None:
            cache = Path(self.cache)
            if cache.exists() and not cache.is_dir():
                raise ConfigError(
                    f"--cache: {cache} is a file; expected a folder (it is created if missing)"
                )
            set_(self, "cache", cache.resolve())  # Ray workers need not share this working dir
        if self.address is not None:
            set_(self, "address", self.address.strip())
        self._check()

    def _check(self) -> None:
        if self.preset not in ("paper", "quick"):
            raise ConfigError(f"preset: expected 'paper' or 'quick', got {self.preset!r}")
        counts = (
            "cartpole_train",
            "cartpole_heldout",
            "cartpole_max_steps",
            "mars_sols",
            "mars_planners",
            "permutations",
            "threads",
            *_SIZES,
        )
        for name in counts:  # a programmatic config gets the checks argparse's types give flags
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"--{name.replace('_', '-')}: expected an integer, got {value!r}")
        if not isinstance(self.anchors, bool):
            raise ConfigError(f"--anchors: expected true or false, got {self.anchors!r}")
        if isinstance(self.lr, bool) or not isinstance(self.lr, (int, float)):
            raise ConfigError(f"--lr: expected a number, got {self.lr!r}")
        bad = [d for d in self.domains if d not in DOMAINS]
        if bad or not self.domains:
            raise ConfigError(
                f"--domains: expected some of {list(DOMAINS)}, got {list(self.domains)}"
            )
        for name in (*_SIZES, "permutations", "threads"):
            if getattr(self, name) < 1:
                raise ConfigError(
                    f"--{name.replace('_', '-')}: expected an integer >= 1, got "
                    f"{getattr(self, name)}"
                )
        for d in DOMAINS:
            check_cql_settings(*self.cql_settings(d), flag=f"--{d}-cql")
        if not math.isfinite(self.lr) or self.lr <= 0:
            raise ConfigError(f"--lr: expected a finite number > 0, got {self.lr}")
        if not isinstance(self.device, str) or not self.device.strip():
            raise ConfigError(f"--device: expected a torch device name like 'cpu' or 'cuda', got {self.device!r}")
        try:
            import torch

            torch.device(self.device)
        except (RuntimeError, TypeError) as err:
            raise ConfigError(f"--device: expected a torch device name like 'cpu' or 'cuda', got {self.device!r} ({err})") from err
        if self.cartpole_cql_coverage_episodes != 0 and self.cartpole_cql_coverage_episodes < 4:
            raise ConfigError(
                "--cartpole-cql-coverage-episodes: expected 0 (none) or an integer >= 4 (one per "
                f"demonstrator), got {self.cartpole_cql_coverage_episodes}"
            )
        share = self.cartpole_cql_random_action_share
        if not (math.isfinite(share) and 0 <= share <= 1):
            raise ConfigError(
                f"--cartpole-cql-random-action-share: expected a number in [0, 1], got {share}"
            )
        if self.cartpole_max_steps < 2:
            raise ConfigError("--cartpole-max-steps: expected >= 2")
        if min(self.cartpole_train, self.cartpole_heldout) < 8:
            raise ConfigError(
                "--cartpole-train/--cartpole-heldout: expected >= 8 (2 per demonstrator)"
            )
        if self.mars_planners < 2 or self.mars_sols < 2 * self.mars_planners:
            raise ConfigError(
                f"--mars-planners >= 2 and --mars-sols >= 2 * planners, got "
                f"{self.mars_planners} planners, {self.mars_sols} sols"
            )
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise ConfigError(f"--seeds: expected distinct integers >= 0, got {list(self.seeds)}")
        self._check_execution()

    def _check_execution(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"--backend: expected one of {list(BACKENDS)}, got {self.backend!r}")
        if self.logger not in LOGGERS:
            raise ConfigError(f"--logger: expected one of {list(LOGGERS)}, got {self.logger!r}")
        if self.backend != "ray" and (self.address is not None or self.ray_cpus is not None):
            raise ConfigError("--address/--ray-cpus: only with --backend ray")
        if self.address is not None and not RAY_ADDRESS.fullmatch(self.address):
            raise ConfigError(
                f"--address: expected 'auto', 'host:port' or 'ray://host:port', got "
                f"{self.address!r}"
            )
        if self.ray_cpus is not None and self.address is not None:
            raise ConfigError(
                "--ray-cpus: only for a local Ray (an existing cluster has its own CPUs)"
            )
        if isinstance(self.cql_stack, bool) or not isinstance(self.cql_stack, int) or self.cql_stack < 1:
            raise ConfigError(f"--cql-stack: expected an integer >= 1, got {self.cql_stack!r}")
        if self.ray_cpus is not None and self.ray_cpus < 1:
            raise ConfigError(f"--ray-cpus: expected an integer >= 1, got {self.ray_cpus}")
        if (
            self.address is not None
            and self.address != "auto"
            and not 1 <= int(self.address.rsplit(":", 1)[1]) <= 65535
        ):
            raise ConfigError(f"--address: port out of range in {self.address!r}")

    def replace(self, **changes) -> ProtocolConfig:
        """A copy with ``changes`` applied (and checked)."""
        return dataclasses.replace(self, **changes)

    # ---------------------------------------------------------------------------------------------
    # what the configuration implies

    def as_dict(self) -> dict:
        """The settings that determine the results, in field order (results.json's ``config``).
        ``no_cql`` and ``anchors`` appear only when set, so that a sweep with every experiment and
        without the anchors keeps the config (and the cache keys) it had before the settings
        existed."""
        out = {"quick": self.preset == "quick"}
        for f in dataclasses.fields(self)[1:]:
            if f.name in EXECUTION_FIELDS:
                continue
            value = getattr(self, f.name)
            if (f.name in ("no_cql", "anchors") and not value) or (
                    f.name == "device" and value == "cpu"):
                continue
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @property
    def runs_experiment3(self) -> bool:
        return not self.no_cql

    def cql_settings(self, domain: str) -> tuple[float, float, str]:
        """Experiment 3's downstream CQL settings of ``domain``: (learning rate, weight of the
        conservative term, reward scale)."""
        return tuple(getattr(self, f"{domain}_cql_{k}") for k in ("lr", "weight", "reward_scale"))

    def units(self) -> list[tuple[str, int]]:
        """The sweep's units, in the order their results are gathered: one per (domain, seed)."""
        return [(domain, seed) for domain in self.domains for seed in self.seeds]

    def methods_of(self, domain: str) -> list[str]:
        """Experiments 1-2: the paper methods, plus the ablations on Mars (supplement Tables 4-5)
        and, with ``cartpole_ablations``, on CartPole."""
        if (domain == "mars" and not self.no_ablations) or (
            domain == "cartpole" and self.cartpole_ablations
        ):
            return [*PAPER_METHODS, *ABLATIONS]
        return list(PAPER_METHODS)

    def experiments(self) -> list[str]:
        """The experiments a sweep runs: all three, or experiments 1-2 with ``no_cql``."""
        return list(EXPERIMENTS) if self.runs_experiment3 else [EXP1, EXP2]

    def cql_runs_of(self, domain: str, n_demonstrators: int) -> list[tuple[str, int]]:
        """Experiment 3's downstream runs of one unit: (paper method, the true reward or its
        negation, demonstrator)."""
        if not self.runs_experiment3:
            return []
        names = (*PAPER_METHODS, TRUE_REWARD, NEGATED_REWARD)
        return [(name, i) for name in names for i in range(n_demonstrators)]

    def mode(self) -> str:
        """ "quick" or "full", and which sizes were overridden (a report must not pass for another
        size)."""
        quick = self.preset == "quick"
        base = (ProtocolConfig.quick() if quick else ProtocolConfig.paper()).as_dict()
        changed = [
            k
            for k, v in self.as_dict().items()
            if k not in ("domains", "seeds") and base.get(k) != v
        ]
        return ("quick" if quick else "full") + (
            f" with overrides ({', '.join(changed)})" if changed else ""
        )
