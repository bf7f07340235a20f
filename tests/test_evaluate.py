from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.baselines import ConstantModel, ZeroDeltaModel
from tdm_mbrl.envs import get_task
from tdm_mbrl.envs.pendulum import PendulumDynamics
from tdm_mbrl.evaluate import (
    data_obs_var,
    evaluate_models,
    horizon_errors,
    median_trajectory,
    paper_protocol,
    sample_starts,
    valid_horizon,
)
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


def pendulum_dataset(n: int = 6, t: int = 120, seed: int = 0) -> TensorDict:
    """Trajectories of the exact Pendulum-v1 dynamics under random torques."""
    g = torch.Generator().manual_seed(seed)
    th = torch.rand(n, generator=g) * 2 * math.pi - math.pi
    thdot = torch.rand(n, generator=g) * 2 - 1
    x0 = torch.stack([th.cos(), th.sin(), thdot], dim=-1)[:, None]  # (N, 1, 3)
    actions = torch.rand(n, t, 1, generator=g) * 4 - 2
    nxt = PendulumDynamics().imagine(x0, torch.zeros(n, 0, 1), actions)  # (N, T, 3)
    obs = torch.cat([x0, nxt[:, :-1]], dim=1)
    return TensorDict(
        {"observation": obs, "action": actions, ("next", "observation"): nxt}, batch_size=[n, t]
    )


def linear_dataset(t: int = 12) -> TensorDict:
    """1-D drift x_{i,t} = c_i + v_i * t with known velocities, so errors have closed forms."""
    c = torch.tensor([0.0, 3.0])
    v = torch.tensor([1.0, -2.0])
    steps = torch.arange(t + 1, dtype=torch.float32)
    x = (c[:, None] + v[:, None] * steps)[..., None]  # (2, T+1, 1)
    return TensorDict(
        {
            "observation": x[:, :-1],
            "action": torch.zeros(2, t, 1),
            ("next", "observation"): x[:, 1:],
        },
        batch_size=[2, t],
    )


def test_exact_model_has_zero_error():
    td = pendulum_dataset()
    paper = paper_protocol(PendulumDynamics(), td)
    assert paper["per_traj"].shape == (6,)
    assert paper["median"] < 1e-10 and paper["p90"] < 1e-10
    assert paper["frac_below_5"] == 1.0
    assert paper["pred"].shape == (6, 120, 3)
    hor = horizon_errors(PendulumDynamics(), td, num_starts=40, valid_horizon_steps=50)
    assert max(hor["mse_by_horizon"]) < 1e-10
    assert hor["valid_horizon"] == hor["rollout_length"] + 1 == 51
    assert hor["num_starts"] == 40


def test_zero_delta_closed_form():
    t = 12
    td = linear_dataset(t)
    model = ZeroDeltaModel(1, 1)
    # From x_0 the prediction stays x_0, so the error at step k is (v k)^2.
    paper = paper_protocol(model, td)
    k2 = np.arange(1, t + 1) ** 2
    np.testing.assert_allclose(paper["per_traj"], [k2.mean() * 1.0, k2.mean() * 4.0], rtol=1e-6)
    assert paper["median"] == pytest.approx(2.5 * k2.mean(), rel=1e-6)
    hor = horizon_errors(model, td, horizons=(1, 3, 5), max_horizon=5, valid_horizon_steps=5)
    # Averaged over both trajectories: (1 + 4) / 2 * k^2.
    assert hor["mse_1"] == pytest.approx(2.5)
    assert hor["mse_3"] == pytest.approx(22.5)
    np.testing.assert_allclose(hor["mse_by_horizon"], 2.5 * np.arange(1, 6) ** 2, rtol=1e-6)


def test_constant_model_mse():
    td = linear_dataset(6)
    model = ConstantModel.fit(td)
    mean = td["observation"].mean()
    assert model.obs_mean.item() == pytest.approx(mean.item())
    paper = paper_protocol(model, td)
    expected = ((td["next", "observation"] - mean) ** 2).mean(dim=(1, 2)).numpy()
    np.testing.assert_allclose(paper["per_traj"], expected, rtol=1e-5)
    hor = horizon_errors(model, td, horizons=(1, 2), max_horizon=2, valid_horizon_steps=2)
    starts = sample_starts(td, 512, 2)
    tgt = td["next", "observation"][starts[0], starts[1] + 1]  # step-2 targets
    assert hor["mse_2"] == pytest.approx(((tgt - mean) ** 2).mean().item(), rel=1e-5)


