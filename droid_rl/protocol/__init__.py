"""The paper's experimental protocol as a library (docs/protocol.md): a sweep over domains and
seeds of every method, three experiments, their statistics and one report.

One concept per module, bottom first: :mod:`.experiments` (names), :mod:`.domains` (the
:class:`Domain` interface, its settings and registry, one plugin module per domain: CartPole and
Mars), :mod:`.config` (the :class:`ProtocolConfig` and its presets), :mod:`.results` (what jobs
and units hand on), :mod:`.cache` (versioned job specs, job and unit files), :mod:`.jobs` (the
jobs and the job graph), :mod:`.backends` (local and Ray), :mod:`.analysis`, :mod:`.figures`,
:mod:`.report`, :mod:`.tracking`, :mod:`.flags` (the command line) and :mod:`.sweep` (all of it,
in order); beside them :mod:`.agreement` (whether two runs tell the same story) and
:mod:`.data_benchmark` (``droid-rl benchmark --data``: the protocol on a user's own data set, the
domain :mod:`.domains.dataset`).
"""

from droid_rl.protocol.config import ProtocolConfig
from droid_rl.protocol.domains import (
    Domain,
    DomainSettings,
    get_domain,
    register_domain,
    setting,
    unregister_domain,
)
from droid_rl.protocol.flags import build_parser, parse_args
from droid_rl.protocol.sweep import main, run_protocol

__all__ = [
    "Domain",
    "DomainSettings",
    "ProtocolConfig",
    "build_parser",
    "get_domain",
    "main",
    "parse_args",
    "register_domain",
    "run_protocol",
    "setting",
    "unregister_domain",
]
