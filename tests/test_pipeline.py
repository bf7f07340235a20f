from __future__ import annotations

import torch

from tdm_mbrl.pipeline import train_or_load_world_model
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import WorldModelConfig


def test_checkpoint_is_reused_only_when_everything_matches(tmp_path):
    cfg = WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=1, n_embd=32)
    train = TrainConfig(steps=3, batch_size=4, val_every=3, progress=False)
    kw = dict(
        num_trajectories=12,
        data_dir=tmp_path / "data",
        checkpoint=tmp_path / "m.pt",
        progress=False,
        collect_workers=1,
    )
    first, info = train_or_load_world_model("Pendulum-v1", cfg, train, **kw)
    assert not info["reused"]
    again, info = train_or_load_world_model("Pendulum-v1", cfg, train, **kw)
    assert info["reused"]
    for a, b in zip(first.parameters(), again.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    _, info = train_or_load_world_model(
        "Pendulum-v1", cfg, TrainConfig(**{**train.__dict__, "steps": 4}), **kw
    )
    assert not info["reused"]  # a changed training config retrains
    bigger = WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=2, n_embd=32)
    model, info = train_or_load_world_model("Pendulum-v1", bigger, train, **kw)
    assert not info["reused"] and model.config.n_layer == 2
