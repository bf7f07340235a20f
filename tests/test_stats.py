from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

import tdm_mbrl.stats
from tdm_mbrl.stats import mean_ci95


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
    assert imported <= {"__future__", "collections", "math"}, imported
