"""The report's number formats, shared by its sections (:mod:`droid_rl.protocol.report`,
:mod:`droid_rl.protocol.report_checks`, :mod:`droid_rl.protocol.anchors`)."""

from __future__ import annotations

import numpy as np

__all__ = ["fmt", "num"]


def fmt(x: float, d: int = 3) -> str:
    """``d`` decimals, or "n/a" for a value that is not finite."""
    return "n/a" if not np.isfinite(x) else f"{x:.{d}f}"


def num(x: float) -> str:
    """Three decimals, or four significant digits for large values (CartPole KL can reach 1e5)."""
    return f"{x:.3f}" if abs(x) < 1000 else f"{x:.4g}"
