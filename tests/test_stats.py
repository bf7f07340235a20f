from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

import tdm_mbrl.stats
from tdm_mbrl.stats import in_interval, mean_ci95, overlap, ratio_claim, seed_ranges, verdict


def test_mean_ci95_uses_students_t():
    mean, half = mean_ci95([1.0, 2.0, 3.0])  # sd 1, n 3: t(0.975, 2) = 4.303
    assert mean == 2.0 and half == pytest.approx(4.303 / math.sqrt(3))
    assert mean_ci95([5.0, 5.0])[1] == 0.0 and mean_ci95([5.0]) == (5.0, None)
    many = np.arange(100.0)  # beyond the table: the normal quantile
    assert mean_ci95(many)[1] == pytest.approx(1.96 * many.std(ddof=1) / 10)
    with pytest.raises(ValueError, match="at least one value"):
        mean_ci95([])


def test_stats_imports_only_the_standard_library():
    """benchmarks/report.py loads this file by its path and must not import torch or numpy."""
    tree = ast.parse(Path(tdm_mbrl.stats.__file__).read_text())
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import)
        for alias in node.names
    } | {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert imported <= {"__future__", "collections", "math", "typing"}, imported


def test_claim_wording():
    assert "not distinguishable" in verdict(-0.2, 7.7)
    assert "excludes 0" in verdict(0.1, 2.0)
    assert "within 2 % of exact" in ratio_claim(0.99)
    assert "within 2 %" not in ratio_claim(0.97)
    # A single value inside an interval is not distinguishable from it.
    assert "inside" in in_interval(5139.0, 5254.0, 3129.0)
    assert in_interval(1.0, 5.0, None) == "no interval (one seed)"
    assert "overlap: not distinguishable" in overlap(1.0, 1.0, 2.5, 1.0)
    assert "do not overlap" in overlap(1.0, 0.5, 2.5, 0.5)
    assert "single seed" in overlap(1.0, None, 2.5, 1.0)
    assert seed_ranges([5, 0, 2, 1]) == "0-2, 5"


def test_ratio_claim_is_two_sided():
    assert "learned above exact" in ratio_claim(1.5, {"low": 5.0, "high": 9.0})
    assert "within 2 %" in ratio_claim(1.01, {"low": -1.0, "high": 2.0})
    assert "not evidence" in ratio_claim(1.01, {"low": -1.0, "high": 2.0})
    worse = ratio_claim(0.9, {"low": -3.0, "high": 1.0})
    assert "more than 2 % worse" in worse and "includes 0" in worse


def test_one_seed_is_judged_by_the_prediction_interval_of_one_seed():
    # A 3-seed mean 0.00412 ± 0.00377: one more seed at 0.00827 lies outside the interval of
    # the mean but inside the prediction interval for one seed (± 0.00377 * 2).
    assert in_interval(0.00827, 0.00412, 0.00377).startswith("above the interval")
    got = in_interval(0.00827, 0.00412, 0.00377, seeds=3)
    assert got == "inside the prediction interval for one seed: not distinguishable"
    assert in_interval(0.02, 0.00412, 0.00377, seeds=3).startswith("above")
