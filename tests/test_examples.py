from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=600, check=False
    )


def test_mppi_pendulum_quick(tmp_path):
    out = tmp_path / "out"
    proc = run(
        [str(ROOT / "examples" / "mppi_pendulum.py"), "--quick", "--out-dir", str(out)], tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "results.json").read_text())
    assert set(report["controllers"]) == {"mppi_learned", "mppi_exact", "casadi", "random"}
    for summary in report["controllers"].values():
        assert {"mean", "median", "std", "min", "ms_per_step", "returns", "failures"} <= set(
            summary
        )
        assert len(summary["returns"]) == len(report["seeds"])
    for name in ("episode.png", "returns_per_seed.png", "swing_up_learned.gif"):
        assert (out / "figures" / name).stat().st_size > 0
    assert "mppi_learned" in proc.stdout and "ms/step" in proc.stdout
    # A second run reuses the cached dataset and checkpoint.
    again = run(
        [str(ROOT / "examples" / "mppi_pendulum.py"), "--quick", "--no-gif", "--out-dir", str(out)],
        tmp_path,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert "world model: reused" in again.stdout


def test_cli_collect_train_evaluate(tmp_path):
    for sub in ("collect", "train", "evaluate"):
        proc = run(["-m", "tdm_mbrl", sub, "--help"], tmp_path)
        assert proc.returncode == 0 and "usage" in proc.stdout
    data, ckpt = tmp_path / "data", tmp_path / "ckpt"
    proc = run(
        [
            "-m",
            "tdm_mbrl",
            "collect",
            "--num-trajectories",
            "20",
            "--horizon",
            "40",
            "--out",
            str(data),
        ],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = run(
        [
            "-m",
            "tdm_mbrl",
            "train",
            "--data",
            str(data),
            "--out",
            str(ckpt),
            "--steps",
            "5",
            "--context-length",
            "8",
            "--n-layer",
            "1",
            "--n-embd",
            "32",
        ],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.splitlines()[-1])["checkpoint"].endswith("best.pt")
    proc = run(
        ["-m", "tdm_mbrl", "evaluate", "--checkpoint", str(ckpt / "best.pt"), "--data", str(data)],
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    models = json.loads(proc.stdout.splitlines()[-1])["models"]
    assert set(models) == {"transformer", "constant", "zero_delta"}
    proc = run(
        ["-m", "tdm_mbrl", "collect", "--env", "CartPole-v9", "--out", str(tmp_path / "x")],
        tmp_path,
    )
    assert proc.returncode != 0 and "Pendulum-v1" in proc.stderr


def test_reproduce_paper_tiny(tmp_path):
    out = tmp_path / "out"
    script = str(ROOT / "examples" / "reproduce_paper.py")
    proc = run([script, "--tiny", "--no-progress", "--out-dir", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "results.json").read_text())
    assert set(report["systems"]) == {"Pendulum-v1", "Acrobot-v1", "HalfCheetah-v5"}
    for env_id, system in report["systems"].items():
        assert set(system["models"]) >= {"transformer", "mlp_ensemble", "constant", "zero_delta"}
        for metrics in system["models"].values():
            assert {"paper_median", "mse_1", "mse_10", "mse_30", "valid_horizon"} <= set(metrics)
        for name in ("learned", "random"):
            summary = system["closed_loop"][name]
            assert {"mean", "returns", "ms_per_step", "success_rate"} <= set(summary)
            assert len(summary["returns"]) == 1
        figures = out / env_id / "figures"
        for name in ("trajectory.png", "training.png", "per_traj_mse_hist.png", "difference.png"):
            assert (figures / name).stat().st_size > 0
    assert "transformer_smooth_l1" in report["systems"]["Pendulum-v1"]["models"]
    assert (out / "Pendulum-v1" / "figures" / "mse_vs_smooth_l1.png").exists()
    assert len(report["systems"]["HalfCheetah-v5"]["closed_loop"]["refit_rounds"]) == 1
    assert f"results: {out / 'results.json'}" in proc.stdout
    # A second run on one system reuses the checkpoints and keeps the other systems' entries.
    again = run(
        [
            script,
            "--tiny",
            "--no-progress",
            "--no-plots",
            "--envs",
            "Acrobot-v1",
            "--out-dir",
            str(out),
        ],
        tmp_path,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    report2 = json.loads((out / "results.json").read_text())
    assert set(report2["systems"]) == set(report["systems"])
    assert "transformer: reused" in again.stdout and "mlp_ensemble: reused" in again.stdout
    acrobot = report2["systems"]["Acrobot-v1"]
    assert acrobot["seconds"]["train_transformer"] == 0.0  # loaded, not retrained
    assert acrobot["models"]["transformer"] == report["systems"]["Acrobot-v1"]["models"][
        "transformer"
    ] | {"train_seconds": 0.0}


def test_reproduce_paper_rejects_an_unknown_env(tmp_path):
    script = str(ROOT / "examples" / "reproduce_paper.py")
    proc = run([script, "--tiny", "--envs", "CartPole-v1", "--out-dir", str(tmp_path)], tmp_path)
    assert proc.returncode != 0 and "unknown ['CartPole-v1']" in proc.stderr
