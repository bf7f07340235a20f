"""benchmarks/value_ablation.py on a tiny examples/plan_with_value.py run, in-process."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import load_module

from tdm_mbrl import TransformerWorldModel
from tdm_mbrl.args import parse_args
from tdm_mbrl.controllers.mbpo import SACAgent

# Each test trains a world model and an agent for the ablation benchmark: slow (make slow);
# the value-guided planner itself is tested in the default suite (test_value_planning.py).
pytestmark = pytest.mark.slow

# plan_with_value's --preset quick, cut to one seed of two 10-step episodes (a random one,
# then the planner's), evaluated from two starts after each.
RUN_ARGV = ["--preset", "quick", "--seeds", "0", "--threads", "1", "--real-steps", "20",
            "--init-random-steps", "10", "--episode-steps", "10", "--eval-every", "10",
            "--eval-seeds", "0-1"]  # fmt: skip


def _main(module, argv: list[str]) -> dict:
    threads = torch.get_num_threads()
    try:
        return module.main(parse_args(module.Args, argv, presets=module.PRESETS))
    finally:
        torch.set_num_threads(threads)  # the scripts set their own; later tests keep theirs


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A trained seed 0 of plan_with_value (world model, agent, seed JSON)."""
    out = tmp_path_factory.mktemp("pwv")
    _main(load_module("examples", "plan_with_value"), [*RUN_ARGV, "--out-dir", str(out)])
    return out


@pytest.fixture(scope="module")
def ablation():
    return load_module("benchmarks", "value_ablation")


def test_plan_with_value_saves_the_seeds_world_model_and_agent(run_dir):
    run = json.loads((run_dir / "results" / "seed0.json").read_text())
    assert run["models"] == {"world_model": "models/seed0.pt", "agent": "models/seed0_agent.pt"}
    model = TransformerWorldModel.load(run_dir / run["models"]["world_model"])
    assert model.checkpoint_extra == {"env_id": "Pendulum-v1", "seed": 0, "real_steps": 20}
    blob = torch.load(run_dir / run["models"]["agent"], weights_only=True)  # plain tensors
    assert blob["settings"]["hidden"] == 32 and blob["env_id"] == "Pendulum-v1"
    agent = SACAgent.load(run_dir / run["models"]["agent"])
    assert agent.settings.hidden == 32 and agent.checkpoint_extra["seed"] == 0
    assert sorted(p.name for p in (run_dir / "models").iterdir()) == ["seed0.pt", "seed0_agent.pt"]


def test_plan_with_value_reuses_a_seed_only_with_its_saved_models(run_dir, tmp_path, capsys):
    example = load_module("examples", "plan_with_value")
    copy = tmp_path / "pwv"
    shutil.copytree(run_dir, copy)

    def train_seed(*args, **kwargs):
        raise RuntimeError("trained again")

    example.train_seed = train_seed
    argv = [*RUN_ARGV, "--out-dir", str(copy)]
    _main(example, argv)  # the seed's JSON and models are there: reused
    assert "seed 0: from" in capsys.readouterr().out
    (copy / "models" / "seed0_agent.pt").unlink()
    with pytest.raises(RuntimeError, match="trained again"):
        _main(example, argv)


def test_the_saved_pair_replays_the_runs_last_evaluation(run_dir, ablation, tmp_path):
    # The run's own planner (H=3, value and prior) and its actor, from the run's evaluation
    # starts: the returns the run recorded at its last point, exactly.
    argv = ["--preset", "quick", "--run-dir", str(run_dir), "--out-dir", str(tmp_path),
            "--eval-seeds", "0-1", "--horizons", "3", "--episode-steps", "10"]  # fmt: skip
    out = _main(ablation, argv)
    last = json.loads((run_dir / "results" / "seed0.json").read_text())["curve"][-1]
    saved = json.loads(Path(out["results"]).read_text())["configs"]
    assert saved["H3+value+prior"]["returns"] == last["planner"]["returns"]
    assert saved["actor"]["returns"] == last["actor"]["returns"]


NAMES = ["actor"] + [f"H{h}{v}{p}" for h in (1, 2) for v in ("+value", "") for p in ("+prior", "")]


@pytest.fixture(scope="module")
def ablated(run_dir, ablation, tmp_path_factory) -> tuple[dict, dict]:
    """The quick ablation of the run: what main returned and the JSON it wrote."""
    out = tmp_path_factory.mktemp("ablation")
    first = _main(ablation, ["--preset", "quick", "--run-dir", str(run_dir), "--out-dir", str(out)])
    return first, json.loads(Path(first["results"]).read_text())


