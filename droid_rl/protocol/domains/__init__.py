"""The protocol's domains, one plugin each (docs/domains.md).

A domain is one module: a :class:`DomainSettings` dataclass (its sizes and experiment 3's CQL
settings, each field declared once with :func:`setting`) and a :class:`Domain` subclass (its data,
scoring, reference policies, true rewards, metrics and labels). :func:`register_domain` makes it
known to the protocol: its flags, its settings in every
:class:`~droid_rl.protocol.config.ProtocolConfig`, ``--domains`` and its part of the report.
CartPole (:mod:`.cartpole`), Mars (:mod:`.mars`) and Lunar Lander (:mod:`.lunarlander`) register
here, in this order, and are the default set of domains.
"""

from droid_rl.protocol.domains.base import Capabilities, Domain, NotComputable, Policy
from droid_rl.protocol.domains.cartpole import CartPole, CartPoleSettings
from droid_rl.protocol.domains.lunarlander import LunarLander, LunarLanderSettings
from droid_rl.protocol.domains.mars import Mars, MarsSettings
from droid_rl.protocol.domains.registry import (
    default_domains,
    domain_names,
    get_domain,
    only_registered,
    register_domain,
    register_from_settings,
    unregister_domain,
)
from droid_rl.protocol.domains.settings import (
    CQL_FIELDS,
    SECTIONS,
    DomainSettings,
    check_cql_settings,
    setting,
)

__all__ = [
    "CQL_FIELDS",
    "SECTIONS",
    "Capabilities",
    "CartPole",
    "CartPoleSettings",
    "Domain",
    "DomainSettings",
    "LunarLander",
    "LunarLanderSettings",
    "Mars",
    "MarsSettings",
    "NotComputable",
    "Policy",
    "check_cql_settings",
    "default_domains",
    "domain_names",
    "get_domain",
    "only_registered",
    "register_domain",
    "register_from_settings",
    "setting",
    "unregister_domain",
]

for _domain in (CartPole(), Mars(), LunarLander()):
    if _domain.name not in domain_names():  # a reload of this module registers nothing twice
        register_domain(_domain)
