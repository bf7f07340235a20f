"""Smoke run of benchmarks/pets_planning.py, in-process at its quick preset."""

from __future__ import annotations

import json

import torch

from tdm_mbrl.args import parse_args


def test_pets_planning_quick_run_is_seeded_and_writes_its_json(tmp_path, load_script):
    bench = load_script("benchmarks", "pets_planning")
    argv = ["--preset", "quick", "--out-dir", str(tmp_path)]
    args = parse_args(bench.Args, argv, presets=bench.PRESETS)
    threads = torch.get_num_threads()
    try:
        report = bench.main(args)
    finally:
        torch.set_num_threads(threads)  # the benchmark sets its own; later tests keep theirs
    assert report["threads"] == 1 and report["ensemble"]["config"]["particles"] == 4
    assert report["provenance"]["config"]["mppi"]["num_samples"] == 8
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
    # The JSON on disk is the report (a quick run never writes the benchmark's results).
    assert json.loads((tmp_path / "quick.json").read_text())["wall_s"] == report["wall_s"]
