"""The paper-preset benchmark in-process on a tiny setting: every training seed writes its
own JSON, a rerun with the same settings resumes from them, and the summary holds the mean and
CI over the seeds."""

from __future__ import annotations

import dataclasses
import json

import pytest

from tdm_mbrl.records import json_safe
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
