"""Smoke runs of the planning and speed benchmarks, in-process at tiny budgets, and every
script's command line."""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from pathlib import Path

import pytest

from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
    (p.parent.name, p.stem)
    for folder in ("examples", "benchmarks")
    for p in (ROOT / folder).glob("*.py")
    if p.stem != "report"
)


@pytest.mark.parametrize("folder, name", SCRIPTS)
def test_every_script_parses_its_help_with_the_one_parser(
    folder, name, load_script, capsys, monkeypatch
):
    # Whatever module of that name another test file imported stays as it was afterwards.
    monkeypatch.delitem(sys.modules, name, raising=False)
    script = load_script(folder, name)
    presets = getattr(script, "PRESETS", None)
    with pytest.raises(SystemExit) as exit_info:
        parse_args(script.Args, ["--help"], presets=presets)
    out = capsys.readouterr().out
    assert exit_info.value.code == 0 and "--help" in out
    assert "obs-dim" not in out  # the data's dimensions are never flags
    for preset in presets or ():
        assert isinstance(
            parse_args(script.Args, ["--preset", preset], presets=presets), script.Args
        )


def test_closed_loop_batched_against_serial(tmp_path, load_script):
    bench = load_script("benchmarks", "closed_loop")
    args = bench.Args(
        seeds="0-2",
        controllers="mppi_learned,cem_exact,random",
        max_steps=8,
        train_trajectories=6,
        train=TrainConfig(**TrainConfig.schedule(3), progress=False),
        # Small planners: the test is about batched against serial, not about planning well.
        mppi=MPPISettings(horizon=5, num_samples=32, noise_sigma=2.0),
        cem=CEMSettings(horizon=5, num_samples=32, num_elites=4, noise_sigma=1.0),
        num_envs=2,
        serial_seeds=2,
        out_dir=str(tmp_path),
        progress=False,
        quick=True,
    )
    report = bench.main(args)
    assert report["num_envs"] == 2 and report["wall_s"] > 0
    assert report["provenance"]["config"]["args"]["seeds"] == "0-2"
    for summary in report["controllers"].values():
        assert len(summary["returns"]) == 3
        assert summary["episodes_per_s"] > 0 and summary["speedup"] > 0
        assert summary["serial_seeds"] == [0, 1]
        assert summary["serial_max_abs_diff"] < 1e-2  # the same episodes, batched or not


def test_tune_planners_ranks_a_tiny_grid(load_script, capsys):
    bench = load_script("benchmarks", "tune_planners")
    argv = ["--seeds", "1000-1001", "--max-steps", "4", "--temperatures", "0.2", "--noise-sigmas",
            "1.0,2.0", "--cem-noise-sigmas", "1.0", "--threads", "1", "--quick"]  # fmt: skip
    report = bench.main(argv)
    assert [len(report[p]) for p in ("mppi", "cem")] == [2, 1]
    assert report["defaults"] == {
        "mppi": {"temperature": 0.2, "noise_sigma": 2.0}, "cem": {"cem_noise_sigma": 1.0}
    }  # fmt: skip
    assert {"temperature", "noise_sigma", "mean_return", "minus_best"} <= set(report["mppi"][0])
    assert report["provenance"]["config"]["args"]["seeds"] == "1000-1001"


def test_plan_latency_reports_the_flop_ratio(load_script):
    bench = load_script("benchmarks", "plan_latency")
    planner = MPPISettings(horizon=5, num_samples=8, noise_sigma=2.0)
    args = bench.Args(models="2x64", steps=2, num_envs=2, planner=planner, imagine_envs="1,2",
                      imagine_horizons="3", horizons="2", quick=True)  # fmt: skip
    report = bench.main(args)
    one = report["models"]["2x64"]
    # imagine alone at each env count, against the same run's peak matmul.
    imagine = report["imagine"]["2x64"]
    assert set(imagine) == {"1x3", "2x3"} and report["peak_matmul_gflops"] > 0
    assert all(v["ms"] > 0 and 0 < v["peak_fraction"] for v in imagine.values())
    assert one["params"] == 100611
    # FLOPs per step: close to 2 * linear params * tokens, plus attention.
    assert 2 * 98304 * 8 * 5 < one["gflop_per_step"] * 1e9 < 2 * 100611 * 8 * 5 * 1.5
    assert one["achieved_flops"] > 0 and 0 < one["ratio"] < 1
    assert one["ms_per_env_step_batched"] > 0
    # The same N at a shorter horizon, and where imagine's time goes at each imagine horizon.
    assert set(one["ms_per_env_step_batched_by_horizon"]) == {2, 5}
    groups = report["profile"]["2x64"]["2x3"]["groups"]
    assert abs(sum(g["share"] for g in groups.values()) - 1) < 1e-6
    assert groups["linear (addmm, baddbmm, mm)"]["share"] > 0
    assert groups["linear (addmm, baddbmm, mm)"]["gflops"] > 0


