"""Whether a job shows its own steps: a bar per training run, with its rate and time left.

One job can be long (a CartPole CQL group at the paper's 50 000 steps is one tick of the job bar
for many minutes), so the local backend turns the step bars on for the jobs it runs in this process
(:func:`droid_rl.protocol.backends.run_local`, unless ``--no-progress``). The setting is this
process's only: a Ray worker never has it on, so workers print no per-step bars. A bar reads the
step count and the clock only; it draws no random number and changes no result.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["showing_steps", "steps_shown"]

_shown = False


def steps_shown() -> bool:
    """Whether the jobs running now should show a bar of their training steps."""
    return _shown


@contextmanager
def showing_steps(on: bool = True) -> Iterator[None]:
    """Within the block, :func:`steps_shown` is ``on``; afterwards what it was before."""
    global _shown
    before, _shown = _shown, bool(on)
    try:
        yield
    finally:
        _shown = before
