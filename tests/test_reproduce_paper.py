"""Smoke tests of examples/reproduce_paper.py at its --tiny budget."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "reproduce_paper.py"


def load_script():
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while it loads
    spec.loader.exec_module(module)
    return module


rp = load_script()

MODEL_KEYS = {"paper_median", "mse_1", "mse_10", "mse_30", "valid_horizon", "params"}
CLOSED_LOOP_KEYS = {"mean", "returns", "ms_per_step", "success_rate", "episode_steps"}


def check_system(system: dict, seeds: int = 1) -> None:
    assert set(system["models"]) >= {"transformer", "pets_ensemble", "constant", "zero_delta"}
    for metrics in system["models"].values():
        assert MODEL_KEYS <= set(metrics)
        assert {f"{k}_ci95" for k in MODEL_KEYS - {"params"}} <= set(metrics)
    for name in ("learned", "random"):
        summary = system["closed_loop"][name]
        assert CLOSED_LOOP_KEYS <= set(summary)
        assert len(summary["returns"]) == seeds
        assert 0.0 <= summary["success_rate"] <= 1.0
    assert isinstance(system["closed_loop"]["success"], str)


def test_tiny_pendulum_in_process(tmp_path, capsys):
    # --tiny with smaller models, so the whole pipeline runs in seconds on 2 cores.
    small = dict(n_layer=1, n_head=2, n_embd=32, ensemble_members=2, mlp_hidden=32, mlp_layers=1)
    args = rp.Args(
        tiny=True, envs="Pendulum-v1", out_dir=str(tmp_path), progress=False, num_starts=32,
        train_seeds="0-1", ensemble_seeds="0", **small,
    )  # fmt: skip
    report = rp.main(args)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    system = on_disk["systems"]["Pendulum-v1"]
    check_system(system)
    # Two training seeds: a mean with an interval, from the per-seed values it reports.
    tf = system["models"]["transformer"]
    assert tf["seeds"] == 2 and len(tf["mse_1_per_seed"]) == 2
    assert tf["mse_1"] == pytest.approx(sum(tf["mse_1_per_seed"]) / 2)
    assert tf["mse_1_ci95"] > 0 and system["train_seeds"] == [0, 1]
    assert [r["train_seed"] for r in system["per_seed"]] == [0, 1]
    paths = {r["checkpoints"]["transformer"]["path"] for r in system["per_seed"]}
    assert len(paths) == 2  # two models, not one reused
    # Fig. 5's smooth L1 run is on the first seed only: no interval.
    assert system["models"]["transformer_smooth_l1"]["seeds"] == 1
    assert system["models"]["transformer_smooth_l1"]["mse_1_ci95"] is None
    # --ensemble-seeds 0: the ensemble trains on the first training seed only.
    assert system["ensemble_seeds"] == [0] and system["models"]["pets_ensemble"]["seeds"] == 1
    assert "pets_ensemble" not in system["per_seed"][1]["models"]
    assert system["seconds"]["train_transformer_s0"] > 0
    settings = system["settings"]
    assert settings["world_model"]["layout"] == "step" and settings["train"]["lr"] == args.lr
    assert settings["precision"] == "fp32" and on_disk["code_version"]
    assert system["closed_loop"]["refit_rounds"] == []
    # Every model is also scored on the planner's own closed-loop episodes.
    on_policy = system["closed_loop"]["on_policy"]
    for data in ("planner_episodes", "random_test"):
        assert set(on_policy[data]) == {"transformer", "pets_ensemble", "constant", "zero_delta"}
        assert on_policy[data]["transformer"]["mse_1"] > 0
    assert system["closed_loop"]["learned"]["episode_steps"] == [15]
    figures = tmp_path / "Pendulum-v1" / "figures"
    for name in (
        "trajectory.png",
        "training.png",
        "per_traj_mse_hist.png",
        "difference.png",
        "accumulated_loss.png",
        "mse_vs_smooth_l1.png",
        "closed_loop_returns.png",
        "closed_loop_episodes.png",
    ):
        assert (figures / name).stat().st_size > 0, name
    assert set(system["figures"]) >= {str(figures / "trajectory.png")}
    out = capsys.readouterr().out
    assert "| Pendulum-v1 | transformer |" in out and f"results: {tmp_path / 'results.json'}" in out
    # The on-policy table puts both errors in one cell: planner episodes / random test set.
    on, off = on_policy["planner_episodes"]["transformer"], on_policy["random_test"]["transformer"]
    assert f"| Pendulum-v1 | transformer | {on['mse_1']:.3g} / {off['mse_1']:.3g} |" in out


def test_ensemble_seeds_outside_the_training_seeds_are_a_clear_error(tmp_path):
    args = rp.Args(tiny=True, envs="Pendulum-v1", out_dir=str(tmp_path), train_seeds="0-1",
                   ensemble_seeds="2", progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="--ensemble-seeds '2' must be a subset"):
        rp.main(args)


def test_unknown_env_is_a_clear_error(tmp_path):
    args = rp.Args(tiny=True, envs="Pendulum-v1,CartPole-v1", out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="'CartPole-v1'"):
        rp.main(args)
    assert not (tmp_path / "results.json").exists()


def run(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(SCRIPT), "--tiny", "--no-progress", *argv]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900, check=False)


@pytest.mark.slow
def test_tiny_all_systems_then_rerun_one(tmp_path):
    out = tmp_path / "out"
    proc = run("--out-dir", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "results.json").read_text())
    assert set(report["systems"]) == {"Pendulum-v1", "Acrobot-v1", "HalfCheetah-v5"}
    for env_id, system in report["systems"].items():
        check_system(system)
        assert not any(c["reused"] for c in system["per_seed"][0]["checkpoints"].values())
        assert (out / env_id / "figures" / "trajectory.png").stat().st_size > 0
    assert len(report["systems"]["HalfCheetah-v5"]["closed_loop"]["refit_rounds"]) == 1
    assert (out / "HalfCheetah-v5" / "figures" / "refit_rounds.png").exists()

    # Rerun one system: its checkpoints are reused and the other systems' entries are kept.
    again = run("--no-plots", "--envs", "Acrobot-v1", "--out-dir", str(out), cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    report2 = json.loads((out / "results.json").read_text())
    assert set(report2["systems"]) == set(report["systems"])
    for env_id in ("Pendulum-v1", "HalfCheetah-v5"):
        assert report2["systems"][env_id] == report["systems"][env_id]
    acrobot, before = report2["systems"]["Acrobot-v1"], report["systems"]["Acrobot-v1"]
    assert all(c["reused"] for r in acrobot["per_seed"] for c in r["checkpoints"].values())
    assert "transformer (training seed 0): reused" in again.stdout
    assert "pets_ensemble (training seed 2): reused" in again.stdout
    assert acrobot["seconds"]["train_transformer_s0"] == 0.0
    assert acrobot["models"] == before["models"]
