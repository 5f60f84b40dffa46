"""The sweep's configuration: one dataclass, with the paper's sizes (:meth:`ProtocolConfig.paper`)
and small ones for a first look (:meth:`ProtocolConfig.quick`), and what a configuration implies:
its units, the methods and downstream runs of each unit, its experiments (docs/protocol.md).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from droid_rl.errors import ConfigError
from droid_rl.methods import ABLATIONS, ANCHORS, PAPER_METHODS
from droid_rl.protocol.domains import (
    DomainSettings,
    default_domains,
    domain_names,
    get_domain,
)
from droid_rl.protocol.experiments import (
    BACKENDS,
    EXP1,
    EXP2,
    EXP3,
    EXPERIMENTS,
    LOGGERS,
    NEGATED_REWARD,
    TRUE_REWARD,
)

__all__ = ["ProtocolConfig"]

# "auto", "host:port" (a head node's GCS) or "ray://host:port" (Ray Client); host: a name or an IPv4
# address
RAY_ADDRESS = re.compile(r"auto|(ray://)?[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?:\d{1,5}")
# the settings that shape a sweep's execution and display, never its results (left out of
# results.json's "config" and of every cache key)
EXECUTION_FIELDS = ("out", "no_progress", "cache", "backend", "address", "ray_cpus", "logger",
                    "cql_stack")


@dataclass(frozen=True)
class ProtocolConfig:
    """Every setting of a sweep: the shared ones (fields up to ``device``), one
    :class:`~droid_rl.protocol.domains.DomainSettings` per registered domain (``domain_settings``:
    its sizes and experiment 3's CQL settings) and where and how it runs (the rest).
    :meth:`as_dict` gives those that determine the results (results.json's ``config``).

    ``lr`` is the methods' Adam learning rate; ``permutations`` the PERMANOVA's permutation count.
    :meth:`paper`, :meth:`quick` and :meth:`replace` also take a domain's field by its flat name
    ``<domain>_<field>`` (e.g. ``mars_sols=40``), the name of its flag and of its results.json key.
    """

    preset: str = "paper"  # which preset the sizes start from: "paper" or "quick"
    domains: tuple[str, ...] | None = None  # default: every registered domain
    seeds: tuple[int, ...] = (0, 1, 2)
    # skip Ablations 1-6 where a domain runs them by default (Mars)
    no_ablations: bool = False
    lr: float = 1e-4
    permutations: int = 999
    threads: int = 1
    no_cql: bool = False  # experiments 1-2 only
    # the anchors beyond the paper (behavioural cloning, IQ-Learn; docs/protocol.md "Anchors"),
    # trained like every method and compared with DROID in a section of their own; on at the
    # paper's sizes, off in the quick preset
    anchors: bool = True
    # beyond the paper (docs/protocol.md "Reward recovery"): every learned reward's recovery by
    # figures that potential shaping cannot move, for the reward head and for the Q-implied reward
    # r_Q alike, in jobs of their own (droid_rl.protocol.reward_recovery)
    shaping_recovery: bool = True
    # beyond the paper: experiment 3's row "DROID (Q-implied reward)", CQL on DROID's r_Q, kept
    # apart from the paper's counts (droid_rl.protocol.q_reward_row)
    q_reward_row: bool = True
    # beyond the paper: Experiment 4, a new demonstrator (zero-shot task parts and few-shot
    # adaptation; droid_rl.protocol.experiment4), in jobs of its own
    exp4: bool = True
    # where the networks train and run ("cpu", "cuda", "cuda:1"); another device may change the
    # last digits of the results, so it enters results.json's config (and the cache keys) when
    # it is not the CPU
    device: str = "cpu"
    # domain name -> its settings; a registered domain left out takes its preset's values
    domain_settings: Mapping[str, DomainSettings] = dataclasses.field(default_factory=dict)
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
        return cls._with_flat({"preset": "paper", **overrides})

    @classmethod
    def quick(cls, **overrides) -> ProtocolConfig:
        """One seed and small sizes: the whole protocol in a few minutes on 2 cores."""
        return cls._with_flat(
            {"preset": "quick", "seeds": (0,), "permutations": 199, "anchors": False, **overrides}
        )

    @classmethod
    def _with_flat(cls, values: dict, base: ProtocolConfig | None = None) -> ProtocolConfig:
        """A config from shared fields and flat ``<domain>_<field>`` names (on top of ``base``'s
        settings, or of the preset's)."""
        own = {f.name for f in dataclasses.fields(cls)}
        shared = {k: v for k, v in values.items() if k in own}
        flat = {k: v for k, v in values.items() if k not in own}
        preset = shared.get("preset", base.preset if base is not None else "paper")
        settings = dict(shared.get("domain_settings", base.domain_settings if base else {}))
        for name in domain_names():
            types = get_domain(name).settings_type.field_types()
            mine = {k: flat.pop(k) for k in [f"{name}_{f}" for f in types] if k in flat}
            if not mine:
                continue
            changes = {k.removeprefix(f"{name}_"): v for k, v in mine.items()}
            if name in settings:
                settings[name] = dataclasses.replace(settings[name], **changes)
            else:
                settings[name] = get_domain(name).settings_type.preset(preset, **changes)
        if flat:
            raise ConfigError(f"{min(flat)}: not a setting of the protocol or of a "
                              f"registered domain ({list(domain_names())})")
        shared["domain_settings"] = settings
        return cls(**shared) if base is None else dataclasses.replace(base, **shared)

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # a frozen dataclass normalises its own fields here
        set_(self, "domains", default_domains() if self.domains is None else tuple(self.domains))
        set_(self, "seeds", tuple(int(s) for s in self.seeds))
        set_(self, "out", Path(self.out))
        if self.preset not in ("paper", "quick"):
            raise ConfigError(f"preset: expected 'paper' or 'quick', got {self.preset!r}")
        given = dict(self.domain_settings)
        unknown = sorted(set(given) - set(domain_names()))
        if unknown:
            raise ConfigError(f"domain_settings: {unknown[0]!r} is not a registered domain "
                              f"({list(domain_names())})")
        settings = {}
        for name in domain_names():  # in the order of registration
            kind = get_domain(name).settings_type
            settings[name] = given.get(name) or kind.preset(self.preset)
            if type(settings[name]) is not kind:
                raise ConfigError(f"domain_settings[{name!r}]: expected a {kind.__name__}, got "
                                  f"{type(settings[name]).__name__}")
        set_(self, "domain_settings", settings)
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
        for name in ("permutations", "threads"):  # a programmatic config gets argparse's checks
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"--{name}: expected an integer, got {value!r}")
            if value < 1:
                raise ConfigError(f"--{name}: expected an integer >= 1, got {value}")
        for name in ("anchors", "shaping_recovery", "q_reward_row", "exp4"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"--{name.replace('_', '-')}: expected true or false, got "
                                  f"{getattr(self, name)!r}")
        if isinstance(self.lr, bool) or not isinstance(self.lr, (int, float)):
            raise ConfigError(f"--lr: expected a number, got {self.lr!r}")
        bad = [d for d in self.domains if d not in domain_names()]
        if bad or not self.domains:
            raise ConfigError(
                f"--domains: expected some of {list(domain_names())}, got {list(self.domains)}"
            )
        if not math.isfinite(self.lr) or self.lr <= 0:
            raise ConfigError(f"--lr: expected a finite number > 0, got {self.lr}")
        if not isinstance(self.device, str) or not self.device.strip():
            raise ConfigError(f"--device: expected a torch device name like 'cpu' or 'cuda', got {self.device!r}")
        try:
            import torch

            torch.device(self.device)
        except (RuntimeError, TypeError) as err:
            raise ConfigError(f"--device: expected a torch device name like 'cpu' or 'cuda', got {self.device!r} ({err})") from err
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
        """A copy with ``changes`` (shared fields or flat ``<domain>_<field>`` names) applied and
        checked."""
        return self._with_flat(changes, base=self)

    def settings(self, domain: str) -> DomainSettings:
        """The settings of ``domain``."""
        return self.domain_settings[domain]

    # ---------------------------------------------------------------------------------------------
    # what the configuration implies

    def as_dict(self) -> dict:
        """The settings that determine the results (results.json's ``config``), flat: the shared
        ones and each of the sweep's domains' as ``<domain>_<field>``, section by section
        (:data:`~droid_rl.protocol.domains.SECTIONS`), the layout of the kept runs' results.json.
        ``no_cql``, ``anchors``, ``shaping_recovery``, ``q_reward_row`` and ``exp4`` appear only when set and
        ``device`` only when not the CPU, so that a sweep with every experiment, without the
        pieces beyond the paper and on the CPU keeps the config (and the cache keys) it had before
        these settings existed."""
        def section(name: str) -> dict:
            # the sweep's own domains: registering another domain changes no run's config
            return {k: v for d, s in self.domain_settings.items() if d in self.domains
                    for k, v in s.flat((name,)).items()}

        out = {"quick": self.preset == "quick", "domains": list(self.domains),
               "seeds": list(self.seeds), "no_ablations": self.no_ablations}
        out |= section("extent") | section("sizes") | {"lr": self.lr}
        out |= section("cql") | section("cql_data")
        out |= {"permutations": self.permutations, "threads": self.threads}
        if self.no_cql:
            out["no_cql"] = True
        if self.anchors:
            out["anchors"] = True
        if self.shaping_recovery:
            out["shaping_recovery"] = True
        if self.q_reward_row:
            out["q_reward_row"] = True
        if self.exp4:
            out["exp4"] = True
        if self.device != "cpu":
            out["device"] = self.device
        return out

    @property
    def runs_experiment3(self) -> bool:
        return not self.no_cql

    def cql_settings(self, domain: str) -> tuple[float, float, str]:
        """Experiment 3's downstream CQL settings of ``domain``: (learning rate, weight of the
        conservative term, reward scale)."""
        return self.settings(domain).cql

    def units(self) -> list[tuple[str, int]]:
        """The sweep's units, in the order their results are gathered: one per (domain, seed)."""
        return [(domain, seed) for domain in self.domains for seed in self.seeds]

    def methods_of(self, domain: str) -> list[str]:
        """Experiments 1-2: the paper methods, plus the ablations where the domain runs them
        (:meth:`~droid_rl.protocol.domains.Domain.runs_ablations`: on Mars, supplement Tables 4-5,
        and with ``cartpole_ablations`` on CartPole); where the domain names its methods
        (:meth:`~droid_rl.protocol.domains.Domain.chosen_methods`), those of them that are not
        anchors."""
        chosen = get_domain(domain).chosen_methods(self)
        if chosen is not None:
            return [m for m in chosen if m not in ANCHORS]
        if get_domain(domain).runs_ablations(self):
            return [*PAPER_METHODS, *ABLATIONS]
        return list(PAPER_METHODS)

    def paper_methods_of(self, domain: str) -> list[str]:
        """The paper's methods a unit of ``domain`` trains, in the paper's order (all four unless
        the domain names its methods)."""
        return [m for m in PAPER_METHODS if m in self.methods_of(domain)]

    def experiments(self) -> list[str]:
        """The experiments a sweep runs: all three, or experiments 1-2 with ``no_cql``."""
        return list(EXPERIMENTS) if self.runs_experiment3 else [EXP1, EXP2]

    def experiments_of(self, domain: str) -> list[str]:
        """The experiments ``domain`` runs: :meth:`experiments`, without Experiment 3 where the
        domain cannot run it (:meth:`~droid_rl.protocol.domains.Domain.capabilities`)."""
        able = get_domain(domain).capabilities(self).experiment3
        return [e for e in self.experiments() if e != EXP3 or able]

    def cql_runs_of(self, domain: str, n_demonstrators: int) -> list[tuple[str, int]]:
        """Experiment 3's downstream runs of one unit: (paper method, the true reward or its
        negation, demonstrator)."""
        if EXP3 not in self.experiments_of(domain):
            return []
        names = (*self.paper_methods_of(domain), TRUE_REWARD, NEGATED_REWARD)
        return [(name, i) for name in names for i in range(n_demonstrators)]

    def mode(self) -> str:
        """ "quick" or "full", and which sizes were overridden (a report must not pass for another
        size)."""
        quick = self.preset == "quick"
        preset = ProtocolConfig.quick if quick else ProtocolConfig.paper
        base = preset(domains=self.domains).as_dict()
        # what a domain's data is (a user's data set's sources), not a size: not an override
        identity = {k for s in self.domain_settings.values() for k in s.flat_identity()}
        changed = [
            k
            for k, v in self.as_dict().items()
            if k not in ("domains", "seeds") and k not in identity and base.get(k) != v
        ]
        return ("quick" if quick else "full") + (
            f" with overrides ({', '.join(changed)})" if changed else ""
        )
