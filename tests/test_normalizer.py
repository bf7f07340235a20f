"""The normalizer's invariant dimensions: HalfCheetah's x is never a model input."""

from __future__ import annotations

import pytest
import torch

from tdm_mbrl.baselines import MLPDynamics, ProbabilisticEnsemble
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.envs import collect, get_task
from tdm_mbrl.normalizer import Normalizer, fit_normalizer
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig


def test_half_cheetah_data_hides_x_from_every_model():
    assert get_task("HalfCheetah-v5").invariant_obs == (0,)
    store = collect("HalfCheetah-v5", 3, horizon=12, num_workers=1, progress=False)
    norm = fit_normalizer(store)
    assert norm.invariant_obs == (0,) and norm.obs_std[0] > 0  # x is still scored
    obs, act = store.episodes()["observation"][:, :8], store.episodes()["action"][:, :8]
    shifted = obs.clone()
    shifted[..., 0] += 1000.0  # a cheetah far down the track
    cfg = WorldModelConfig(obs_dim=18, action_dim=6, n_layer=1, n_head=2, n_embd=16)
    models = [
        TransformerWorldModel(cfg),
        MLPDynamics(18, 6, hidden=16, layers=1),
        ProbabilisticEnsemble(2, 18, 6, hidden=16, layers=1),
    ]
    for model in models:
        for m in getattr(model, "members", [model]):
            m.normalizer.load_state_dict(norm.state_dict())
        with torch.no_grad():
            a, b = model.predict_next(obs, act), model.predict_next(shifted, act)
        # Same dynamics wherever it is: the prediction moves with x, by exactly the shift.
        torch.testing.assert_close(b[..., 1:], a[..., 1:])
        torch.testing.assert_close(b[..., 0] - a[..., 0], torch.full_like(a[..., 0], 1000.0))


def test_other_tasks_keep_every_input():
    store = collect("Pendulum-v1", 2, horizon=5, num_workers=1, progress=False)
    assert fit_normalizer(store).invariant_obs == ()
    assert "invariant_obs" not in store.meta["identity"]


def test_invariant_dims_travel_in_the_checkpoint_and_a_file_without_them_is_refused(tmp_path):
    model = MLPDynamics(3, 1, hidden=8, layers=1, normalizer=Normalizer(3, 1, invariant_obs=(0,)))
    model.save(tmp_path / "m.pt")
    assert DynamicsModel.load(tmp_path / "m.pt").normalizer.invariant_obs == (0,)
    ckpt = torch.load(tmp_path / "m.pt", weights_only=True)
    del ckpt["state_dict"]["normalizer.obs_keep"]
    torch.save(ckpt, tmp_path / "short.pt")
    with pytest.raises(ValueError, match="1 tensors missing: normalizer.obs_keep"):
        DynamicsModel.load(tmp_path / "short.pt")


def test_invariant_dims_out_of_range_are_an_error():
    with pytest.raises(ValueError, match="out of range"):
        Normalizer(3, 1, invariant_obs=(3,))
