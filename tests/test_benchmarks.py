"""Smoke runs of the planning benchmarks, in-process at tiny budgets."""

from __future__ import annotations


def test_closed_loop_batched_against_serial(tmp_path, load_script):
    bench = load_script("benchmarks", "closed_loop")
    args = bench.Args(
        seeds="0-2",
        controllers="mppi_learned,cem_exact,random",
        max_steps=8,
        train_trajectories=6,
        train_steps=3,
        num_envs=2,
        serial_seeds=2,
        out_dir=str(tmp_path),
        progress=False,
    )
    report = bench.main(args)
    assert report["num_envs"] == 2 and report["wall_s"] > 0
    for summary in report["controllers"].values():
        assert len(summary["returns"]) == 3
        assert summary["episodes_per_s"] > 0 and summary["speedup"] > 0
        assert summary["serial_seeds"] == [0, 1]
        assert summary["serial_max_abs_diff"] < 1e-2  # the same episodes, batched or not


def test_plan_latency_reports_the_flop_ratio(load_script):
    bench = load_script("benchmarks", "plan_latency")
    report = bench.main(bench.Args(models="2x64", steps=2, num_envs=2, horizon=5, num_samples=8))
    one = report["models"]["2x64"]
    assert one["params"] == 100611
    # FLOPs per step: close to 2 * linear params * tokens, plus attention.
    assert 2 * 98304 * 8 * 5 < one["gflop_per_step"] * 1e9 < 2 * 100611 * 8 * 5 * 1.5
    assert one["achieved_flops"] > 0 and 0 < one["ratio"] < 1
    assert one["ms_per_env_step_batched"] > 0 and one["ms_per_step_generic"] > 0


def test_pets_loop_counts_real_steps_and_compares_with_exact(load_script):
    bench = load_script("benchmarks", "pets_loop")
    args = bench.Args(seeds="0-1", eval_seeds="0-1", random_episodes=2, rounds=1, round_envs=2,
                      train_steps=5, refit_steps=3, max_steps=10, horizon=5, num_samples=16,
                      context_length=16, num_envs=2)  # fmt: skip
    report = bench.main(args)
    assert report["real_steps"] == 2 * 10 + 1 * 2 * 10  # random, then one round of 2 episodes
    assert len(report["learned"]["per_seed"]) == 2 and len(report["exact"]["returns"]) == 2
    assert report["exact_over_learned"] == report["exact"]["mean"] / report["learned"]["mean"]
    assert report["runs"][0]["rounds"][0]["collect_seeds"] == [20_000, 20_001]


def test_pets_loop_refuses_a_plan_over_budget(load_script):
    import pytest

    bench = load_script("benchmarks", "pets_loop")
    with pytest.raises(SystemExit, match="exceed --budget 5000"):
        bench.main(bench.Args(random_episodes=10, rounds=4, round_envs=5))
