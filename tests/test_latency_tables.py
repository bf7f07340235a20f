"""plan_latency's and ensemble_cost's records word their own tables: each runs in-process at
tiny sizes, and the blocks it wrote are those that :func:`tables` words again from the saved
JSON, each row as wide as its columns."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from conftest import load_module

from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.stats import f2, g

TINY = MPPISettings(horizon=2, num_samples=4, noise_sigma=2.0)
# No batched step, no imagine, no profile: what a sweep or compile run adds, alone.
BASE_ONLY = {"num_envs": 0, "imagine_envs": "", "profile": ""}


@pytest.fixture(scope="module")
def plan_latency():
    return load_module("benchmarks", "plan_latency")


@pytest.fixture(scope="module")
def ensemble_cost():
    return load_module("benchmarks", "ensemble_cost")


def _saved(bench, record, path):
    """The record as saved, checked against what ``tables`` words from it again."""
    saved = json.loads(path.read_text())
    assert saved["tables"] == record["tables"] == bench.tables(saved)
    for b in saved["tables"]:
        assert all(len(row) == len(b["columns"]) for row in b.get("rows", [])), b
    return saved


def _run_plan_latency(bench, path, **kw):
    args = bench.Args(models="2x64", steps=1, planner=TINY, threads=1, quick=True,
                      results=str(path), **kw)  # fmt: skip
    return _saved(bench, bench.main(args), path)


def test_plan_latency_main_run_tables(plan_latency, tmp_path, one_thread):
    saved = _run_plan_latency(
        plan_latency, tmp_path / "main.json", num_envs=2, imagine_envs="1",
        imagine_horizons="2", horizons="1", profile="2x64",
    )  # fmt: skip
    step, by_h, imagine, profile = saved["tables"]  # no sweep, no compile
    m = saved["models"]["2x64"]
    row = dict(zip(step["columns"], step["rows"][0], strict=True))
    assert row["params"] == "100,611" and row["ratio: achieved ÷ matmul"] == g(m["ratio"], 2)
    assert by_h["columns"] == ["model", "H=1", "H=2", "H=1 ÷ H=2"]  # against the planner's H
    # The peak the fractions divide by is shown, and is the run's own.
    peak = g(saved["peak_matmul_gflops"])
    assert all(f"{peak} GFLOP/s" in b["text"][0] for b in (imagine, profile))
    assert imagine["rows"][0][-1] == g(saved["imagine"]["2x64"]["1x2"]["peak_fraction"], 2)


def test_plan_latency_sweep_tables_show_the_figure(plan_latency, tmp_path, one_thread):
    fig = tmp_path / "figures" / "cost.png"
    saved = _run_plan_latency(plan_latency, tmp_path / "sweep.json", sweep="1,2",
                              figure=str(fig), **BASE_ONLY)  # fmt: skip
    (sweep,) = saved["tables"]  # the sweep alone: its base step is no table of its own
    assert sweep["columns"][1:3] == ["1 env", "2 envs"]
    (shown,) = sweep["figures"]
    assert shown["path"] == "figures/cost.png" and (tmp_path / shown["path"]).is_file()


def test_plan_latency_compile_tables(plan_latency, tmp_path, one_thread, monkeypatch):
    """torch.compile replaced by the identity (inductor takes minutes): the compile run's
    code path and result, not a compiled speed."""
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: fn)
    saved = _run_plan_latency(plan_latency, tmp_path / "compile.json", compile=True, **BASE_ONLY)
    (compiled,) = saved["tables"]
    m = saved["models"]["2x64"]
    assert compiled["rows"][0][-1] == f2(m["ms_per_step"] / m["ms_per_step_compiled"])


def test_ensemble_cost_tables(ensemble_cost, tmp_path, one_thread, monkeypatch):
    """Each model measured in this process rather than its own (four fresh processes take
    seconds each): the result's shape, not its memory."""
    measure_here = lambda args, what: ensemble_cost.measure_model(  # noqa: E731
        {"args": dataclasses.asdict(args), "what": what}
    )
    monkeypatch.setattr(ensemble_cost, "_in_subprocess", measure_here)
    record = ensemble_cost.main(["--preset", "quick", "--out-dir", str(tmp_path)])
    saved = _saved(ensemble_cost, record, tmp_path / "quick.json")
    (table,) = saved["tables"]
    assert [r[0] for r in table["rows"]] == ["member", "ensemble_1", "ensemble_3", "sequential_3"]
    ratio = f2(saved["ratios_to_member"]["ensemble_3"])
    assert table["notes"][0].startswith(
        f"- 3 members vectorized (`ensemble_3`) ÷ one member: {ratio}×"
    )
    met = "met" if saved["meets_target"] else "not met"
    assert f"ensemble_3 at most 1.5x member): {met}." in table["notes"][2]
