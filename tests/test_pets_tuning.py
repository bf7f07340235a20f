"""The PETS tuning benchmark's smoke run, in-process at its tiny preset: every grid point
writes its own JSON, a rerun with the same settings skips it, and the merged JSON names the
chosen setting."""

from __future__ import annotations

import dataclasses
import json

from tdm_mbrl.records import json_safe
from tdm_mbrl.train import TrainConfig


def test_tiny_grid_writes_each_point_and_resumes(tmp_path, load_script, capsys):
    bench = load_script("benchmarks", "pets_tuning")
    args = dataclasses.replace(bench.tiny(), out_dir=str(tmp_path), neighbours=False)
    first = bench.main(args)
    points = tmp_path / "results" / "pendulum"
    assert sorted(p.stem for p in points.glob("*.json")) == [
        "mbrl_cartpole", "mbrl_halfcheetah", "untuned"
    ]  # fmt: skip
    cartpole = json.loads((points / "mbrl_cartpole.json").read_text())
    assert cartpole["train"]["lr"] == 7.5e-4 and cartpole["train"]["batch_size"] == 256
    assert cartpole["key"]["train"]["patience"] == args.patience
    assert cartpole["steps"] <= args.max_steps and {"mse_1", "mse_10"} <= set(cartpole["scores"])
    assert first["chosen"] in {r["name"] for r in first["grid"]}

    # A rerun with the same settings takes every point from its JSON.
    stamp = {p.name: p.stat().st_mtime_ns for p in points.glob("*.json")}
    again = bench.main(args)
    assert all((points / name).stat().st_mtime_ns == t for name, t in stamp.items())
    assert (
        json_safe(again["grid"]) == json_safe(first["grid"]) and again["chosen"] == first["chosen"]
    )
    # The merged JSON holds the table and the choice; the summary is stdout's last line.
    merged = json.loads((tmp_path / "results" / "pendulum.json").read_text())
    assert merged["chosen"] == first["chosen"] and len(merged["grid"]) == 3
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["chosen"] == first["chosen"]
    assert set(last["grid"]) == {n.removesuffix(".json") for n in stamp}


def test_neighbours_step_the_lr_of_the_best_point(load_script):
    bench = load_script("benchmarks", "pets_tuning")
    args = bench.Args()
    points = bench.first_points(args)
    out = bench.neighbour_points(args, "mbrl_cartpole", points["mbrl_cartpole"])
    assert list(out) == ["mbrl_cartpole_lr_x3", "mbrl_cartpole_lr_div3"]
    up, down = (cfg for _, cfg in out.values())
    assert (up.lr, up.floor_lr) == (3 * 7.5e-4, 3 * 7.5e-4)  # a constant lr stays constant
    assert abs(down.lr - 2.5e-4) < 1e-12 and down.batch_size == 256
    untuned = bench.neighbour_points(args, "untuned", points["untuned"])
    assert [cfg.min_lr for _, cfg in untuned.values()] == [1e-5, 1e-5]  # the cosine's floor


def test_the_choice_is_the_lowest_mse_1_with_ties_by_mse_10(load_script):
    bench = load_script("benchmarks", "pets_tuning")
    scores = {"a": (1.00, 5.0), "b": (1.01, 2.0), "c": (1.5, 1.0)}
    results = {n: {"scores": {"mse_1": s1, "mse_10": s10}} for n, (s1, s10) in scores.items()}
    assert bench.choose(results, tie_rtol=0.02) == "b"  # ties with a, better at 10 steps
    assert bench.choose(results, tie_rtol=0.0) == "a"


def test_the_untuned_point_is_reproduce_papers_pets(load_script):
    bench = load_script("benchmarks", "pets_tuning")
    args = bench.Args()
    model, cfg = bench.untuned_config(args)
    today = TrainConfig()  # reproduce_paper's Pendulum PETS: these defaults, 32 x 32 transitions
    assert model["members"] == 5 and cfg.batch_size == 1024 and cfg.loss == "gaussian_nll"
    for name in ("lr", "min_lr", "weight_decay", "betas", "grad_clip", "warmup_steps"):
        assert getattr(cfg, name) == getattr(today, name), name
    budgeted = bench.with_budget(args, cfg)
    assert budgeted.patience == args.patience and budgeted.keep == "best"
    assert budgeted.steps == args.max_steps and budgeted.seed == args.train_seed == 1000


def test_the_lr_walk_goes_on_only_while_each_step_wins(tmp_path, load_script):
    bench = load_script("benchmarks", "pets_tuning")
    args = dataclasses.replace(bench.tiny(), out_dir=str(tmp_path), max_lr_steps=2)
    record = bench.main(args)
    names = [r["name"] for r in record["grid"]]
    best = record["best_of_first_three"]
    assert names[:3] == ["untuned", "mbrl_cartpole", "mbrl_halfcheetah"]
    walked = {"x": [], "div": []}
    for n in names[3:]:
        tag = n.removeprefix(f"{best}_lr_")
        walked["x" if tag.startswith("x") else "div"].append(n)
    scored = {r["name"]: {"scores": r} for r in record["grid"]}
    for side, steps in walked.items():
        assert 1 <= len(steps) <= 2
        for i, name in enumerate(steps):
            upto = names[: names.index(name) + 1]
            won = bench.choose({n: scored[n] for n in upto}, args.tie_rtol) == name
            # Every step but the last won; the last lost, unless the walk ran out of steps.
            assert won == (i < len(steps) - 1 or record["walk_ran_out"][side])
    chosen_lr = next(r["lr"] for r in record["grid"] if r["name"] == record["chosen"])
    family = [r["lr"] for r in record["grid"] if r["name"].startswith(best)]
    assert record["lr_interior"] == (min(family) < chosen_lr < max(family))
    assert "benchmarks/pets_tuning.py" in record["provenance"]["measured"]
    assert record["tables"][0]["rows"] and len(record["tables"][0]["rows"]) == len(names)