def test_imagine_and_train_benchmarks_run_at_tiny_sizes(load_script):
    imagine = load_script("benchmarks", "imagine")
    argv = ["--history", "4", "--horizon", "3", "--num-samples", "8", "--model.context-length",
            "6", "--model.n-layer", "1", "--model.n-embd", "16", "--repeats", "1", "--threads", "1", "--quick"]  # fmt: skip
    report = imagine.main(parse_args(imagine.Args, argv))
    assert report["max_abs_diff"] < 1e-3 and report["args"]["model"]["context_length"] == 6
    # A smoke run records the quick fingerprint of the machine, marked as such.
    assert report["provenance"]["machine"]["matmul_size"] == 512
    with pytest.raises(SystemExit, match="^error: .*pass --model.context-length 69"):
        imagine.main(["--history", "40"])  # 40 + 30 - 1 > 61: one error line, nothing run
    train = load_script("benchmarks", "train")
    argv = ["--train.batch-size", "4", "--model.context-length", "8", "--model.n-layer", "1",
            "--model.n-embd", "16", "--train.steps", "2", "--threads", "1", "--quick"]  # fmt: skip
    report = train.main(parse_args(train.Args, argv))
    assert report["tokens_per_s"] > 0 and report["args"]["train"]["steps"] == 2
    assert report["provenance"]["config"]["args"]["train"]["steps"] == 2


def pets_loop_args(bench, **changes):
    base = bench.Args()
    return dataclasses.replace(
        base,
        model=dataclasses.replace(base.model, context_length=16),
        train=TrainConfig(**TrainConfig.schedule(5), progress=False),
        refit=TrainConfig(**TrainConfig.schedule(3), progress=False),
        planner=dataclasses.replace(base.planner, horizon=5, num_samples=16),
        quick=True,
        **changes,
    )


@pytest.mark.slow  # a learning or benchmark run: the default suite keeps to 90 s
def test_pets_loop_counts_real_steps_and_compares_with_exact(load_script):
    bench = load_script("benchmarks", "pets_loop")
    args = pets_loop_args(bench, seeds="0-1", eval_seeds="0-1", random_episodes=2, rounds=1,
                          round_envs=2, max_steps=10, num_envs=2)  # fmt: skip
    report = bench.main(args)
    assert report["real_steps"] == 2 * 10 + 1 * 2 * 10  # random, then one round of 2 episodes
    assert len(report["learned"]["per_seed"]) == 2 and len(report["exact"]["returns"]) == 2
    assert report["exact_over_learned"] == report["exact"]["mean"] / report["learned"]["mean"]
    assert report["runs"][0]["rounds"][0]["collect_seeds"] == [20_000, 20_001]
    assert report["runs"][1]["rounds"][0]["collect_seeds"] == [21_000, 21_001]


def test_pets_loop_refuses_a_plan_over_budget(load_script):
    bench = load_script("benchmarks", "pets_loop")
    with pytest.raises(SystemExit, match="exceed --budget 5000"):
        bench.main(bench.Args(random_episodes=10, rounds=4, round_envs=5))


def test_cli_any_env_averages_only_the_seeds_that_have_a_figure(load_script, monkeypatch):
    # evaluate reports a termination recall of None on data with no terminal step.
    monkeypatch.delitem(sys.modules, "cli_any_env", raising=False)
    bench = load_script("benchmarks", "cli_any_env")
    assert bench._mean_ci([None, None]) == {"mean": None, "ci95": None, "seeds": 0}
    both = bench._mean_ci([1.0, None, 3.0])
    assert both["mean"] == 2.0 and both["seeds"] == 2


def test_cli_any_env_passes_flags_the_train_command_takes(load_script, monkeypatch):
    from tdm_mbrl.__main__ import StoreFacts, parse

    monkeypatch.delitem(sys.modules, "cli_any_env", raising=False)
    bench = load_script("benchmarks", "cli_any_env")
    flags = shlex.split(bench.Args().train_flags) + ["--train.seed", "1"]
    args = parse(["train", "--data", "d", "--out", "o", *flags], store=StoreFacts(11, 3))
    assert (args.train.steps, args.model.n_layer, args.train.seed) == (1500, 2, 1)


def test_fast_decode_check_writes_its_record(tmp_path, load_script):
    from tdm_mbrl.envs import collect
    from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

    bench = load_script("benchmarks", "fast_decode_check")
    store = collect("Pendulum-v1", 2, horizon=12, path=tmp_path / "data", progress=False)
    model = TransformerWorldModel(WorldModelConfig(3, 1, context_length=12, n_layer=1, n_embd=16))
    model.save(tmp_path / "model.pt")
    out = tmp_path / "check.json"
    report = bench.main(["--checkpoint", str(tmp_path / "model.pt"), "--data", str(store.path),
                         "--episodes", "2", "--context", "4", "--horizon", "3", "--shifts",
                         "0,1", "--out", str(out), "--quick"])  # fmt: skip
    assert set(report["shifts"]) == {"0.0", "1.0"} and report["histories"] == 2
    assert all(v["fast_vs_reference_max_abs"] < 1e-4 for v in report["shifts"].values())
    assert json.loads(out.read_text()) == report
    assert report["provenance"]["config"]["args"]["out"] == str(out)


@pytest.mark.slow  # four processes, each importing torch
def test_ensemble_cost_quick_preset_writes_to_its_out_dir(tmp_path, load_script):
    bench = load_script("benchmarks", "ensemble_cost")
    report = bench.main(["--preset", "quick", "--out-dir", str(tmp_path), "--threads", "1"])
    assert json.loads((tmp_path / "quick.json").read_text()) == report
    assert set(report["models"]) == {"member", "ensemble_1", "ensemble_3", "sequential_3"}
    with pytest.raises(SystemExit, match="^error: kind must be one of"):
        bench.main(["--kind", "gp"])
