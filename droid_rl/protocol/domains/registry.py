"""The registered domains (docs/domains.md): the protocol runs, configures and
reports every domain registered here, in the order of registration. CartPole and Mars register
when :mod:`droid_rl.protocol.domains` is imported; another domain registers with
:func:`register_domain`, from its own module, touching no module of the package.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator, Mapping

from droid_rl.errors import ConfigError
from droid_rl.protocol.domains.base import Domain
from droid_rl.protocol.domains.settings import check_settings_type
from droid_rl.protocol.experiments import METRIC_LABEL

__all__ = [
    "default_domains",
    "domain_names",
    "get_domain",
    "only_registered",
    "register_domain",
    "register_from_settings",
    "unregister_domain",
]

_DOMAINS: dict[str, Domain] = {}
_NAME = re.compile(r"[a-z][a-z0-9]*")


def register_domain(domain: Domain) -> Domain:
    """Make ``domain`` (an instance of a :class:`Domain` subclass) known to the protocol: its
    flags, its settings in every :class:`~droid_rl.protocol.config.ProtocolConfig` made from now
    on, ``--domains`` and the report. Its metric labels join
    :data:`droid_rl.protocol.experiments.METRIC_LABEL`. Returns ``domain``.

    Raises :class:`~droid_rl.errors.ConfigError` for a name already taken, a name that is not
    lower-case letters and digits (it prefixes flags and results.json keys), settings that do not
    match the name, or a metric without a label or direction, or whose label differs from the one
    another domain gave it."""
    if not isinstance(domain, Domain):
        raise ConfigError(f"domain: expected a Domain instance, got {domain!r}")
    name = getattr(domain, "name", None)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ConfigError(f"domain.name: expected lower-case letters and digits, got {name!r}")
    if name in _DOMAINS:
        raise ConfigError(f"domain.name: {name!r} is registered already")
    check_settings_type(domain.settings_type)
    if domain.settings_type.domain != name:
        raise ConfigError(f"{domain.settings_type.__name__}.domain: expected {name!r}, got "
                          f"{domain.settings_type.domain!r}")
    for metric in domain.metrics:
        if metric not in domain.metric_labels or metric not in domain.higher_is_better:
            raise ConfigError(f"{name}: metric {metric!r} needs a label and a direction")
        label = METRIC_LABEL.get(metric, domain.metric_labels[metric])
        if label != domain.metric_labels[metric]:
            raise ConfigError(f"{name}: metric {metric!r} is labelled {label!r} already, not "
                              f"{domain.metric_labels[metric]!r}")
    _DOMAINS[name] = domain
    for metric in domain.metrics:
        METRIC_LABEL[metric] = domain.metric_labels[metric]
    return domain


def unregister_domain(name: str) -> None:
    """Forget the domain ``name`` (e.g. a test's own domain, once the test ran) and the metric
    labels only it used."""
    domain = get_domain(name)
    del _DOMAINS[name]
    still = {m for d in _DOMAINS.values() for m in d.metrics}
    for metric in domain.metrics:
        if metric not in still:
            METRIC_LABEL.pop(metric, None)


def get_domain(name: str) -> Domain:
    """The registered domain ``name``."""
    try:
        return _DOMAINS[name]
    except KeyError:
        raise ConfigError(f"domain: expected one of {domain_names()}, got {name!r}") from None


def domain_names() -> tuple[str, ...]:
    """The registered domains' names, in the order of registration."""
    return tuple(_DOMAINS)


def default_domains() -> tuple[str, ...]:
    """The domains a sweep runs when ``--domains`` is not given: the registered ones whose
    :attr:`~droid_rl.protocol.domains.Domain.default` is on, in the order of registration (all of
    them where none is)."""
    chosen = tuple(n for n, d in _DOMAINS.items() if getattr(d, "default", True))
    return chosen or domain_names()


@contextlib.contextmanager
def only_registered(*domains: Domain) -> Iterator[None]:
    """Run a block with exactly ``domains`` registered (e.g. a user's data set alone, so that its
    sweep's config, results.json and report hold no other domain's settings); the registry and
    the metric labels are restored as they were afterwards, whatever the block raised."""
    saved, labels = dict(_DOMAINS), dict(METRIC_LABEL)
    _DOMAINS.clear()
    METRIC_LABEL.clear()  # in place: the other modules hold this very dict
    try:
        for domain in domains:
            register_domain(domain)
        yield
    finally:
        _DOMAINS.clear()
        _DOMAINS.update(saved)
        METRIC_LABEL.clear()
        METRIC_LABEL.update(labels)


def register_from_settings(settings: Mapping) -> None:
    """Register every domain of ``settings`` (a config's ``domain_settings``) that this process
    does not know yet and whose settings rebuild it (:meth:`DomainSettings.build_domain`): a Ray
    worker of a sweep over a user's data set, which no module registers on import."""
    for name, s in settings.items():
        if name not in _DOMAINS and (domain := s.build_domain()) is not None:
            register_domain(domain)
