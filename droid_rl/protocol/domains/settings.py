"""A domain's own settings (docs/domains.md): one frozen dataclass per domain,
whose fields are the domain's sizes and experiment 3's CQL settings.

Each field is declared once, with :func:`setting`: its default (the paper preset), its quick-preset
value, its help text, the checks it gets and where it stands in results.json's ``config``. From
these the command line (:mod:`droid_rl.protocol.flags`) builds ``--<domain>-<field>``, the
:class:`~droid_rl.protocol.config.ProtocolConfig` its presets and results.json its flat
``<domain>_<field>`` keys.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any, ClassVar

from droid_rl.errors import ConfigError

__all__ = ["CQL_FIELDS", "SECTIONS", "DomainSettings", "check_cql_settings", "setting"]

#: Where a field stands in results.json's ``config``, which lists every domain's fields of one
#: section, then the next section's (with the shared settings between them, see
#: :meth:`ProtocolConfig.as_dict`): "extent" (which methods run), "sizes" (data and training
#: sizes), "cql" (experiment 3's CQL optimiser) and "cql_data" (experiment 3's data). The layout
#: is the one of the runs kept in docs/runs, whose results.json must not change.
SECTIONS = ("extent", "sizes", "cql", "cql_data")
#: experiment 3's CQL settings every domain has (the shared ``--cql-*`` flags set them all)
CQL_FIELDS = ("cql_lr", "cql_weight", "cql_reward_scale")
_TYPES = {"bool": bool, "int": int, "float": float, "str": str}


def setting(
    default: Any,
    help: str,
    *,
    quick: Any = dataclasses.MISSING,
    section: str = "sizes",
    experiment3: bool = False,
    minimum: float | None = None,
    choices: tuple[str, ...] | None = None,
    identity: bool = False,
) -> Any:
    """A field of a :class:`DomainSettings`.

    Args:
        default: the paper preset's value.
        help: the flag's help, without the default (the flag adds it).
        quick: the quick preset's value (default: ``default``).
        section: one of :data:`SECTIONS`.
        experiment3: the setting changes experiment 3 (the downstream CQL) only, so a trained
            method's cache entry does not depend on it.
        minimum: the smallest value a number may take.
        choices: the values a string may take.
        identity: the setting says which data the domain is (a user's data set's sources), not
            a size: the report's mode line does not call it an override.
    """
    if section not in SECTIONS:
        raise ConfigError(f"section: expected one of {list(SECTIONS)}, got {section!r}")
    meta = {"help": help, "section": section, "experiment3": experiment3, "minimum": minimum,
            "choices": choices, "identity": identity}
    if quick is not dataclasses.MISSING:
        meta["quick"] = quick
    return dataclasses.field(default=default, metadata=meta)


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
class DomainSettings:
    """The base of every domain's settings. A subclass is a frozen dataclass whose fields are
    each a :func:`setting`, and sets :attr:`domain`. It must have the :data:`CQL_FIELDS` (an Adam
    learning rate, the conservative term's weight, a reward scale "none" or "max").

    Every field gets the check its type implies (``bool``, ``int``, ``float`` or ``str``), its
    ``minimum`` and ``choices``; :meth:`check` adds a domain's rules between fields. Each error
    names the field's flag."""

    #: the domain's name: the prefix of its flags (``--<domain>-<field>``) and flat names
    domain: ClassVar[str]

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            self._check_field(f, hints[f.name], getattr(self, f.name))
        check_cql_settings(*self.cql, flag=f"--{self.domain}-cql")
        self.check()

    def _check_field(self, f: dataclasses.Field, kind: type, value: object) -> None:
        flag = self.flag(f.name)
        if kind is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{flag}: expected true or false, got {value!r}")
            return
        if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"{flag}: expected an integer, got {value!r}")
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{flag}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"{flag}: expected a finite number, got {value}")
        if kind is str and not isinstance(value, str):
            raise ConfigError(f"{flag}: expected a string, got {value!r}")
        minimum, choices = f.metadata.get("minimum"), f.metadata.get("choices")
        if minimum is not None and value < minimum:
            what = "an integer" if kind is int else "a number"
            raise ConfigError(f"{flag}: expected {what} >= {minimum:g}, got {value}")
        if choices is not None and value not in choices:
            raise ConfigError(f"{flag}: expected one of {list(choices)}, got {value!r}")

    def check(self) -> None:
        """A domain's checks between its fields (raise :class:`~droid_rl.errors.ConfigError`)."""

    @classmethod
    def flag(cls, name: str) -> str:
        """The command-line flag of field ``name``."""
        return f"--{cls.domain}-{name.replace('_', '-')}"

    @classmethod
    def field_types(cls) -> dict[str, type]:
        """Field name -> its type (``bool``, ``int``, ``float`` or ``str``)."""
        hints = typing.get_type_hints(cls)
        return {f.name: hints[f.name] for f in dataclasses.fields(cls)}

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> DomainSettings:
        """The settings of preset ``name`` ("paper" or "quick"), ``overrides`` (field names)
        applied."""
        values = {
            f.name: f.metadata["quick"] if name == "quick" and "quick" in f.metadata else f.default
            for f in dataclasses.fields(cls)
        }
        return cls(**{**values, **overrides})

    def flat(self, sections: tuple[str, ...] = SECTIONS, *, experiment3: bool = True) -> dict:
        """``{"<domain>_<field>": value}`` of the fields in ``sections`` (in field order), without
        the experiment-3-only ones unless ``experiment3``: results.json's and the cache keys'
        form."""
        return {
            f"{self.domain}_{f.name}": getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.metadata["section"] in sections and (experiment3 or not f.metadata["experiment3"])
        }

    def flat_identity(self) -> list[str]:
        """The flat names of the :func:`setting` fields marked ``identity``."""
        return [f"{self.domain}_{f.name}" for f in dataclasses.fields(self)
                if f.metadata.get("identity")]

    def build_domain(self):
        """The :class:`~droid_rl.protocol.domains.Domain` these settings rebuild, for a process
        that has not registered it (a Ray worker), or ``None``: a domain registered when its
        module is imported (CartPole, Mars) needs nothing rebuilt."""
        return

    @property
    def cql(self) -> tuple[float, float, str]:
        """Experiment 3's CQL settings: (Adam learning rate, conservative weight, reward scale)."""
        return tuple(getattr(self, name) for name in CQL_FIELDS)


def check_settings_type(settings_type: type) -> None:
    """A settings class is well-formed: a frozen :class:`DomainSettings` dataclass with a
    ``domain``, the :data:`CQL_FIELDS` and only :func:`setting` fields of a supported type."""
    if not (isinstance(settings_type, type) and issubclass(settings_type, DomainSettings)):
        raise ConfigError(
            f"settings_type: expected a DomainSettings subclass, got {settings_type!r}"
        )
    if not dataclasses.is_dataclass(settings_type) or not settings_type.__dataclass_params__.frozen:
        raise ConfigError(f"{settings_type.__name__}: expected a frozen dataclass")
    if not isinstance(getattr(settings_type, "domain", None), str):
        raise ConfigError(f"{settings_type.__name__}.domain: expected the domain's name")
    types = settings_type.field_types()
    missing = [name for name in CQL_FIELDS if name not in types]
    if missing:
        raise ConfigError(f"{settings_type.__name__}: missing experiment 3's fields {missing}")
    for f in dataclasses.fields(settings_type):
        if types[f.name] not in _TYPES.values() or "section" not in f.metadata:
            raise ConfigError(
                f"{settings_type.__name__}.{f.name}: expected a setting(...) of type bool, int, "
                f"float or str, got {types[f.name]!r}"
            )
