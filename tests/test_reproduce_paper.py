"""Smoke tests of examples/reproduce_paper.py at its tiny preset, and its configurations."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tdm_mbrl.args import parse_args
from tdm_mbrl.cache import train_key
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.records import json_safe
from tdm_mbrl.runs import loops_across_seeds
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import WorldModelConfig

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
    cl = system["closed_loop"]
    assert [r["train_seed"] for r in cl["per_seed"]] == cl["train_seeds"] != []
    for summary in [r["learned"] for r in cl["per_seed"]] + [cl["random"]]:
        assert CLOSED_LOOP_KEYS <= set(summary)
        assert len(summary["returns"]) == seeds
        assert 0.0 <= summary["success_rate"] <= 1.0
    assert isinstance(cl["success"], str)


# Per system, the values of the hand-written parser the nested configs replaced (the one
# change: train.device None, the model's device, where it was "cpu"; not in the cache key):
# the transformer, its training (batch: 1024 transitions / context), the ensembles' training,
# the refit rounds' fine-tuning and the planner.
SYSTEMS = {
    "Pendulum-v1": (
        WorldModelConfig(obs_dim=3, action_dim=1, context_length=32, n_layer=3, n_head=4,
                         n_embd=128, dropout=0.0),
        TrainConfig(steps=4000, batch_size=32, val_every=250, lr=1e-3, weight_decay=1e-4),
        MPPISettings(horizon=20, num_samples=200, temperature=0.2, noise_sigma=2.0, seed=0),
    ),
    "Acrobot-v1": (
        WorldModelConfig(obs_dim=6, action_dim=3, context_length=32, n_layer=3, n_head=4,
                         n_embd=128, dropout=0.0),
        TrainConfig(steps=4000, batch_size=32, val_every=250, lr=1e-3, weight_decay=1e-4),
        CEMSettings(horizon=25, num_samples=100, iterations=2, num_elites=10, momentum=0.1,
                    seed=0),
    ),
    "HalfCheetah-v5": (
        WorldModelConfig(obs_dim=18, action_dim=6, context_length=16, n_layer=3, n_head=4,
                         n_embd=128, dropout=0.0),
        TrainConfig(steps=4000, batch_size=64, val_every=250, lr=1e-3, weight_decay=1e-4),
        MPPISettings(horizon=10, num_samples=200, temperature=0.3, noise_sigma=0.3, seed=0),
    ),
}  # fmt: skip


@pytest.mark.parametrize("preset", [None, "tiny", "paper-scale"])
@pytest.mark.parametrize("env_id", SYSTEMS)
def test_each_system_builds_the_configs_it_always_built(env_id, preset):
    args = parse_args(rp.Args, [] if preset is None else ["--preset", preset], presets=rp.PRESETS)
    model, train, planner = SYSTEMS[env_id]
    refit_steps, rounds = 1000, {"HalfCheetah-v5": 6}.get(env_id, 0)
    if preset == "tiny":  # once --tiny
        train = TrainConfig(steps=10, batch_size=train.batch_size, val_every=10)
        more = {"num_elites": 4} if isinstance(planner, CEMSettings) else {}
        planner = type(planner)(**{
            **vars(planner), "horizon": min(planner.horizon, 5), "num_samples": 16,
            "iterations": 1, **more})  # fmt: skip
        refit_steps, rounds = 5, min(rounds, 1)
    if preset == "paper-scale":  # once --paper-scale
        train = TrainConfig(steps=50_000, batch_size=train.batch_size, val_every=250)
    c = rp.configs(args, env_id, train_seed=2)
    assert c["model"] == model and c["planner"] == planner
    assert c["train"] == TrainConfig(**{**vars(train), "seed": 2})
    # PETS: mbrl-lib's cartpole training at the lr tuned on each system's held-out data
    # (benchmarks/pets_tuning.py: Pendulum 2.5e-4, Acrobot 2.25e-3); on HalfCheetah, mbrl-lib's
    # own halfcheetah setting (lr 2.8e-4, weight decay 1e-4, batch 32), with 30k steps for its
    # batch of 32 (about 5 passes over its training data).
    lr = {"Pendulum-v1": 2.5e-4, "Acrobot-v1": 2.25e-3, "HalfCheetah-v5": 2.8e-4}[env_id]
    setting = {"lr": lr, "steps": 10_000, "val_every": 250}
    if env_id == "HalfCheetah-v5":
        setting = {"steps": 30_000, "val_every": 500}
    pets = TrainConfig.mbrl_lib_pets("halfcheetah" if env_id == "HalfCheetah-v5" else "cartpole",
                                     patience=4, progress=False, seed=2, **setting)  # fmt: skip
    assert pets.lr == pets.floor_lr == lr
    if preset == "tiny":
        pets = dataclasses.replace(pets, steps=10, val_every=5, patience=1)
    assert c["pets"] == pets
    assert c["pets_ens"] == {"members": 2 if preset == "tiny" else 7, "hidden": 200, "layers": 4}
    assert c["fine"] == TrainConfig(**{
        **vars(train), "steps": refit_steps, "warmup_steps": min(50, refit_steps), "lr": 3e-4,
        "seed": 3})  # fmt: skip
    assert c["refit_seeds"] == [[10_000 + r] for r in range(rounds)]
    assert c["ens"] == {"members": 5, "hidden": 200, "layers": 4}
    s = args.system(env_id)
    expected = {"Pendulum-v1": (2000, "0-9", 8), "Acrobot-v1": (1000, "0-9", 1),
                "HalfCheetah-v5": (1000, "0-2", 1)}[env_id]  # fmt: skip
    if preset == "tiny":
        expected = (12, "0", expected[2])
    elif preset == "paper-scale":
        expected = (100_000, *expected[1:])
    assert (s.num_trajectories, s.seeds, s.real_context) == expected
    # The transformer ensemble: 5 members on Acrobot only; 2 everywhere in the smoke run.
    members = 2 if preset == "tiny" else {"Acrobot-v1": 5}.get(env_id, 0)
    assert s.transformer_ensemble == members


# Episodes of 60 steps: every open-loop metric still has its horizon (30 steps), at a
# third of the evaluation's cost.
TINY_PENDULUM = ["--preset", "tiny", "--envs", "Pendulum-v1", "--no-progress",
    "--pendulum.episode-steps", "60", "--pendulum.train.no-progress", "--num-starts", "32",
    "--train-seeds", "0-1", "--ensemble-seeds", "0", "--ensemble-members", "2",
    "--mlp-hidden", "32", "--mlp-layers", "1", "--pendulum.model.n-layer", "1",
    "--pendulum.model.n-head", "2", "--pendulum.model.n-embd", "32"]  # fmt: skip


@pytest.mark.slow  # the default suite's budget; tests/test_runs.py tests the reuse by key
def test_each_result_is_a_file_and_a_rerun_resumes_from_them(tmp_path, capsys):
    # Each (system, model, seed) result is its own file; a rerun reads them back instead of
    # training and scoring again, and its tables are the same.
    argv = [*TINY_PENDULUM, "--out-dir", str(tmp_path), "--no-plots", "--no-closed-loop"]
    system = rp.main(parse_args(rp.Args, argv, presets=rp.PRESETS))["systems"]["Pendulum-v1"]
    # Two training seeds: a mean with an interval, from the per-seed values it reports.
    tf = system["models"]["transformer"]
    assert tf["seeds"] == 2 and tf["mse_1"] == pytest.approx(sum(tf["mse_1_per_seed"]) / 2)
    assert tf["mse_1_ci95"] > 0 and system["models"]["pets_ensemble"]["seeds"] == 1
    runs = sorted(p.name for p in (tmp_path / "runs" / "Pendulum-v1").glob("*.json"))
    assert runs == ["pets_ensemble_seed0.json", "transformer_ensemble_seed0.json",
                    "transformer_seed0.json", "transformer_seed1.json",
                    "transformer_smooth_l1_seed0.json"]  # fmt: skip
    # A file keeps what the tables and figures read, not the rollouts themselves.
    kept = json.loads((tmp_path / "runs" / "Pendulum-v1" / "transformer_seed0.json").read_text())
    assert {"per_traj", "step_mse"} <= set(kept["result"]["paper"])
    assert not {"pred", "true", "mask"} & set(kept["result"]["paper"])
    # The tiny preset's transformer ensemble (2 members) on the ensemble seeds only.
    te = system["models"]["transformer_ensemble"]
    assert te["seeds"] == 1 and te["params"] == 2 * tf["params"]
    assert system["settings"]["transformer_ensemble"] == 2
    # An earlier closed loop in results.json (a run with --closed-loop): a rerun of the open
    # loop alone keeps it, named as the earlier run's.
    merged = json.loads((tmp_path / "results.json").read_text())
    loop = {"mean": -1.0, "success_rate": 0.0, "ms_per_step": 1.0, "returns": [-1.0]}
    earlier = {"settings": {"seeds": "0-9"}, "learned": loop, "random": loop, "on_policy": None}
    merged["systems"]["Pendulum-v1"]["closed_loop"] = earlier
    merged["systems"]["Pendulum-v1"]["provenance"]["code_version"] = "abc123"
    merged["systems"]["Pendulum-v1"]["figures"] = ["f/closed_loop_returns.png", "f/trajectory.png"]
    (tmp_path / "results.json").write_text(json.dumps(merged))
    capsys.readouterr()
    rerun = rp.main(parse_args(rp.Args, argv, presets=rp.PRESETS))
    log = capsys.readouterr().out
    assert "transformer (training seed 1): from" in log and "trained" not in log
    assert rerun["systems"]["Pendulum-v1"]["models"] == json.loads(json.dumps(system["models"]))
    kept = rerun["systems"]["Pendulum-v1"]
    assert kept["closed_loop"] == earlier | {"carried_over_from": "abc123"}
    assert kept["figures"] == ["f/closed_loop_returns.png"]  # --no-plots: the loop's figure only
    # The page of seeds names the carried loop's reset seeds.
    record = json.loads((tmp_path / "results.json").read_text())
    seeds = next(t for t in record["tables"] if "seeds" in t.get("topics", []))
    row = ["Pendulum-v1: reset seeds 0-9", "reported: `reproduce_paper.py` closed loops"]
    assert row in seeds["rows"]
    # A changed setting (here the training steps) is run again, not read back.
    # (Without the transformer ensemble and the smooth-L1 run: they resume by the same files.)
    only = ["--pendulum.transformer-ensemble", "0", "--pendulum.no-loss-comparison"]
    changed = parse_args(
        rp.Args, [*argv, *only, "--pendulum.train.steps", "11"], presets=rp.PRESETS
    )
    rp.main(dataclasses.replace(changed, train_seeds="1", ensemble_seeds="1"))
    assert "transformer (training seed 1): trained" in capsys.readouterr().out


@pytest.mark.slow
def test_tiny_pendulum_in_process(tmp_path, capsys):
    # The tiny preset with smaller models: the whole pipeline, figures and closed loop included.
    argv = ["--preset", "tiny", "--envs", "Pendulum-v1", "--out-dir", str(tmp_path),
            "--no-progress", "--pendulum.train.no-progress", "--num-starts", "32",
            "--train-seeds", "0-1", "--ensemble-seeds", "0", "--ensemble-members", "2",
            "--mlp-hidden", "32", "--mlp-layers", "1", "--pendulum.model.n-layer", "1",
            "--pendulum.model.n-head", "2", "--pendulum.model.n-embd", "32",
            "--pendulum.seeds", "0-1"]  # fmt: skip
    args = parse_args(rp.Args, argv, presets=rp.PRESETS)
    report = rp.main(args)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    system = on_disk["systems"]["Pendulum-v1"]
    check_system(system, seeds=2)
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
    assert settings["world_model"]["layout"] == "step"
    assert settings["train"]["lr"] == args.pendulum.train.lr
    assert settings["world_model"]["n_embd"] == 32 and settings["ensembles"]["batch_size"] == 1024
    assert settings["precision"] == "fp32" and on_disk["provenance"]["code_version"]
    # The merged file is a record: its own command, its tables and the files it merges.
    assert on_disk["provenance"]["command"] and on_disk["tables"][0]["rows"]
    assert {row[1] for row in on_disk["tables"][0]["rows"]} == set(system["models"])
    assert all(row[-1] != "unknown" for row in on_disk["tables"][0]["rows"])  # each row's code
    assert all((tmp_path / part).is_file() for part in on_disk["parts"])
    # Each training seed's transformer plans; Pendulum has exact dynamics to pair them with.
    cl = system["closed_loop"]
    assert cl["train_seeds"] == [0, 1] and cl["per_seed"][0]["refit_rounds"] == []
    assert cl["exact"]["returns"] and len(cl["exact"]["returns"]) == 2
    paired = cl["paired_learned_minus_exact"]
    for seed, loop in zip(("0", "1"), cl["per_seed"], strict=True):
        diffs = [
            a - b for a, b in zip(loop["learned"]["returns"], cl["exact"]["returns"], strict=True)
        ]
        assert paired["per_seed"][seed]["mean"] == pytest.approx(sum(diffs) / 2)
    assert cl["across_seeds"]["mean"]["values"] == [r["learned"]["mean"] for r in cl["per_seed"]]
    # Every model of that seed is also scored on the planner's own closed-loop episodes.
    on_policy = cl["per_seed"][0]["on_policy"]
    for data in ("planner_episodes", "random_test"):
        assert set(on_policy[data]) == {"transformer", "pets_ensemble", "transformer_ensemble",
                                        "constant", "zero_delta"}  # fmt: skip
        assert on_policy[data]["transformer"]["mse_1"] > 0
    assert set(cl["per_seed"][1]["on_policy"]["random_test"]) == {"transformer", "constant",
                                                                   "zero_delta"}  # fmt: skip
    assert cl["per_seed"][0]["learned"]["episode_steps"] == [15, 15]
    runs = tmp_path / "runs" / "Pendulum-v1"
    assert {p.name for p in runs.glob("closed_loop_*.json")} == {
        "closed_loop_seed0.json", "closed_loop_seed1.json", "closed_loop_reference.json"
    }  # fmt: skip
    # The loop files keep each episode's progress trace (x_0..x_T), which redraws the episodes
    # figure on a resumed run; results.json keeps the summaries without them.
    loop = json.loads((runs / "closed_loop_seed0.json").read_text())["result"]["learned"]
    assert [len(t) for t in loop["progress"]] == [16, 16] and "progress" not in cl["exact"]
    assert "progress" not in cl["per_seed"][0]["learned"]
    ref = json.loads((runs / "closed_loop_reference.json").read_text())["result"]
    assert len(ref["exact"]["progress"]) == len(ref["random"]["progress"]) == 2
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
    assert f"| transformer | {on['mse_1']:.3g} / {off['mse_1']:.3g} |" in out  # the record's blocks


def test_ensemble_seeds_outside_the_training_seeds_are_a_clear_error(tmp_path):
    args = dataclasses.replace(rp.tiny(), envs="Pendulum-v1", out_dir=str(tmp_path),
                               train_seeds="0-1", ensemble_seeds="2", progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="--ensemble-seeds '2' must be a subset"):
        rp.main(args)
    # The transformer ensemble's seeds are a subset of the ensemble seeds (by default all).
    args = dataclasses.replace(args, ensemble_seeds="1", transformer_ensemble_seeds="0-1")
    with pytest.raises(ValueError, match=r"--transformer-ensemble-seeds '0-1' must be a subset of "
                                         r"the ensemble seeds \[1\]"):  # fmt: skip
        rp.main(args)
    assert not any(tmp_path.iterdir())  # refused before anything ran


def test_unknown_env_is_a_clear_error(tmp_path):
    args = dataclasses.replace(rp.tiny(), envs="Pendulum-v1,CartPole-v1", out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="'CartPole-v1'"):
        rp.main(args)
    assert not (tmp_path / "results.json").exists()


def run(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    # One thread: two torch processes on two cores with two threads each ran ~5x slower.
    cmd = [sys.executable, str(SCRIPT), "--preset", "tiny", "--no-progress", "--threads", "1",
           *argv]  # fmt: skip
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
    assert (
        len(report["systems"]["HalfCheetah-v5"]["closed_loop"]["per_seed"][0]["refit_rounds"]) == 1
    )
    assert (out / "HalfCheetah-v5" / "figures" / "refit_rounds.png").exists()

    # Rerun one system: its checkpoints are reused and the other systems' entries are kept.
    again = run("--no-plots", "--envs", "Acrobot-v1", "--out-dir", str(out), cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    report2 = json.loads((out / "results.json").read_text())
    assert set(report2["systems"]) == set(report["systems"])
    for env_id in ("Pendulum-v1", "HalfCheetah-v5"):
        assert report2["systems"][env_id] == report["systems"][env_id]
    # Every result and closed loop is on file: nothing trains, plans or scores again.
    acrobot, before = report2["systems"]["Acrobot-v1"], report["systems"]["Acrobot-v1"]
    for name in ("transformer", "pets_ensemble", "closed loop"):
        assert f"{name} (training seed 0): from" in again.stdout
    assert "closed loop references: from" in again.stdout
    assert acrobot["models"] == before["models"]
    assert acrobot["closed_loop"]["per_seed"] == before["closed_loop"]["per_seed"]


def test_closed_loop_summary_pairs_every_seed_with_exact():
    loops = [
        {"train_seed": k, "learned": {"mean": sum(r) / 3, "success_rate": 1.0,
                                      "ms_per_env_step": 1.0, "returns": r}}
        for k, r in ((0, [-130.0, -120.0, -150.0]), (1, [-140.0, -126.0, -154.0]))
    ]  # fmt: skip
    exact = {"mean": -135.0, "returns": [-131.0, -124.0, -150.0]}
    out = loops_across_seeds(loops, {"exact": exact, "random": {"returns": []}})
    paired = out["paired_learned_minus_exact"]
    assert paired["per_seed"]["0"]["mean"] == pytest.approx(5 / 3)  # (1 + 4 + 0) / 3
    assert paired["per_seed"]["1"]["mean"] == pytest.approx(-5.0)  # (-9 - 2 - 4) / 3
    assert paired["seed_mean"]["mean"] == pytest.approx(-5 / 3)  # the seeds' mean, paired
    assert paired["exact_over_learned"] == pytest.approx(-135.0 / (-410 / 3))
    mean = out["across_seeds"]["mean"]
    assert mean["values"] == [loops[0]["learned"]["mean"], loops[1]["learned"]["mean"]]
    assert mean["ci95"] > 0 and out["train_seeds"] == [0, 1]
    # Without exact dynamics (Acrobot) there is nothing to pair with.
    no_exact = loops_across_seeds(loops, {"exact": None, "random": {"returns": []}})
    assert "paired_learned_minus_exact" not in no_exact and no_exact["exact"] is None


def test_a_transformer_ensemble_with_a_kstep_loss_is_refused_before_training(tmp_path):
    args = parse_args(rp.Args, ["--preset", "tiny", "--envs", "Acrobot-v1", "--out-dir",
                                str(tmp_path), "--acrobot.train.kstep", "2"], presets=rp.PRESETS)  # fmt: skip
    with pytest.raises(ValueError, match="--acrobot.transformer-ensemble 2 trains on one-step"):
        rp.main(args)
    assert not any(tmp_path.iterdir())  # nothing collected, nothing trained


@pytest.mark.parametrize("env_id", list(rp.ENV_IDS))
def test_a_result_key_is_the_data_the_full_model_config_and_its_training(env_id):
    args = rp.Args()
    run = rp.build_runs(args, env_id, 0, 0, Path("runs"))[0]
    model, train, key, dkey = run.model, run.train, run.key, rp.system_key(args, env_id)
    assert run.name == "transformer" and train == rp.configs(args, env_id, 0)["train"]
    assert key == rp.run_key(dkey, model, train)
    assert key["model"] == dataclasses.asdict(model.config)
    assert key["train"] == json_safe(train_key(train))
    assert rp.run_key(dkey, model, dataclasses.replace(train, patience=3)) != key
    other = type(model)(dataclasses.replace(model.config, termination=True))
    assert rp.run_key(dkey, other, train) != key
