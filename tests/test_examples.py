"""Smoke tests of the main example and the CLI, in-process at tiny budgets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tdm_mbrl.__main__ import main as cli

ROOT = Path(__file__).resolve().parents[1]


def test_mppi_pendulum_quick(tmp_path, capsys, load_script):
    example = load_script("examples", "mppi_pendulum")
    out = tmp_path / "out"
    report = example.main(example.Args(quick=True, out_dir=str(out)))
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
    again = example.main(example.Args(quick=True, gif=False, out_dir=str(out)))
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
    train = ["train", "--data", str(data), "--out", str(ckpt), "--steps", "5"]
    train += ["--context-length", "8", "--n-layer", "1", "--n-embd", "32"]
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
