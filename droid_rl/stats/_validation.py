"""Input checks shared by the statistics modules (private)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from droid_rl.errors import DroidInputError


def check_alpha(alpha: float) -> float:
    """``alpha`` as a float in (0, 1)."""
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not (0.0 < alpha < 1.0):
        raise DroidInputError(f"alpha: expected a significance level in (0, 1), got {alpha!r}")
    return float(alpha)


def check_block_table(
    table: object,
    method_names: Sequence[str],
    *,
    min_methods: int,
    min_blocks: int = 3,
) -> tuple[np.ndarray, list[str]]:
    """A complete block design: ``table`` [n_blocks, n_methods] of finite floats, one column per
    method name.

    Rows are the blocks (demonstrations), columns the treatments (methods).
    """
    try:
        values = np.asarray(table, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DroidInputError(
            "table: expected a numeric array of shape [n_blocks, n_methods], "
            f"got {type(table).__name__}"
        ) from exc
    if values.ndim != 2:
        raise DroidInputError(
            "table: expected shape [n_blocks, n_methods] (demonstrations as rows), "
            f"got shape {values.shape}"
        )
    if not np.all(np.isfinite(values)):
        raise DroidInputError(
            "table: expected finite values, found NaN or inf (drop incomplete blocks first)"
        )
    if isinstance(method_names, str):
        raise DroidInputError(
            "method_names: expected a sequence of method names, got a single string"
        )
    names = [str(name) for name in method_names]
    n_blocks, n_methods = values.shape
    if len(names) != n_methods:
        raise DroidInputError(
            f"method_names: expected {n_methods} names (one per column of table), got {len(names)}"
        )
    if len(set(names)) != len(names):
        raise DroidInputError(f"method_names: expected unique names, got {names}")
    if n_methods < min_methods:
        raise DroidInputError(
            f"table: expected at least {min_methods} methods (columns), got {n_methods}"
        )
    if n_blocks < min_blocks:
        raise DroidInputError(
            f"table: expected at least {min_blocks} blocks (demonstrations, rows), got {n_blocks}"
        )
    return values, names