def test_ablation_writes_every_config(run_dir, ablated):
    first, result = ablated
    path = Path(first["results"])
    assert path.name == "pendulum_seed0.json" and Path(first["figure"]).stat().st_size > 0
    assert list(result["configs"]) == NAMES and first["reused"] == []
    assert set(first["configs"]) == set(NAMES)
    assert result["setup"]["eval_seeds"] == [50, 51] and result["setup"]["episode_steps"] == 5
    assert result["setup"]["planner"]["num_samples"] == 16  # the run's N
    # One real context for every horizon: the largest that keeps H=2 on the KV cache.
    context = TransformerWorldModel.load(run_dir / "models" / "seed0.pt").config.context_length
    assert result["setup"]["real_context"] == context - 2 + 1
    assert result["provenance"]["config"]["run"]["planner"]["horizon"] == 3
    for name, c in result["configs"].items():
        assert {"horizon", "value", "prior", "mean", "ci95", "returns", "ms_per_call"} <= set(c)
        assert len(c["returns"]) == 2, name
    plain, full = result["configs"]["H2"], result["configs"]["H2+value+prior"]
    assert plain["planner_settings"]["horizon"] == 2 and not plain["planner_settings"]["value"]
    assert plain["planner_settings"]["prior_samples"] == 0
    assert full["planner_settings"]["value"] and full["planner_settings"]["prior_samples"] == 2
    assert full["planner_settings"]["gamma"] == plain["planner_settings"]["gamma"] == 0.99
    assert result["configs"]["actor"]["planner_settings"] is None


def test_ablation_resumes_where_it_was_cut_off(run_dir, ablation, ablated, tmp_path, capsys):
    _, result = ablated
    argv = ["--preset", "quick", "--run-dir", str(run_dir), "--out-dir", str(tmp_path)]
    path = tmp_path / "pendulum_seed0.json"
    # Cut off after some configs: only the missing ones run again, and give the same numbers.
    done = dict(result)
    done["configs"] = {k: v for k, v in result["configs"].items() if k not in ("H2", "H1+value")}
    path.write_text(json.dumps(done))
    again = _main(ablation, argv)
    assert sorted(set(NAMES) - set(again["reused"])) == ["H1+value", "H2"]
    resumed = json.loads(path.read_text())["configs"]
    assert {k: resumed[k]["returns"] for k in NAMES} == {
        k: result["configs"][k]["returns"] for k in NAMES
    }
    assert _main(ablation, argv)["reused"] == NAMES  # all done: nothing runs
    # Other settings make other results: the file starts again.
    other = _main(ablation, [*argv, "--eval-seeds", "52", "--horizons", "1"])
    assert other["reused"] == [] and set(other["configs"]) == set(NAMES[:5])
    assert "starting again" in capsys.readouterr().out


def test_ablation_refuses_training_starts_and_runs_without_saved_models(
    run_dir, ablation, tmp_path
):
    with pytest.raises(ValueError, match="held out"):
        _main(ablation, ["--preset", "quick", "--run-dir", str(run_dir), "--eval-seeds", "10000"])
    old = tmp_path / "old"
    (old / "results").mkdir(parents=True)
    run = json.loads((run_dir / "results" / "seed0.json").read_text())
    del run["models"]
    (old / "results" / "seed0.json").write_text(json.dumps(run))
    with pytest.raises(ValueError, match="records no saved models"):
        _main(ablation, ["--preset", "quick", "--run-dir", str(old)])


def test_ablation_refuses_horizons_that_cannot_share_one_real_context(run_dir, ablation):
    argv = ["--preset", "quick", "--run-dir", str(run_dir)]
    context = TransformerWorldModel.load(run_dir / "models" / "seed0.pt").config.context_length
    with pytest.raises(SystemExit, match="cannot stay on the KV cache"):
        _main(ablation, [*argv, "--horizons", f"1,{context + 1}"])
    with pytest.raises(SystemExit, match="leaves the"):
        _main(ablation, [*argv, "--horizons", "1,2", "--real-context", str(context)])


def test_k_step_returns_discount_the_rewards_and_bootstrap_the_value():
    diagnosis = load_module("benchmarks", "value_diagnosis")
    reward = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    value = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    got = diagnosis.k_step_returns(reward, value, 2, 0.5)  # t = 0, 1
    torch.testing.assert_close(got, torch.tensor([[1 + 0.5 * 2 + 0.25 * 30, 2 + 1.5 + 10.0]]))


def test_value_diagnosis_records_model_error_and_value_per_policy(run_dir, tmp_path):
    diagnosis = load_module("benchmarks", "value_diagnosis")
    argv = ["--preset", "quick", "--run-dir", str(run_dir), "--out-dir", str(tmp_path)]
    out = _main(diagnosis, argv)
    record = json.loads(Path(out["results"]).read_text())
    assert list(record["policies"]) == ["planner", "actor"]
    for p in record["policies"].values():
        assert len(p["returns"]) == 2 and len(p["model"]["nmse_by_horizon"]) == 2
        assert len(p["value_curve"]) == 10 - 3 and -1.0 <= p["value_corr"] <= 1.0
    assert record["provenance"]["command"] and Path(out["figure"]).is_file()
    assert record["tables"][0]["columns"][:4] == ["policy", "return", "nMSE@1", "nMSE@2"]
