"""Statistics over independent runs (training seeds, evaluation starts), in plain Python.

This module imports :mod:`math` only, so a script that must not import torch or numpy
(``benchmarks/report.py`` loads this file by its path) reports the same intervals as the
library.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

__all__ = ["mean_ci95"]

#: Student's t 0.975 quantiles for 1..30 degrees of freedom (the normal's 1.96 beyond).
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
    2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
    2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


def mean_ci95(values: Iterable[float]) -> tuple[float, float | None]:
    """Mean and the half-width of its 95 % confidence interval (Student's t, n - 1 degrees
    of freedom) over independent runs such as training seeds; the half-width is None for
    one value (no interval).

    Example:
        >>> mean, half = mean_ci95([1.0, 2.0, 3.0])  # sd 1, t(0.975, 2) = 4.303
        >>> mean, round(half, 3)
        (2.0, 2.484)
        >>> mean_ci95([5.0])
        (5.0, None)
    """
    x = [float(v) for v in values]
    n = len(x)
    if n == 0:
        raise ValueError("mean_ci95 needs at least one value")
    mean = sum(x) / n
    if n == 1:
        return mean, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in x) / (n - 1))
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return mean, t * sd / math.sqrt(n)
