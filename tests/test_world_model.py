from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

VARIANTS = [(layout, pos) for layout in ("step", "interleaved") for pos in ("rope", "learned")]


def small_model(layout: str = "step", pos: str = "rope", **kw) -> TransformerWorldModel:
    torch.manual_seed(0)
    cfg = WorldModelConfig(
        obs_dim=3,
        action_dim=2,
        context_length=8,
        n_layer=2,
        n_embd=32,
        layout=layout,
        pos=pos,
        **kw,
    )
    return TransformerWorldModel(cfg).eval()


def test_defaults_are_the_paper_size():
    cfg = WorldModelConfig(obs_dim=3, action_dim=1)
    assert (cfg.n_embd, cfg.n_head, cfg.n_layer) == (128, 4, 3)
    assert cfg.layout == "step"


@pytest.mark.parametrize("layout,pos", VARIANTS)
def test_causal(layout, pos):
    model = small_model(layout, pos)
    obs, act = torch.randn(2, 8, 3), torch.randn(2, 8, 2)
    base = model.predict_next(obs, act)
    for t in range(8):
        o2, a2 = obs.clone(), act.clone()
        o2[:, t] += 3.0
        a2[:, t] -= 3.0
        out = model.predict_next(o2, a2)
        torch.testing.assert_close(out[:, :t], base[:, :t])  # earlier predictions unchanged
        assert (out[:, t] - base[:, t]).abs().max() > 1e-4  # step t itself is seen


@pytest.mark.parametrize("layout,pos", VARIANTS)
def test_action_of_step_t_is_seen_before_predicting_next_state(layout, pos):
    model = small_model(layout, pos)
    obs, act = torch.randn(1, 5, 3), torch.randn(1, 5, 2)
    act2 = act.clone()
    act2[:, -1] += 2.0
    assert (
        model.predict_next(obs, act)[:, -1] - model.predict_next(obs, act2)[:, -1]
    ).abs().max() > 1e-4


@pytest.mark.parametrize("layout,pos", VARIANTS)
def test_left_padding_is_masked(layout, pos):
    model = small_model(layout, pos)
    obs, act = torch.randn(1, 5, 3), torch.randn(1, 5, 2)
    garbage_o, garbage_a = 100 * torch.randn(1, 3, 3), 100 * torch.randn(1, 3, 2)
    mask = torch.tensor([[False] * 3 + [True] * 5])
    padded = model.predict_next(
        torch.cat([garbage_o, obs], 1), torch.cat([garbage_a, act], 1), mask
    )
    torch.testing.assert_close(padded[:, 3:], model.predict_next(obs, act), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("layout,pos", VARIANTS)
@pytest.mark.parametrize("t,h", [(1, 5), (4, 3), (4, 12), (8, 4), (11, 6)])
def test_kv_cache_imagination_equals_reencoding(layout, pos, t, h):
    model = small_model(layout, pos)
    gen = torch.Generator().manual_seed(t * 100 + h)
    obs, act = torch.randn(1, t, 3, generator=gen), torch.randn(1, t - 1, 2, generator=gen)
    mask = torch.ones(1, t, dtype=torch.bool)
    mask[:, : max(0, t - 3) // 2] = False  # part of the history is left padding
    actions = torch.randn(6, h, 2, generator=gen)
    fast = model.imagine(obs, act, actions, mask)
    slow = DynamicsModel.imagine(model, obs, act, actions, mask)
    assert fast.shape == (6, h, 3)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)


def test_imagine_accepts_one_history_per_candidate():
    model = small_model()
    obs, act, actions = torch.randn(4, 3, 3), torch.randn(4, 2, 2), torch.randn(4, 5, 2)
    batched = model.imagine(obs, act, actions)
    for i in range(4):
        torch.testing.assert_close(
            batched[i : i + 1], model.imagine(obs[i : i + 1], act[i : i + 1], actions[i : i + 1])
        )


def test_tensordict_interface_with_extra_batch_dims():
    model = small_model()
    td = TensorDict(
        {"observation": torch.randn(2, 3, 8, 3), "action": torch.randn(2, 3, 8, 2)},
        batch_size=[2, 3, 8],
    )
    out = model(td)
    assert out["next", "observation"].shape == (2, 3, 8, 3)
    torch.testing.assert_close(
        out["next", "observation"][1, 2],
        model.predict_next(td["observation"][1, 2][None], td["action"][1, 2][None])[0],
    )
    assert model.in_keys == ["observation", "action"] and model.out_keys == [
        ("next", "observation")
    ]


def test_wrong_dimensions_are_named():
    model = small_model()
    with pytest.raises(ValueError, match="observation has last dimension 4"):
        model.predict_next(torch.randn(1, 3, 4), torch.randn(1, 3, 2))
    with pytest.raises(ValueError, match="action has last dimension 1"):
        model.imagine(torch.randn(1, 2, 3), torch.randn(1, 1, 2), torch.randn(5, 4, 1))
    with pytest.raises(ValueError, match="longer than context_length"):
        model.predict_next(torch.randn(1, 9, 3), torch.randn(1, 9, 2))
    with pytest.raises(ValueError, match="divisible"):
        WorldModelConfig(obs_dim=3, action_dim=1, n_embd=30, n_head=4)


def test_save_load_round_trip(tmp_path):
    model = small_model("interleaved", "learned")
    model.normalizer.obs_mean.fill_(0.5)
    path = tmp_path / "m.pt"
    model.save(path, env_id="Pendulum-v1")
    loaded = TransformerWorldModel.load(path)
    assert loaded.config == model.config
    assert loaded.checkpoint_extra["env_id"] == "Pendulum-v1"
    obs, act = torch.randn(2, 8, 3), torch.randn(2, 8, 2)
    torch.testing.assert_close(loaded.predict_next(obs, act), model.predict_next(obs, act))
    torch.testing.assert_close(loaded.normalizer.obs_mean, torch.full((3,), 0.5))


def test_corrupt_and_mismatched_checkpoints_raise_clearly(tmp_path):
    model = small_model()
    path = tmp_path / "m.pt"
    model.save(path)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="corrupt"):
        TransformerWorldModel.load(corrupt)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="is not a"):
        TransformerWorldModel.load(foreign)
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["n_embd"] = 64
    mismatched = tmp_path / "mismatched.pt"
    torch.save(ckpt, mismatched)
    with pytest.raises(ValueError, match="does not match its config"):
        TransformerWorldModel.load(mismatched)
    with pytest.raises(FileNotFoundError):
        TransformerWorldModel.load(tmp_path / "missing.pt")


def test_checkpoint_with_pickled_code_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save(
        {"format": "tdm_mbrl.TransformerWorldModel/1", "config": {}, "payload": object()}, path
    )
    with pytest.raises(ValueError, match="corrupt or not a torch file"):
        TransformerWorldModel.load(path)
