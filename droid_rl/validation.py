"""The checks every public entry point runs on numbers, choices and size tuples.

Each check returns the value in its plain Python form (``int``, ``float``, ``bool``, ``tuple``) or
raises :class:`~droid_rl.errors.ConfigError` (or the ``error`` type passed in) whose message starts
with the field's name and says the expected form, e.g. ``"iterations: expected an integer >= 0,
got -1"``. ``bool`` is refused wherever a number is expected: ``True`` is an ``int`` to Python, but
``iterations=True`` is a mistake, not a request for one step.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Collection
from numbers import Integral, Real
from typing import Any, TypeVar

import numpy as np

from droid_rl.errors import ConfigError, DroidInputError, RemovedArgumentError

__all__ = [
    "check_bool",
    "check_choice",
    "check_int",
    "check_number",
    "check_positive_int",
    "check_widths",
    "finite_vector",
    "is_int",
    "is_number",
    "move_to_device",
    "removed_keywords",
]

_F = TypeVar("_F", bound=Callable[..., Any])


def is_int(value: Any) -> bool:
    """An integer (Python or numpy), not a ``bool``."""
    return isinstance(value, Integral) and not isinstance(value, bool)


def is_number(value: Any) -> bool:
    """A finite real number (Python or numpy), not a ``bool``."""
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))


def check_int(
    name: str,
    value: Any,
    *,
    minimum: int | None = None,
    maximum: int | None = None,
    error: type[DroidInputError] = ConfigError,
) -> int:
    """``value`` as an ``int`` in ``[minimum, maximum]`` (either bound optional)."""
    ok = is_int(value) and (minimum is None or value >= minimum) and (
        maximum is None or value <= maximum)
    if not ok:
        if minimum is not None and maximum is not None:
            expected = f"an integer in [{minimum}, {maximum}]"
        elif minimum == 1:
            expected = "a positive integer"
        elif minimum is not None:
            expected = f"an integer >= {minimum}"
        elif maximum is not None:
            expected = f"an integer <= {maximum}"
        else:
            expected = "an integer"
        raise error(f"{name}: expected {expected}, got {value!r}")
    return int(value)


def check_positive_int(name: str, value: Any, *, error: type[DroidInputError] = ConfigError) -> int:
    """``value`` as an ``int`` >= 1."""
    return check_int(name, value, minimum=1, error=error)


def check_number(
    name: str,
    value: Any,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    min_open: bool = False,
    max_open: bool = False,
    error: type[DroidInputError] = ConfigError,
) -> float:
    """``value`` as a finite ``float`` within the bounds (closed, unless ``min_open`` /
    ``max_open``).

    The message names the interval: ``"lr: expected a finite number > 0, got -1.0"``,
    ``"gamma: expected a finite number in [0, 1], got 1.5"``.
    """
    ok = is_number(value)
    if ok:
        v = float(value)
        if minimum is not None:
            ok = v > minimum if min_open else v >= minimum
        if ok and maximum is not None:
            ok = v < maximum if max_open else v <= maximum
    if not ok:
        if minimum is not None and maximum is not None:
            left, right = "(" if min_open else "[", ")" if max_open else "]"
            interval = f" in {left}{minimum:g}, {maximum:g}{right}"
        elif minimum is not None:
            interval = f" {'>' if min_open else '>='} {minimum:g}"
        elif maximum is not None:
            interval = f" {'<' if max_open else '<='} {maximum:g}"
        else:
            interval = ""
        raise error(f"{name}: expected a finite number{interval}, got {value!r}")
    return float(value)


def check_bool(name: str, value: Any, *, error: type[DroidInputError] = ConfigError) -> bool:
    """``value`` as a ``bool`` (``True`` / ``False`` only, or numpy's ``bool_``)."""
    if not isinstance(value, (bool, np.bool_)):
        raise error(f"{name}: expected True or False, got {value!r}")
    return bool(value)


def check_choice(
    name: str, value: Any, choices: Collection[Any], *, error: type[DroidInputError] = ConfigError
) -> Any:
    """``value`` if it is one of ``choices`` (compared with ``==``; unhashable ones are refused)."""
    try:
        ok = value in choices
    except TypeError:  # an unhashable value against a set
        ok = False
    if not ok:
        listed = " or ".join(repr(c) for c in choices)
        raise error(f"{name}: expected {listed}, got {value!r}")
    return value


def check_widths(
    name: str, value: Any, *, error: type[DroidInputError] = ConfigError
) -> tuple[int, ...]:
    """A sequence of positive integers (hidden-layer widths) as a tuple; may be empty."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise error(f"{name}: expected a sequence of positive integer widths, got {value!r}")
    widths = tuple(value)
    if not all(is_int(h) and h >= 1 for h in widths):
        raise error(f"{name}: expected positive integer widths, got {widths!r}")
    return tuple(int(h) for h in widths)


def finite_vector(x: object, name: str, *, min_len: int = 1) -> np.ndarray:
    """``x`` as a finite float array [n] of at least ``min_len`` values.

    Raises :class:`~droid_rl.errors.DroidInputError` naming ``name`` otherwise.
    """
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DroidInputError(f"{name}: expected a numeric array of shape [n], got {x!r}") from exc
    if arr.ndim != 1 or arr.shape[0] < min_len:
        raise DroidInputError(
            f"{name}: expected shape [n] with n >= {min_len}, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise DroidInputError(f"{name}: expected finite values, found NaN or inf")
    return arr


def move_to_device(module, device: Any):
    """Move ``module`` (a torch ``nn.Module``) to ``device`` and return the ``torch.device``.

    Raises:
        ConfigError: ``device`` is not a device name torch knows, or not one this machine has.
    """
    import torch

    try:
        where = torch.device(device)
        module.to(where)
    except (RuntimeError, TypeError, AssertionError) as err:  # CUDA absent: torch asserts
        raise ConfigError(f"device: expected an available torch device, got {device!r} ({err})") from err
    return where


def removed_keywords(**replacements: str) -> Callable[[_F], _F]:
    """Decorate a public function so that a keyword it no longer takes names its replacement.

    ``replacements`` maps each removed keyword to what to write instead, e.g.
    ``@removed_keywords(iterations="training=TrainingConfig(iterations=...)")``. A call that passes
    one raises :class:`~droid_rl.errors.RemovedArgumentError`: ``"train_offline: iterations= was
    removed in favour of training=TrainingConfig(iterations=...)"``. The check runs before the
    function, only on the keyword names (nothing is evaluated); any other keyword is left to Python.
    The signature the function shows (``inspect.signature``, ``help``) stays its own.
    """
    def decorate(fn: _F) -> _F:
        name = fn.__qualname__.replace(".__init__", "")

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            gone = [k for k in replacements if k in kwargs]
            if gone:
                raise RemovedArgumentError(f"{name}: " + "; ".join(
                    f"{k}= was removed in favour of {replacements[k]}" for k in gone)
                    + " (see CHANGELOG.md)")
            return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate
