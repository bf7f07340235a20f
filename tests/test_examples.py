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