def test_valid_horizon_logic():
    assert valid_horizon([0.01, 0.05, 0.2, 0.05], 0.1) == 3
    assert valid_horizon([0.01, 0.05], 0.1) == 3  # never crossed: length + 1
    assert valid_horizon([0.5], 0.1) == 1
    assert valid_horizon([0.01, float("nan"), 0.3], 0.1) == 3  # NaN does not end it
    # Zero-delta on drift v: normalized error (v k)^2 / var; first k above the threshold.
    td = linear_dataset(12)
    var = torch.tensor([4.0])
    hor = horizon_errors(
        ZeroDeltaModel(1, 1), td, max_horizon=6, valid_horizon_steps=6, obs_var=var, threshold=3.0
    )
    nmse = 2.5 * np.arange(1, 7) ** 2 / 4.0  # 0.625, 2.5, 5.625, ...
    np.testing.assert_allclose(hor["nmse_by_horizon"], nmse, rtol=1e-6)
    assert hor["valid_horizon"] == 3


def test_mask_excludes_padding():
    td = linear_dataset(10)
    model = ZeroDeltaModel(1, 1)
    clean = paper_protocol(model, td[:, :6])
    padded = td.clone()
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[:, 6:] = False  # both episodes "terminate" after 6 steps
    padded["collector", "mask"] = mask
    padded["observation"][:, 6:] = float("nan")
    padded["next", "observation"][:, 6:] = 1e6
    res = paper_protocol(model, padded)
    np.testing.assert_allclose(res["per_traj"], clean["per_traj"], rtol=1e-6)
    # Starts are only real steps, and padded targets never count.
    traj, step = sample_starts(padded, 100, 3)
    assert bool(mask[traj, step].all())
    hor = horizon_errors(model, padded, horizons=(1, 3), max_horizon=3, valid_horizon_steps=3)
    assert math.isfinite(hor["mse_3"]) and hor["mse_3"] < 1e3
    assert hor["mse_1"] == pytest.approx(2.5)


def test_transformer_with_left_padded_history():
    torch.manual_seed(0)
    td = pendulum_dataset(n=3, t=40)
    model = TransformerWorldModel(
        WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=1, n_embd=32)
    )
    # Starts 0..7 need left padding; every start of this tiny set is used.
    hor = horizon_errors(model, td, max_horizon=10, valid_horizon_steps=10, num_starts=10_000)
    traj, step = hor["starts"]
    assert int(step.min()) == 0 and hor["num_starts"] == 3 * 31
    assert all(math.isfinite(x) for x in hor["mse_by_horizon"])


def test_evaluate_models_same_starts_and_keys():
    td = pendulum_dataset(n=4, t=60)
    models = {
        "exact": PendulumDynamics(),
        "zero_delta": ZeroDeltaModel(3, 1),
        "constant": ConstantModel.fit(td),
    }
    res = evaluate_models(models, td, num_starts=32, valid_horizon_steps=40, details=True)
    keys = {"paper_median", "paper_p90", "paper_frac_below_5", "mse_1", "mse_10", "mse_30"}
    for r in res.values():
        assert keys | {"valid_horizon"} <= set(r)
        assert len(r["mse_by_horizon"]) == 40
    assert res["exact"]["mse_10"] < 1e-10 < res["zero_delta"]["mse_10"]
    assert res["zero_delta"]["mse_1"] < res["constant"]["mse_1"]
    assert res["exact"]["valid_horizon"] == 41
    # Deterministic: the same call gives the same numbers.
    again = evaluate_models(models, td, num_starts=32, valid_horizon_steps=40)
    assert again["zero_delta"]["mse_30"] == res["zero_delta"]["mse_30"]
    np.testing.assert_allclose(data_obs_var(td), td["observation"].reshape(-1, 3).var(0, False))


def test_clear_errors():
    td = pendulum_dataset(n=2, t=20)
    with pytest.raises(ValueError, match="last dimension"):
        paper_protocol(ZeroDeltaModel(4, 1), td)
    with pytest.raises(ValueError, match="horizon"):
        paper_protocol(ZeroDeltaModel(3, 1), td, horizon=50)
    bad = td.clone()
    bad["action"][0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        paper_protocol(ZeroDeltaModel(3, 1), bad)


def test_plots_write_png(tmp_path):
    from tdm_mbrl import plots

    td = pendulum_dataset(n=5, t=50)
    models = {"zero_delta": ZeroDeltaModel(3, 1), "constant": ConstantModel.fit(td)}
    papers = {k: paper_protocol(m, td) for k, m in models.items()}
    true = papers["zero_delta"]["true"][0]
    preds = {k: p["pred"][0] for k, p in papers.items()}
    names = get_task("Pendulum-v1").obs_names
    hor = {
        k: horizon_errors(m, td, num_starts=20, valid_horizon_steps=30) for k, m in models.items()
    }
    paths = [
        plots.plot_trajectory(true, preds, tmp_path / "traj.png", obs_names=names, dt=0.05),
        plots.plot_trajectory(true, preds, tmp_path / "diff.png", obs_names=names, difference=True),
        plots.plot_accumulated_loss(
            {k: p["step_mse"] for k, p in papers.items()}, tmp_path / "acc.png"
        ),
        plots.plot_mse_histogram(
            {k: p["per_traj"] for k, p in papers.items()}, tmp_path / "hist.png"
        ),
        plots.plot_error_vs_horizon(
            {k: h["mse_by_horizon"] for k, h in hor.items()}, tmp_path / "h.png"
        ),
        plots.plot_training_curves(
            {"train_loss": [1.0, 0.5, 0.2, 0.1], "val_loss": [0.6, 0.3], "val_step": [2, 4]},
            tmp_path / "train.png",
        ),
    ]
    for p in paths:
        assert p.exists() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="shape"):
        plots.plot_trajectory(true, true[:10], tmp_path / "bad.png")


