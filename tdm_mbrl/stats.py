"""Statistics over independent runs (training seeds, evaluation starts), in plain Python, and
the shared rules that word a comparison from them.

A result's tables and sentences are written by the run that measured them (see
:mod:`tdm_mbrl.records`); every run words its claims with the rules here, so "not
distinguishable" or "within 2 %" means the same on every page. The rules are two-sided: an
interval that includes 0 is never read as "better", and a ratio is read against its paired
interval where there is one.

This module imports :mod:`math` only, so a script that must not import torch or numpy
(``benchmarks/report.py`` loads this file by its path) reports the same intervals as the
library.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = [
    "f1",
    "f2",
    "g",
    "in_interval",
    "mean_ci95",
    "overlap",
    "overlapping",
    "pm",
    "ratio_claim",
    "seed_ranges",
    "signed",
    "verdict",
]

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


# -- how a number is written in a table ----------------------------------------------------


def g(x: Any, digits: int = 3) -> str:
    """A number to ``digits`` significant figures; integers as they are; None (a value not
    measured, or not finite) as a dash, so every table writes numbers one way."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, bool | str):
        return str(x)
    if isinstance(x, int) or (isinstance(x, float) and x.is_integer() and abs(x) >= 100):
        return f"{int(x)}"
    return f"{x:.{digits}g}"


def f1(x: float | None) -> str:
    """One decimal (returns, seconds); None as a dash."""
    return "–" if x is None else f"{x:.1f}"


def f2(x: float | None) -> str:
    """Two decimals (milliseconds, ratios); None as a dash."""
    return "–" if x is None else f"{x:.2f}"


def pm(mean: Any, ci: Any, fmt=g) -> str:
    """``mean ± ci``, or the mean alone where there is no interval (one seed)."""
    return fmt(mean) if ci is None else f"{fmt(mean)} ± {fmt(ci)}"


def signed(x: float, digits: int = 1) -> str:
    """A difference with its sign always written."""
    return f"{x:+.{digits}f}"


def seed_ranges(seeds: Iterable[int]) -> str:
    """Seeds as ranges, the way the scripts' ``--seeds`` read them.

    Example:
        >>> seed_ranges([0, 1, 2, 5])
        '0-2, 5'
    """
    out: list[str] = []
    values = sorted(int(s) for s in seeds)
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        out.append(str(values[i]) if i == j else f"{values[i]}-{values[j]}")
        i = j + 1
    return ", ".join(out)


# -- what an interval supports --------------------------------------------------------------


def verdict(low: float, high: float) -> str:
    """What an interval of a difference (learned − exact) supports: one that includes 0 is
    not distinguishable from 0 (which is not to say equal)."""
    if low <= 0.0 <= high:
        return "the interval includes 0: not distinguishable (which is not to say equal)"
    return "the interval excludes 0: " + ("learned above exact" if low > 0 else "learned below")


def ratio_claim(ratio: float, paired: Mapping[str, float] | None = None) -> str:
    """The exact ÷ learned rule (returns are negative): >= 0.98 is within 2 % of exact; the
    paired interval of learned − exact, where given, says on which side the difference is,
    so a ratio above 1 with an interval above 0 reads "above", never "within".

    Example:
        >>> ratio_claim(1.5, {"low": 5.0, "high": 9.0})
        '≥ 0.98, and the paired interval excludes 0: learned above exact'
    """
    unclear = paired is not None and paired["low"] <= 0.0 <= paired["high"]
    if ratio < 0.98:
        text = "below 0.98: learned more than 2 % worse than exact"
        return text + (" by the means; the paired interval includes 0" if unclear else "")
    if paired is not None and paired["low"] > 0.0:
        return "≥ 0.98, and the paired interval excludes 0: learned above exact"
    text = "≥ 0.98: learned within 2 % of exact"
    if ratio > 1.0 and unclear:
        text += " (a ratio above 1 is not evidence that learned is better: see the interval)"
    return text


def in_interval(
    value: float, mean: float, ci: float | None, whose: str = "the", seeds: int | None = None
) -> str:
    """Where a single value lies against an interval (one that holds it is not
    distinguishable from it, neither above nor below). With ``seeds`` (the runs behind
    ``ci``, a 95 % interval of their mean) the value is one more run's: it is compared with
    the 95 % prediction interval of one run, ``ci * sqrt(seeds + 1)`` wide on each side.

    Example:
        >>> in_interval(0.00827, 0.00412, 0.00377, seeds=3)
        'inside the prediction interval for one seed: not distinguishable'
    """
    if ci is None:
        return "no interval (one seed)"
    kind = "interval"
    if seeds is not None and seeds > 1:
        ci, kind = ci * math.sqrt(seeds + 1), "prediction interval for one seed"
    if mean - ci <= value <= mean + ci:
        return f"inside {whose} {kind}: not distinguishable"
    return f"{'above' if value > mean + ci else 'below'} {whose} {kind}"


def overlapping(a: float, ha: float, b: float, hb: float) -> bool:
    """Whether the intervals ``a ± ha`` and ``b ± hb`` overlap (then, for independent 95 %
    intervals, the two are not distinguishable at these seeds)."""
    return a - ha <= b + hb and b - hb <= a + ha


def overlap(a: float, ha: float | None, b: float, hb: float | None) -> str:
    """How two independent 95 % intervals lie (:func:`overlapping`), as the end of a sentence:
    overlapping ones are not distinguishable at these seeds."""
    if ha is None or hb is None:
        return " (one of them is a single seed: no interval)."
    if overlapping(a, ha, b, hb):
        return "; the two 95 % intervals overlap: not distinguishable at these seeds."
    return "; the two 95 % intervals do not overlap."
