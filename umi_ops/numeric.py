"""Small numerical helpers shared by several stages."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["golden_section", "rate_stride"]


def rate_stride(fps: float, rate: float) -> int:
    """Every how many frames of a ``fps`` video one is taken to look at about ``rate`` frames a second (1 for
    29.97 fps at 30, 2 for 59.94 fps); 1 when either is unknown (0)."""
    return max(1, round(fps / rate)) if fps > 0 and rate > 0 else 1


def golden_section(fun: Callable[[float], float], lo: float, hi: float, iters: int | None = None,
                   tol: float | None = None) -> float:
    """Minimiser of a unimodal ``fun`` on [lo, hi]: ``iters`` steps, or until the bracket is
    narrower than ``tol`` (30 steps when neither is given)."""
    if iters is None and tol is None:
        iters = 30
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = fun(c), fun(d)
    k = 0
    while (iters is None or k < iters) and (tol is None or b - a > tol):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = fun(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = fun(d)
        k += 1
    return (a + b) / 2.0