def test_median_trajectory_picks_the_median_error_and_rolls_every_model_out():
    td = pendulum_dataset(n=5, t=30)
    models = {"zero_delta": ZeroDeltaModel(3, 1), "constant": ConstantModel.fit(td)}
    per_traj = np.array([0.3, 5.0, 0.1, 2.0, 9.0])  # median 2.0: trajectory 3
    pick, true, preds = median_trajectory(models, td, per_traj)
    assert pick == 3
    torch.testing.assert_close(torch.as_tensor(true), td[3]["next", "observation"])
    one = paper_protocol(models["constant"], td[3:4])
    np.testing.assert_allclose(preds["constant"], one["pred"][0])
    assert set(preds) == set(models) and preds["zero_delta"].shape == (30, 3)


@pytest.mark.slow  # a learning or benchmark run: the default suite keeps to 90 s
def test_open_loop_benchmark_smoke(tmp_path, capsys, load_script):
    import json
    from pathlib import Path

    bench = load_script("benchmarks", "open_loop")  # in-process: no second torch import
    args = "--num-trajectories 12 --train.steps 4 --train.batch-size 8 --model.context-length 4 "
    args += "--model.n-layer 1 --model.n-embd 32 --mlp-hidden 16 --num-starts 16 "
    args += "--valid-horizon-steps 20 --threads 1 --collect-workers 1 --no-progress "
    args += f"--train.no-progress --quick --out-dir {tmp_path}"
    bench.main([*args.split(), "--results-dir", str(tmp_path / "results")])
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # The seed's report is also its own file, with the configuration and the machine.
    saved = json.loads((tmp_path / "results" / "seed0.json").read_text())
    assert saved["models"]["transformer"]["mse_1"] == report["models"]["transformer"]["mse_1"]
    assert saved["provenance"]["config"]["args"]["train"]["steps"] == 4
    assert report["env"] == "Pendulum-v1" and report["threads"] == 1
    assert set(report["models"]) == {"transformer", "mlp", "constant", "zero_delta"}
    for name in ("paper_median", "paper_p90", "paper_frac_below_5", "mse_1", "mse_10", "mse_30"):
        assert all(isinstance(m[name], float) for m in report["models"].values())
    assert all(Path(p).exists() for p in report["figures"])
    # The seed's file is a record: command, measured files and tables worded from its models.
    from tdm_mbrl.stats import g, pm

    assert saved["provenance"]["command"]
    assert "benchmarks/open_loop.py" in saved["provenance"]["measured"]
    table, *_, seeds = saved["tables"]
    assert [r[0] for r in table["rows"]] == list(saved["models"])  # one row per model
    mse_1 = table["columns"].index("MSE@1")
    assert table["rows"][0][mse_1] == g(saved["models"]["transformer"]["mse_1"])
    assert seeds["topics"] == ["seeds"] and seeds["rows"][0][0].startswith("training seed 0")
    assert report["tables"] == saved["tables"]  # the printed record words the same
    figures = [f for b in saved["tables"] for f in b.get("figures", [])]
    assert len(figures) == len(report["figures"])  # relative to the record's folder
    assert all((tmp_path / "results" / f["path"]).is_file() for f in figures)
    # A second run reuses the cached dataset and the checkpoints.
    bench.main([*args.split(), "--reuse-checkpoints", "--no-plots"])
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["models"]["transformer"]["mse_10"] == report["models"]["transformer"]["mse_10"]
    assert again["models"]["transformer"]["train_seconds"] == 0.0
    # Over training seeds (seed 0 from the cache): the record across them, its cells the
    # mean ± the 95 % half-width of the seeds' values, next to the seeds' own records.
    many = tmp_path / "many"
    bench.main([*args.split(), "--no-plots", "--train-seeds", "0-1", "--results-dir", str(many)])
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    summary = json.loads((many / "summary.json").read_text())
    assert summary["tables"] == printed["tables"] and summary["provenance"]["command"]
    assert summary["parts"] == ["seed0.json", "seed1.json"]
    assert all((many / part).is_file() for part in summary["parts"])
    table = summary["tables"][0]
    assert [r[0] for r in table["rows"]] == list(summary["across_seeds"])
    stats = summary["across_seeds"]["transformer"]["mse_1"]
    assert len(stats["values"]) == 2 and table["rows"][0][mse_1] == pm(stats["mean"], stats["ci95"])
    assert summary["tables"][-1]["rows"][0][0].startswith("training seeds 0-1 on data seed 0")
