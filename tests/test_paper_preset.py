"""The paper-preset benchmark in-process on a tiny setting: every training seed writes its
own record, a rerun with the same settings resumes from them, and the merged record holds the
mean and CI over the seeds and tables worded from them."""

from __future__ import annotations

import dataclasses
import json

import pytest

from tdm_mbrl.records import json_safe
from tdm_mbrl.stats import g, pm
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import WorldModelConfig


def _tiny(bench, tmp_path):
    small = bench.Setting(
        WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=1, n_head=1, n_embd=8),
        TrainConfig(steps=2, batch_size=4, val_every=2, val_windows=4, warmup_steps=0,
                    progress=False),
    )  # fmt: skip
    return dataclasses.replace(
        bench.Args(), num_trajectories=12, num_starts=4, settings="ours", train_seeds="0-1",
        data_path=str(tmp_path / "data"), results_dir=str(tmp_path / "res"), threads=1, ours=small,
        quick=True,
    )  # fmt: skip


def test_each_seed_is_written_and_a_rerun_resumes(tmp_path, load_script, monkeypatch):
    bench = load_script("benchmarks", "paper_preset")
    args = _tiny(bench, tmp_path)
    first = bench.main(args)
    files = sorted((tmp_path / "res").glob("seed*.json"))
    assert [f.stem for f in files] == ["seed0", "seed1"]
    assert [r["train_seed"] for r in first["per_seed"]] == [0, 1]
    mse = first["across_seeds"]["ours"]["mse_1"]
    assert mse["values"] == [r["models"]["ours"]["mse_1"] for r in first["per_seed"]]
    assert mse["values"][0] != mse["values"][1]  # the training seed reaches the weights
    assert json.loads(files[0].read_text())["result"]["models"]["ours"]["train"]["seed"] == 0

    # The same settings: nothing trains again, and the summary is the same.
    def refuse(*a, **k):
        raise AssertionError("a finished seed was trained again")

    monkeypatch.setattr(bench, "run_seed", refuse)
    assert json_safe(bench.main(args)["across_seeds"]) == json_safe(first["across_seeds"])
    # Other settings do not match the files: that seed runs again.
    with pytest.raises(AssertionError, match="trained again"):
        bench.main(dataclasses.replace(args, num_starts=3))


def test_unknown_setting_is_named(tmp_path, load_script):
    bench = load_script("benchmarks", "paper_preset")
    with pytest.raises(ValueError, match=r"unknown settings \['mine'\]"):
        bench.main(dataclasses.replace(_tiny(bench, tmp_path), settings="ours,mine"))


def test_a_seed_key_holds_every_setting_of_each_train_config(load_script):
    bench = load_script("benchmarks", "paper_preset")
    args = bench.Args()
    key = bench.seed_key(args, ["paper", "ours"], 0)
    assert key["paper"]["train"]["min_lr"] is None and key["ours"]["train"]["min_lr"] == 1e-5
    assert {"patience", "min_improvement"} <= set(key["paper"]["train"])
    # A changed setting of one train config is another key.
    paper = dataclasses.replace(args.paper, train=dataclasses.replace(args.paper.train, lr=0.05))
    assert bench.seed_key(dataclasses.replace(args, paper=paper), ["paper", "ours"], 0) != key


def test_the_quick_preset_writes_records_worded_from_their_own_result(
    tmp_path, load_script, capsys
):
    bench = load_script("benchmarks", "paper_preset")
    size = dict(n_layer=1, n_head=1, n_embd=8)
    paper = WorldModelConfig.paper(3, 1, episode_steps=8, **size)
    run = dict(steps=2, batch_size=4, val_every=2, val_windows=4, progress=False)
    ours = _tiny(bench, tmp_path).ours
    args = dataclasses.replace(
        bench.quick(), num_trajectories=12, num_starts=4, train_seeds="0-1", threads=1,
        data_path=str(tmp_path / "data"), results_dir=str(tmp_path / "res"), ours=ours,
        paper=bench.Setting(paper, TrainConfig.paper(**run)),
        paper_constant_lr=bench.Setting(paper, TrainConfig.paper(warmup_steps=0, **run)),
    )  # fmt: skip
    record = bench.main(args)
    assert json.loads(capsys.readouterr().out.splitlines()[-1]) == record  # the stdout contract
    saved = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert saved == record and saved["parts"] == ["seed0.json", "seed1.json"]
    assert {"command", "measured", "code_version"} <= set(saved["provenance"])
    assert bench.tables(saved) == saved["tables"]  # worded from the record's own data

    names = ["paper", "paper_constant_lr", "ours"]
    main, per_seed = saved["tables"][:2]
    assert main["columns"][0] == "setting" and [r[0] for r in main["rows"]] == names
    col = main["columns"].index("MSE@1")
    for row in main["rows"]:
        s = saved["across_seeds"].get(row[0], {}).get("mse_1")
        assert row[col] == (g(None) if s is None else pm(s["mean"], s["ci95"]))
    ours_mse = saved["across_seeds"]["ours"]["mse_1"]
    assert len(ours_mse["values"]) == 2 and ours_mse["ci95"] is not None
    assert any(f"constant lr {g(args.paper_constant_lr.train.lr)}" in t for t in main["text"])
    # Two settings with intervals: worded by the shared two-sided rule.
    assert any(n.startswith("- `paper` against `ours`: paper median") and "95 % intervals" in n
               for n in main["notes"])  # fmt: skip
    assert len(per_seed["rows"]) == sum(len(r["models"]) for r in saved["per_seed"])

    for part, run_ in zip(saved["parts"], saved["per_seed"], strict=True):
        seed = json.loads((tmp_path / "res" / part).read_text())
        assert seed["result"] == run_ and {"command", "measured"} <= set(seed["provenance"])
        assert bench.seed_tables(seed) == seed["tables"]
        (block,) = seed["tables"]
        rows = {r[0]: r for r in block["rows"]}
        assert rows["ours"][block["columns"].index("MSE@1")] == g(run_["models"]["ours"]["mse_1"])
