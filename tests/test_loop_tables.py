"""The tables of cli_any_env, pets_loop, tune_planners and scale: worded from a result shaped
like each script's ``measure`` output (built here by hand: the runs take minutes), consistent,
the same after a JSON round trip, and their claims following the numbers."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from conftest import load_module

from tdm_mbrl.records import BLOCK_KEYS, json_safe


@pytest.fixture(scope="module")
def scripts():
    return {n: load_module("benchmarks", n) for n in ("cli_any_env", "pets_loop", "tune_planners", "scale")}  # fmt: skip


def consistent(module, result: dict[str, Any]) -> list[dict[str, Any]]:
    """``module.tables(result)``, checked: known keys, text cells, as many cells per row as
    columns, strict JSON, and equal to the tables of the result read back from JSON."""
    blocks = module.tables(result)
    assert blocks
    for b in blocks:
        assert set(b) <= set(BLOCK_KEYS), b
        for row in b.get("rows", []):
            assert len(row) == len(b["columns"]), (b["columns"], row)
            assert all(isinstance(c, str) for c in row)
    json.dumps(blocks, allow_nan=False)
    assert module.tables(json.loads(json.dumps(json_safe(result)))) == blocks
    return blocks


def text_of(blocks: list[dict[str, Any]]) -> str:
    return "\n".join(line for b in blocks for key in ("text", "notes") for line in b.get(key, []))


def seeds_rows(blocks: list[dict[str, Any]]) -> list[list[str]]:
    shown = [b for b in blocks if b.get("topics") == ["seeds"]]
    assert all(b["columns"] == ["seeds", "used for"] for b in shown)  # the page merges them
    return [r for b in shown for r in b["rows"]]


# -- cli_any_env ---------------------------------------------------------------------------


def _stat(mean: float | None, ci: float | None, seeds: int = 3) -> dict[str, Any]:
    return {"mean": mean, "ci95": ci, "seeds": seeds}


def cli_result() -> dict[str, Any]:
    run = {"seed": 0, "test_episodes": 15, "test_steps": 311, "models": {}, "heads": {}}
    return {
        "env": "Hopper-v5",
        "seeds": [0, 1, 2],
        "data": {"path": "d", "episodes": 300, "steps": 6677, "added": 300},
        "models": {
            "transformer": {
                "mse_1": _stat(0.004, 0.0003),
                "mse_10": _stat(0.02, 0.007),
                "mse_30": _stat(math.nan, math.nan),
                "valid_horizon": _stat(33.0, 26.0),
            },
            "constant": {
                "mse_1": _stat(0.3, 0.0),
                "mse_10": _stat(1.07, 0.0),
                "mse_30": _stat(math.nan, math.nan),
                "valid_horizon": _stat(1.0, 0.0),
            },
        },  # fmt: skip
        "heads": {
            "reward_mse": _stat(0.012, 0.0001),
            "reward_var": _stat(0.209, 0.0),
            "termination_accuracy": _stat(0.994, 0.0),
            "termination_recall": _stat(None, None, 0),
            "terminal_fraction": _stat(0.0, 0.0),
        },  # fmt: skip
        "transformer_over_constant_mse_10": 0.02 / 1.07,
        "threads": 1,
        "runs": [run, {**run, "seed": 1}, {**run, "seed": 2}],
        "wall_s": 373.0,
    }


def test_cli_any_env_tables_word_the_intervals(scripts):
    result = cli_result()
    [b] = consistent(scripts["cli_any_env"], result)
    assert b["columns"] == ["model", "MSE@1", "MSE@10", "MSE@30", "valid horizon"]
    assert b["rows"][0][2] == "0.02 ± 0.007" and b["rows"][1][2] == "1.07"  # no ± where 0
    assert b["rows"][0][3] == "–"  # NaN: not measured
    notes = text_of([b])
    assert "(every figure of constant)" in notes and "not measured" in notes
    assert "Transformer ÷ constant MSE@10" in notes and "1/53.5" in notes
    assert "intervals do not overlap" in notes and "no terminal step to find" in notes
    # The transformer's interval reaching the constant's value: the sentence turns.
    result["models"]["transformer"]["mse_10"] = _stat(0.9, 0.5)
    result["transformer_over_constant_mse_10"] = 0.9 / 1.07
    assert "intervals overlap: not distinguishable" in text_of(consistent(scripts["cli_any_env"], result))  # fmt: skip


# -- pets_loop -----------------------------------------------------------------------------


def _paired(mean: float, low: float, high: float, n: int) -> dict[str, float]:
    return {"mean": mean, "low": low, "high": high, "n": n}


def pets_result(learned: list[float], paired: dict[str, float], eval_seeds: str = "0-49"):
    exact = -140.0
    runs = [
        {"seed": s, "data_seed": 10_000 + 1000 * s, "real_steps": 5000, "mean": m,
         "returns": [m, m], "paired_learned_minus_exact": paired,
         "rounds": [{"round": r, "collect_seeds": [20_000 + 1000 * s + 2 * r + e for e in (0, 1)],
                     "returns": [m, m], "mean": m} for r in range(2)]}
        for s, m in enumerate(learned)
    ]  # fmt: skip
    mean = sum(learned) / len(learned)
    sd = math.sqrt(sum((x - mean) ** 2 for x in learned) / (len(learned) - 1))
    settings = {
        "seeds": "0-2", "eval_seeds": eval_seeds, "budget": 5000, "random_episodes": 10,
        "rounds": 2, "round_envs": 2, "share": 0.5, "real_context": 8, "max_steps": None,
        "num_envs": 50, "threads": 2, "quick": False,
        "model": {"obs_dim": 3, "action_dim": 1, "context_length": 32, "n_layer": 2, "n_embd": 64},
        "train": {"steps": 1500, "betas": (0.9, 0.95)}, "refit": {"steps": 300},
        "planner": {"horizon": 20, "num_samples": 200, "noise_sigma": 2.0, "iterations": 1,
                    "temperature": 0.2, "seed": 0},
    }  # fmt: skip
    return {
        "env": "Pendulum-v1", "threads": 2, "budget": 5000, "real_steps": 5000,
        "eval_seeds": eval_seeds, "exact": {"mean": exact, "returns": [exact, exact]},
        "learned": {"per_seed": learned, "mean": mean, "ci95": 4.303 * sd / math.sqrt(3)},
        "exact_over_learned": exact / mean,
        "exact_over_learned_per_seed": [exact / m for m in learned],
        "paired_learned_minus_exact": paired, "settings": settings, "runs": runs, "wall_s": 715.0,
    }  # fmt: skip


def test_pets_loop_tables_read_the_ratio_against_the_paired_interval(scripts):
    bench = scripts["pets_loop"]
    blocks = consistent(bench, pets_result([-138.0, -141.0, -139.5], _paired(0.9, -1.0, 3.5, 150)))
    table = blocks[0]
    assert table["columns"] == ["", "mean return, seeds 0-49", "exact ÷ learned"]
    assert table["rows"][1] == ["MPPI, learned, training seed 0 / 1 / 2", "-138.0 / -141.0 / -139.5",
                                "1.014 / 0.9929 / 1.004"]  # fmt: skip
    notes = text_of(blocks)
    assert "on 3 of 3 training seeds" in notes
    assert "the paired interval excludes 0" not in notes and "within 2 % of exact" in notes
    assert "includes 0: not distinguishable" in notes
    # A paired interval above 0: learned above exact, never "within".
    above = text_of(consistent(bench, pets_result([-120.0, -121.0, -119.0], _paired(20.0, 18.0, 22.0, 150))))  # fmt: skip
    assert "paired interval excludes 0: learned above exact" in above
    assert "within 2 % of exact (" not in above
    rows = seeds_rows(blocks)
    assert rows[0] == ["0-49", "reported: plan-collect-refit evaluation"]
    assert rows[1][0] == "20000-20003, 21000-21003, 22000-22003"
    assert rows[2][0] == "data seeds 10000, 11000, 12000"
    tuned = pets_result([-138.0, -141.0, -139.5], _paired(0.9, -1.0, 3.5, 150), "1000-1049")
    assert seeds_rows(bench.tables(tuned))[0] == ["1000-1049", "plan-collect-refit tuning"]


# -- tune_planners -------------------------------------------------------------------------


def _setting(mean: float, minus: tuple[float, float, float], **values: float) -> dict[str, Any]:
    return values | {"mean_return": mean, "ci95": 24.0, "returns": [mean] * 4,
                     "minus_best": _paired(*minus, 4)}  # fmt: skip


def tune_result(default_minus: tuple[float, float, float]) -> dict[str, Any]:
    return {
        "seeds": "1000-1003",
        "threads": 1,
        "defaults": {
            "mppi": {"temperature": 0.2, "noise_sigma": 2.0},
            "cem": {"cem_noise_sigma": 1.0},
        },  # fmt: skip
        "mppi": [
            _setting(-160.3, (0.0, 0.0, 0.0), temperature=0.1, noise_sigma=3.0),
            _setting(-160.5, default_minus, temperature=0.2, noise_sigma=2.0),
        ],
        "cem": [
            _setting(-165.8, (0.0, 0.0, 0.0), cem_noise_sigma=1.0),
            _setting(-166.4, (-0.6, -6.2, 2.7), cem_noise_sigma=2.0),
        ],
    }


def test_tune_planners_tables_read_the_default_against_the_best(scripts):
    bench = scripts["tune_planners"]
    blocks = consistent(bench, tune_result((-0.24, -1.11, 0.95)))
    mppi, cem, seeds = blocks
    assert mppi["columns"] == ["temperature", "noise_sigma", "mean return ± 95 % CI",
                               "minus best (95 % CI)", ""]  # fmt: skip
    assert mppi["rows"][1] == ["0.2", "2", "-160.5 ± 24.0", "-0.24 (-1.11 to +0.95)", "default"]
    assert "against the best, paired over the 4 seeds: -0.24" in text_of([mppi])
    assert "includes 0: not distinguishable" in text_of([mppi])
    assert "The CEM default (1) is the best of the grid." in text_of([cem])
    assert seeds_rows(blocks) == [["1000-1003", "planner tuning (exact dynamics)"]]
    # A paired interval below 0: the default is below the best (never "learned below").
    below = text_of(consistent(bench, tune_result((-0.24, -0.4, -0.1))))
    assert "the interval excludes 0: the default below the best" in below
    assert "learned" not in below


# -- scale ---------------------------------------------------------------------------------


def scale_result(collected: int) -> dict[str, Any]:
    run = {"steps_per_s": 29.0, "sample_ms_per_batch": 1.29, "step_ms": 34.5, "peak_rss_mb": 476.0}
    return {
        "env": "Pendulum-v1", "threads": 2, "num_trajectories": 100_000, "horizon": 200,
        "store_gb": 1.18, "collect_s": 147.0, "collected_trajectories": collected,
        "train_steps_per_s": 29.0,
        "train": {"large": {"episodes": 100_000, **run}, "small": {"episodes": 1000, **run}},
        "peak_rss_mb": {"large": 476.0, "small": 454.0, "ratio": 476.0 / 454.0,
                        "compares": "training on 100000 against 1000 trajectories"},
        "ddp_tokens_per_s": {"1": 25_400.0, "2": 21_900.0}, "ddp_speedup": 21_900.0 / 25_400.0,
        "ddp_compares": "2 gloo ranks x 1 thread against 1 process x 2 threads, global batch 64",
        "args": {"collect_workers": 2,
                 "model": {"context_length": 16, "n_layer": 3, "n_embd": 128},
                 "train": {"steps": 300, "batch_size": 64, "window": None}},
    }  # fmt: skip


def test_scale_tables_say_what_each_ratio_compares(scripts):
    bench = scripts["scale"]
    blocks = consistent(bench, scale_result(100_000))
    text = text_of(blocks)
    assert "`collect` wrote 100000 random-action Pendulum-v1 trajectories of 200 steps" in text
    assert "the 3x128 transformer" in text.lower() and "64 windows of 16" in text
    assert "476 MB against 454 MB (large ÷ small: 1.05×)" in text
    assert "21.9k against 25.4k tokens/s (2 ranks ÷ 1 process: 0.862×)" in text
    assert "One run of each" in text
    # A resumed collection says so: its time is not that of the whole set.
    resumed = text_of(consistent(bench, scale_result(400)))
    assert "found 99600 of 100000" in resumed and "wrote 400" in resumed


# -- closed_loop ---------------------------------------------------------------------------


def closed_loop_result(paired: tuple[float, float, float], num_envs: int = 50) -> dict[str, Any]:
    def ctl(mean: float, serial: bool) -> dict[str, Any]:
        out = {"mean": mean, "median": mean + 20, "std": 80.0, "min": mean - 230,
               "ms_per_step": 25.0, "ms_per_env_step": 0.5, "episodes_per_s": 8.7, "wall_s": 11.5}  # fmt: skip
        if serial:
            out |= {"serial_seeds": [0, 1, 2, 3], "serial_episodes_per_s": 0.83,
                    "speedup": 8.7 / 0.83, "serial_max_abs_diff": 0.0}  # fmt: skip
        return out

    serial = num_envs > 1
    mean, low, high = paired
    return {
        "env": "Pendulum-v1", "seeds": list(range(100)), "threads": 2, "train_s": 196.0,
        "checkpoint": "m.pt", "num_envs": num_envs, "wall_s": 2035.0,
        "settings": {"num_envs": num_envs, "real_context": 8, "train_trajectories": 1000,
                     "model": {"n_layer": 2, "n_embd": 64}, "train": {"steps": 3000}},
        "controllers": {"mppi_exact": ctl(-143.1, serial), "mppi_learned": ctl(-143.1 + mean, serial),
                        "random": ctl(-1187.2, serial)},
        "paired_learned_minus_exact": {"mppi": {"mean": mean, "low": low, "high": high, "n": 100}},
    }  # fmt: skip


def test_closed_loop_tables_word_the_paired_difference_and_the_serial_check():
    bench = load_module("benchmarks", "closed_loop")
    blocks = consistent(bench, closed_loop_result((1.28, -0.13, 3.92)))
    text = text_of(blocks)
    assert "the default 2x64 transformer, trained in this run on 1000 random-action" in text
    assert "50 real envs in lockstep" in text and "first 4 seeds" in text
    assert "took 34 s batched (2035 s with the serial checks)" in text
    assert "the interval includes 0: not distinguishable" in text
    assert blocks[0]["columns"][-3:] == [
        "episodes/s, 1 env", "50 envs ÷ 1 env, episodes/s", "max |Δ return|, batched vs serial"]  # fmt: skip
    assert blocks[0]["rows"][0][-2] == "10.5x"
    above = text_of(consistent(bench, closed_loop_result((3.0, 1.0, 5.0))))
    assert "the interval excludes 0: learned above exact" in above
    one = consistent(bench, closed_loop_result((1.28, -0.13, 3.92), num_envs=1))
    assert one[0]["columns"][-2:] == ["ms/step", "episodes/s"] and "One env at a time" in text_of(
        one
    )
    assert seeds_rows(blocks) == [["0-99", "reported: the closed-loop benchmark"]]


# -- plan_with_value's per-seed record -------------------------------------------------------


def test_a_value_guided_seed_words_its_cost_by_part():
    from tdm_mbrl.controllers.agent_tables import COST_LABELS, seed_cost_tables

    run = {
        "env": "HalfCheetah-v4", "seed": 1000, "real_steps": 7000, "eval_seeds": "0-9",
        "curve": [{}, {}], "resumed_at": [],
        "cost_s": {"random": 0.4, "planner": 58.0, "refit": 64.5, "branches": 16.8,
                   "sac": 181.6, "eval_planner": 236.0, "eval_actor": 3.2, "checkpoint": 0.2},
        "checkpoints": [{"steps": 7000, "bytes": 36 * 2**20, "seconds": 0.1}],
        "provenance": {"config": {"init_random_steps": 5000}, "threads": 1},
    }  # fmt: skip
    (b,) = seed_cost_tables(json.loads(json.dumps(run)))
    assert [r[0] for r in b["rows"]] == list(COST_LABELS.values())
    rows = {r[0]: r[1:] for r in b["rows"]}
    assert rows["planner steps (training episodes)"] == ["58.0", "10.3 %", "29.0 per 1000 steps"]
    assert rows["evaluation: planner"][2] == "118.0 per evaluation"
    assert sum(float(r[2].rstrip(" %")) for r in b["rows"]) == pytest.approx(100, abs=0.1)
    assert "(a tuning seed): 7000 real steps of which 5000 random" in b["text"][0]
    assert b["notes"] == [
        "- The loop's checkpoint at 7000 real steps: 36.0 MiB, written in 0.10 s."
    ]
