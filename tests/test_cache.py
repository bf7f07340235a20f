"""The one train-or-load cache and the TorchRL user's loop around the world model."""

from __future__ import annotations

import dataclasses

import torch

import tdm_mbrl.cache
import tdm_mbrl.dynamics
from tdm_mbrl.cache import cache_key, train_or_load
from tdm_mbrl.dynamics import CHECKPOINT_FORMAT
from tdm_mbrl.envs import collect
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


def model(**kw):
    torch.manual_seed(0)
    cfg = dict(obs_dim=3, action_dim=1, context_length=8, n_layer=1, n_embd=32)
    return TransformerWorldModel(WorldModelConfig(**{**cfg, **kw}))


def test_checkpoint_is_reused_only_when_everything_matches(tmp_path):
    store = collect("Pendulum-v1", 12, horizon=20, num_workers=1, progress=False)
    train, val = store.split((0.8, 0.2), seed=0)
    cfg = TrainConfig(steps=3, batch_size=4, val_every=3, progress=False)
    first, info = train_or_load(model(), train, cfg, tmp_path, val)
    assert not info["reused"]
    again, info = train_or_load(model(), train, cfg, tmp_path, val)
    assert info["reused"] and info["history"]["best_step"] == 3
    for a, b in zip(first.parameters(), again.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    changes = [
        (model(), train, dataclasses.replace(cfg, steps=4), val),  # training config
        (model(dropout=0.1), train, cfg, val),  # any model config field
        (model(pos="learned"), train, cfg, val),
        (model(), val, cfg, train),  # other data
    ]
    for m, data, c, v in changes:
        assert not train_or_load(m, data, c, tmp_path, v)[1]["reused"]
    torch.manual_seed(1)  # other initial weights
    other = TransformerWorldModel(first.config)
    assert not train_or_load(other, train, cfg, tmp_path, val)[1]["reused"]
    # device and progress never change the weights: same key
    assert train_or_load(model(), train, dataclasses.replace(cfg, progress=True), tmp_path, val)[1][
        "reused"
    ]


#: A value other than the default for every TrainConfig field that changes the weights.
CHANGED = {
    "steps": 4, "batch_size": 8, "window": 4, "lr": 2e-3, "min_lr": None, "warmup_steps": 5,
    "weight_decay": 0.0, "betas": (0.9, 0.99), "grad_clip": 0.5, "kstep": 2, "kstep_weight": 0.5,
    "loss": "smooth_l1", "val_fraction": 0.1, "val_every": 7, "val_windows": 64, "seed": 1,
    "bf16": True, "fit_normalizer": False, "keep": "best", "tag_weights": {0: 2.0},
    "patience": 3, "min_improvement": 0.1,
}  # fmt: skip
#: ... and for those that only say where and how a run writes, shows and resumes.
PLUMBING = {
    "checkpoint_dir": "c",
    "resume": True,
    "device": "cpu",
    "log_dir": "l",
    "progress": False,
}


def test_the_key_holds_the_format_and_the_whole_config():
    assert set(CHANGED) | set(PLUMBING) == {f.name for f in dataclasses.fields(TrainConfig)}
    store = collect("Pendulum-v1", 2, horizon=5, num_workers=1, progress=False)
    base = TrainConfig()
    key = cache_key(model(), store, base)
    assert key["format"] == CHECKPOINT_FORMAT
    assert key["config"] == dataclasses.asdict(model().config)  # every field, heads' too
    for name, value in CHANGED.items():
        assert cache_key(model(), store, dataclasses.replace(base, **{name: value})) != key, name
    for name, value in PLUMBING.items():
        assert cache_key(model(), store, dataclasses.replace(base, **{name: value})) == key, name
    # A constant lr is its own setting, not the cosine that decays to the lr.
    held = cache_key(model(), store, dataclasses.replace(base, min_lr=None))
    assert held != cache_key(model(), store, dataclasses.replace(base, min_lr=base.lr))
    assert cache_key(model(termination=True), store, base) != key


def test_an_entry_of_another_format_version_is_not_found_and_the_model_retrains(
    tmp_path, monkeypatch
):
    store = collect("Pendulum-v1", 4, horizon=10, num_workers=1, progress=False)
    cfg = TrainConfig(steps=1, batch_size=2, val_every=1, progress=False)
    _, info = train_or_load(model(), store, cfg, tmp_path)
    assert not info["reused"] and info["key"]["format"] == CHECKPOINT_FORMAT
    for module in (tdm_mbrl.cache, tdm_mbrl.dynamics):  # code of the next format version
        monkeypatch.setattr(module, "CHECKPOINT_FORMAT", "tdm_mbrl.checkpoint/99")
    _, again = train_or_load(model(), store, cfg, tmp_path)
    assert not again["reused"] and again["path"] != info["path"]
    assert train_or_load(model(), store, cfg, tmp_path)[1]["reused"]


def test_a_torchrl_users_loop_collector_replay_buffer_loss_and_planning():
    """GymEnv + a TorchRL Collector fill a ReplayBuffer; WorldModelLoss trains the transformer
    from SliceSampler windows; MPPI then plans through ModelBasedEnv on the real env."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers import SliceSampler
    from torchrl.envs import GymEnv

    from tdm_mbrl.controllers import MPPI
    from tdm_mbrl.envs import ModelBasedEnv
    from tdm_mbrl.loss import WorldModelLoss
    from tdm_mbrl.normalizer import Normalizer

    torch.manual_seed(0)
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    collector = Collector(env, None, frames_per_batch=200, total_frames=1000)
    rb = ReplayBuffer(
        storage=LazyTensorStorage(1000),
        sampler=SliceSampler(slice_len=8, traj_key=("collector", "traj_ids"), strict_length=True),
        batch_size=256,
    )
    for batch in collector:
        rb.extend(batch.reshape(-1))
    collector.shutdown()
    wm = model()
    wm.normalizer.load_state_dict(Normalizer.fit(rb[:]).state_dict())
    loss_fn = WorldModelLoss(wm, slice_len=8)
    opt = torch.optim.AdamW(loss_fn.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        sample = rb.sample()
        traj = sample["collector", "traj_ids"].reshape(-1, 8)
        assert (traj == traj[:, :1]).all()  # no window spans two episodes
        loss = sum(v for k, v in loss_fn(sample).items() if k.startswith("loss_"))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) < 0.5 * sum(losses[:5])
    wm.eval()
    planner = MPPI(ModelBasedEnv(wm, "Pendulum-v1", real_context=4), horizon=5, num_samples=16)
    out = GymEnv("Pendulum-v1").rollout(5, policy=planner)
    assert out["action"].shape == (5, 1) and out["action"].abs().max() <= 2.0
