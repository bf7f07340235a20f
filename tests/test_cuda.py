"""The planning path on a CUDA device: same values as on the CPU, no host sync in the decode
loop. Skipped without a GPU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdm_mbrl import TransformerWorldModel, WorldModelConfig, decode
from tdm_mbrl.controllers import MPPI, run_closed_loop
from tdm_mbrl.envs import ModelBasedEnv

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
ENV = "Pendulum-v1"


def model(device: str, layout: str = "step") -> TransformerWorldModel:
    torch.manual_seed(0)
    config = WorldModelConfig(
        obs_dim=3, action_dim=1, context_length=32, n_layer=2, n_head=4, n_embd=64, layout=layout
    )
    return TransformerWorldModel(config).to(device).eval()


def test_batched_imagine_on_cuda_equals_cpu():
    g = torch.Generator().manual_seed(1)
    obs, act = torch.randn(4, 8, 3, generator=g), torch.randn(4, 7, 1, generator=g)
    actions = torch.randn(4, 64, 20, 1, generator=g)
    cpu = model("cpu").imagine(obs, act, actions)
    gpu = model("cuda").imagine(obs.cuda(), act.cuda(), actions.cuda())
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("layout", ["step", "interleaved"])
def test_decode_loop_has_no_host_sync(layout, monkeypatch):
    m = model("cuda", layout)
    obs, act = torch.randn(2, 8, 3, device="cuda"), torch.randn(2, 7, 1, device="cuda")
    actions = torch.randn(2, 32, 20, 1, device="cuda")
    m.imagine(obs, act, actions)  # folds the weights
    steps = decode.decode_steps
    seen = []

    def strict(*args, **kwargs):
        torch.cuda.set_sync_debug_mode("error")
        try:
            seen.append(steps(*args, **kwargs))
        finally:
            torch.cuda.set_sync_debug_mode("default")
        return seen[-1]

    monkeypatch.setattr(decode, "decode_steps", strict)
    out = m.imagine(obs, act, actions)
    assert seen and out.shape == (2, 32, 20, 3)


def test_batched_mppi_closed_loop_on_cuda_equals_serial():
    # (CUDA generators draw other numbers than CPU ones for the same seed: compare on CUDA.)
    env = ModelBasedEnv(model("cuda"), ENV, device="cuda", real_context=8)

    def run(num_envs: int):
        policy = MPPI(env, horizon=10, num_samples=64, noise_sigma=2.0)
        return run_closed_loop(ENV, policy, "0-3", max_steps=10, progress=False, num_envs=num_envs)

    np.testing.assert_allclose(run(4).returns, run(1).returns, rtol=1e-4, atol=1e-3)
