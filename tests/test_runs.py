"""Per-run result files: reused only under the same key, and assembled across seeds."""

from __future__ import annotations

import json

import pytest

from tdm_mbrl.runs import keep_closed_loop, models_across_seeds, reuse_or_run


def test_a_run_is_reused_under_its_key_and_run_again_under_another(tmp_path, capsys):
    path, calls = tmp_path / "env" / "run.json", []

    def run():
        calls.append(1)
        return {"mse_1": float(len(calls))}

    assert reuse_or_run(path, {"seed": 0}, run, "run") == {"mse_1": 1.0}
    assert reuse_or_run(path, {"seed": 0}, run, "run") == {"mse_1": 1.0}
    assert "run: from" in capsys.readouterr().out and len(calls) == 1
    assert reuse_or_run(path, {"seed": 1}, run, "run") == {"mse_1": 2.0}  # a changed setting
    on_file = json.loads(path.read_text())
    assert on_file["key"] == {"seed": 1} and on_file["provenance"]["code_version"]


def test_models_across_seeds_count_the_seeds_that_ran_each_model():
    per_seed = [
        {"models": {"a": {"mse_1": 1.0, "params": 3}, "b": {"mse_1": 5.0, "params": 7}}},
        {"models": {"a": {"mse_1": 2.0, "params": 3}}},
    ]
    out = models_across_seeds(per_seed)
    assert out["a"]["seeds"] == 2 and out["a"]["mse_1"] == pytest.approx(1.5)
    assert out["a"]["mse_1_ci95"] > 0 and out["b"]["mse_1_ci95"] is None
    assert out["b"] == {"seeds": 1, "params": 7, "mse_1": 5.0, "mse_1_ci95": None,
                        "mse_1_per_seed": [5.0]}  # fmt: skip


def test_an_open_loop_rerun_keeps_the_earlier_closed_loop_once():
    before = {"closed_loop": {"mean": -1.0, "carried_over_from": "v1"},
              "figures": ["f/refit_rounds.png", "f/trajectory.png"]}  # fmt: skip
    kept = keep_closed_loop({"figures": ["f/trajectory.png"]}, before, "v2")
    assert kept["closed_loop"]["carried_over_from"] == "v1"  # named by the run that made it
    assert kept["figures"] == ["f/trajectory.png", "f/refit_rounds.png"]
    assert keep_closed_loop({"figures": []}, {}) == {"figures": []}
