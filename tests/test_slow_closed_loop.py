"""End to end: data, training, and learned-model MPPI against exact-dynamics MPPI (slow)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdm_mbrl.cache import train_or_load
from tdm_mbrl.controllers import MPPI, RandomPolicy, run_closed_loop
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics, collect
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


@pytest.mark.slow
def test_learned_mppi_swings_up_like_exact_mppi(tmp_path):
    cfg = WorldModelConfig(obs_dim=3, action_dim=1, context_length=32, n_layer=2, n_embd=64)
    train = TrainConfig(steps=1500, warmup_steps=100, val_every=500, progress=False)
    store = collect("Pendulum-v1", 500, path=tmp_path / "data", progress=False)
    torch.manual_seed(0)
    model, _ = train_or_load(TransformerWorldModel(cfg), store, train, tmp_path / "models")
    planner = dict(horizon=20, num_samples=200, temperature=0.2, noise_sigma=2.0, seed=0)
    seeds = "0-3"
    learned = run_closed_loop(
        "Pendulum-v1",
        MPPI(ModelBasedEnv(model, "Pendulum-v1", real_context=8), **planner),
        seeds,
        progress=False,
    )
    exact = run_closed_loop(
        "Pendulum-v1",
        MPPI(ModelBasedEnv(PendulumDynamics(), "Pendulum-v1"), **planner),
        seeds,
        progress=False,
    )
    random = run_closed_loop("Pendulum-v1", RandomPolicy("Pendulum-v1"), seeds, progress=False)
    assert learned.returns.mean() >= 1.1 * exact.returns.mean()  # within 10 % (returns < 0)
    assert learned.returns.mean() > 0.3 * random.returns.mean()
    last = [learned.episode(i)["next", "observation"][-1] for i in range(len(seeds))]
    final_angle = [np.arctan2(x[1].item(), x[0].item()) for x in last]
    assert np.all(np.abs(final_angle) < 0.2)  # every episode ends upright
