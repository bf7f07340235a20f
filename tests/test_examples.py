"""Smoke tests of the main example and the CLI, in-process at tiny budgets."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from tdm_mbrl.__main__ import main as cli
from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import WorldModelConfig

ROOT = Path(__file__).resolve().parents[1]


def test_the_main_job_builds_the_configs_it_always_built(load_script):
    """The world model, training and planner configs enter the train-or-load cache key and the
    committed returns: the defaults and ``--preset quick`` (once ``--quick``) must build these,
    the values of the hand-written parser they replaced. The one change: ``train.device`` is
    None (train on the model's device, which is ``--device``) where it was ``"cpu"``; the
    cache key leaves the device out."""
    example = load_script("examples", "mppi_pendulum")
    args = parse_args(example.Args, [], presets=example.PRESETS)
    assert args.model == WorldModelConfig(
        obs_dim=3, action_dim=1, context_length=32, n_layer=2, n_head=4, n_embd=64,
        mlp_ratio=4, dropout=0.0, bias=True, layout="step", pos="rope",
    )  # fmt: skip
    assert args.train == TrainConfig(
        steps=3000, warmup_steps=100, val_every=300, batch_size=64, lr=1e-3, seed=0, device=None
    )
    assert args.planner == MPPISettings(
        horizon=20, num_samples=200, temperature=0.2, noise_sigma=2.0, iterations=1,
        momentum=0.0, seed=0,
    )  # fmt: skip
    own = ("seeds", "num_trajectories", "real_context", "casadi_horizon", "max_steps", "num_envs")
    assert [getattr(args, k) for k in own] == ["0-49", 1000, 8, 60, None, 50]
    assert (args.seed, args.device, args.threads, args.quick) == (0, "cpu", 2, False)

    quick = parse_args(example.Args, ["--preset", "quick"], presets=example.PRESETS)
    assert quick.model == WorldModelConfig(
        obs_dim=3, action_dim=1, context_length=20, n_layer=2, n_head=4, n_embd=64
    )
    assert quick.train == TrainConfig(steps=30, warmup_steps=3, val_every=3, batch_size=64)
    assert quick.planner == MPPISettings(
        horizon=10, num_samples=32, temperature=0.2, noise_sigma=2.0, iterations=1, seed=0
    )
    assert [getattr(quick, k) for k in own] == ["0-1", 40, 4, 20, 25, 50]
    assert quick.quick and quick.gif


def test_mppi_pendulum_quick(tmp_path, capsys, load_script):
    example = load_script("examples", "mppi_pendulum")
    out = tmp_path / "out"
    argv = ["--preset", "quick", "--out-dir", str(out)]
    args = parse_args(example.Args, argv, presets=example.PRESETS)
    report = example.main(args)
    assert set(report["controllers"]) == {"mppi_learned", "mppi_exact", "casadi", "random"}
    for summary in report["controllers"].values():
        assert {"mean", "median", "std", "min", "ms_per_step", "returns", "failures"} <= set(
            summary
        )
        assert len(summary["returns"]) == len(report["seeds"])
    assert json.loads((out / "results.json").read_text())["seeds"] == report["seeds"]
    for name in ("episode.png", "returns_per_seed.png", "swing_up_learned.gif"):
        assert (out / "figures" / name).stat().st_size > 0
    printed = capsys.readouterr().out
    assert "mppi_learned" in printed and "ms/step" in printed
    # A second run reuses the cached dataset and checkpoint: the same returns.
    again = example.main(dataclasses.replace(args, gif=False))
    assert "world model: reused" in capsys.readouterr().out
    assert (
        again["controllers"]["mppi_learned"]["returns"]
        == report["controllers"]["mppi_learned"]["returns"]
    )


def test_cli_collect_train_evaluate(tmp_path, capsys):
    for sub in ("collect", "train", "evaluate"):
        with pytest.raises(SystemExit) as exit_info:
            cli([sub, "--help"])
        assert exit_info.value.code == 0 and "usage" in capsys.readouterr().out
    data, ckpt = tmp_path / "data", tmp_path / "ckpt"
    assert cli(["collect", "--num-trajectories", "20", "--horizon", "40", "--out", str(data)]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["episodes"] == 20
    train = ["train", "--data", str(data), "--out", str(ckpt), "--train.steps", "5"]
    train += ["--model.context-length", "8", "--model.n-layer", "1", "--model.n-embd", "32"]
    assert cli(train) == 0
    result = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert not result["reused"] and (ckpt / "last.pt").exists()
    assert cli(train) == 0  # the same run again comes from the cache
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["reused"]
    assert cli(["evaluate", "--checkpoint", result["checkpoint"], "--data", str(data)]) == 0
    models = json.loads(capsys.readouterr().out.splitlines()[-1])["models"]
    assert set(models) == {"transformer", "constant", "zero_delta"}


@pytest.mark.parametrize(
    "args, message",
    [
        (["collect", "--env", "CartPole-v9", "--out", "x"], "unknown env id 'CartPole-v9'"),
        (["train", "--data", "missing", "--out", "o"], "no episode store at missing"),
        (["evaluate", "--checkpoint", "none.pt", "--data", "missing"], "no checkpoint at none.pt"),
        (["collect", "--num-trajectories", "0", "--out", "x"], "num_trajectories must be"),
    ],
)
def test_cli_user_errors_are_one_line_and_exit_2(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    assert cli(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
