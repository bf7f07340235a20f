"""Smoke run of benchmarks/pets_planning.py, in-process at its quick preset: its metrics, and
the record it writes with the tables worded from them."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from tdm_mbrl.args import parse_args
from tdm_mbrl.stats import f1, f2, g, mean_ci95, pm, ratio_claim, seed_ranges, verdict

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> dict[str, Any]:
    """One quick run for the module's tests: the script, its out dir, record and stdout."""
    spec = importlib.util.spec_from_file_location(
        "pets_planning", ROOT / "benchmarks" / "pets_planning.py"
    )
    bench = importlib.util.module_from_spec(spec)
    sys.modules["pets_planning"] = bench  # dataclasses resolve their annotations through it
    spec.loader.exec_module(bench)
    out = tmp_path_factory.mktemp("pets_planning")
    args = parse_args(
        bench.Args, ["--preset", "quick", "--out-dir", str(out)], presets=bench.PRESETS
    )
    threads, stdout = torch.get_num_threads(), io.StringIO()
    try:
        with contextlib.redirect_stdout(stdout):
            record = bench.main(args)
    finally:
        torch.set_num_threads(threads)  # the benchmark sets its own; later tests keep theirs
    return {"bench": bench, "out": out, "record": record, "stdout": stdout.getvalue()}


def test_pets_planning_quick_run_is_seeded_and_writes_its_json(quick_run):
    report, out = quick_run["record"], quick_run["out"]
    assert report["threads"] == 1 and report["ensemble"]["config"]["particles"] == 4
    assert report["provenance"]["config"]["mppi"]["num_samples"] == 8
    assert report["provenance"]["config"]["ensemble"] == report["ensemble"]["config"]
    # The planner's seeds alone decide its actions, batched or not.
    assert report["reproducibility"]["max_abs_action_diff"] == 0.0
    assert report["batched_vs_alone"]["max_abs_action_diff"] < 1e-4
    assert report["cost"]["ms_per_env_step_4_particles"] > 0
    assert report["cost"]["ms_per_env_step_1_particle"] > 0
    loop = report["closed_loop"]
    assert loop["seeds"] == [0, 1]
    for name in ("learned", "exact"):
        assert len(loop["controllers"][name]["returns"]) == 2
        assert loop["controllers"][name]["episode_steps"] == [20, 20]
    paired = loop["paired_learned_minus_exact"]
    assert paired["n"] == 2 and paired["low"] <= paired["mean"] <= paired["high"]
    assert any("evaluation seeds" in cut for cut in report["budget_cuts"])
    # The JSON on disk is the report (a quick run never writes the benchmark's results), and
    # the last stdout line is that record.
    saved = json.loads((out / "quick.json").read_text())
    assert saved["wall_s"] == report["wall_s"]
    assert json.loads(quick_run["stdout"].strip().splitlines()[-1]) == saved


def test_pets_planning_record_has_tables_built_from_its_own_result(quick_run):
    bench, out = quick_run["bench"], quick_run["out"]
    saved = json.loads((out / "quick.json").read_text())
    prov = saved["provenance"]
    assert prov["command"] and "benchmarks/pets_planning.py" in prov["measured"]
    # The tables regenerate from the record's metrics alone.
    metrics = {k: v for k, v in saved.items() if k not in ("provenance", "tables")}
    assert bench.tables(metrics) == saved["tables"] == quick_run["record"]["tables"]
    loop, checks, cost, seeds = saved["tables"]
    # One row per planner, its return the mean ± 95 % CI over the reset seeds.
    controllers = saved["closed_loop"]["controllers"]
    assert [row[0] for row in loop["rows"]] == ["MPPI, learned", "MPPI, exact"]
    for row, name in zip(loop["rows"], ("learned", "exact"), strict=True):
        s = controllers[name]
        assert row[2] == pm(*mean_ci95(s["returns"]), f1) and row[3] == f1(s["median"])
    assert seed_ranges(saved["closed_loop"]["seeds"]) in loop["text"][0]
    paired = saved["closed_loop"]["paired_learned_minus_exact"]
    ratio = saved["closed_loop"]["exact_over_learned"]
    assert ratio == controllers["exact"]["mean"] / controllers["learned"]["mean"]
    notes = " ".join(loop["notes"])
    assert verdict(paired["low"], paired["high"]) in notes
    assert verdict(paired["t_low"], paired["t_high"]) in notes
    assert f"{g(ratio, 4)}, {ratio_claim(ratio, paired)}" in notes
    # The checks and the cost, one row each, their cells the formatted metrics.
    rep = saved["reproducibility"]["max_abs_action_diff"]
    assert checks["rows"][0][3] == g(rep) and checks["rows"][0][4] == "identical actions"
    assert checks["rows"][1][3] == g(saved["batched_vs_alone"]["max_abs_action_diff"])
    assert [row[0] for row in cost["rows"]] == ["4", "1"]
    assert cost["rows"][0][1] == f2(saved["cost"]["ms_per_env_step_4_particles"])
    assert g(saved["cost"]["ratio"]) in " ".join(cost["notes"])
    assert seeds["topics"] == ["seeds"] and seeds["rows"][0][0] == "0-1"
