from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict

import tdm_mbrl.decode as decode
from tdm_mbrl.baselines import MLPDynamics
from tdm_mbrl.dynamics import CHECKPOINT_FORMAT, DynamicsModel, load_checkpoint
from tdm_mbrl.normalizer import Normalizer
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


# Data far from the identity normalizer's assumptions: non-zero means, non-unit stds.
OBS_MEAN, OBS_STD = torch.tensor([1.5, -2.0, 0.3]), torch.tensor([0.5, 3.0, 1.7])
ACT_MEAN, ACT_STD = torch.tensor([-0.7, 2.0]), torch.tensor([2.5, 0.4])


def fitted_normalizer(seed: int = 0) -> Normalizer:
    g = torch.Generator().manual_seed(seed)
    obs = OBS_MEAN + OBS_STD * torch.randn(16, 10, 3, generator=g)
    nxt = obs + 0.1 * torch.randn(16, 10, 3, generator=g) + torch.tensor([0.05, -0.2, 0.0])
    act = ACT_MEAN + ACT_STD * torch.randn(16, 10, 2, generator=g)
    td = TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): nxt}, batch_size=[16, 10]
    )
    norm = Normalizer.fit(td)
    assert not torch.allclose(norm.obs_mean, torch.zeros(3), atol=0.1)
    assert not torch.allclose(norm.delta_std, torch.ones(3), atol=0.1)
    return norm


def trained_like_model(layout: str = "step", pos: str = "rope") -> TransformerWorldModel:
    """A small model with a fitted, non-identity normalizer and weights moved off their init."""
    model = small_model(layout, pos)
    model.normalizer.load_state_dict(fitted_normalizer().state_dict())
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    return model


def history(t: int, h: int, seed: int) -> tuple[torch.Tensor, ...]:
    """A real history ``(1, t)``, part of it left padding, and 6 candidates ``(6, h)``."""
    gen = torch.Generator().manual_seed(seed)
    obs = OBS_MEAN + OBS_STD * torch.randn(1, t, 3, generator=gen)
    act = ACT_MEAN + ACT_STD * torch.randn(1, t - 1, 2, generator=gen)
    mask = torch.ones(1, t, dtype=torch.bool)
    mask[:, : max(0, t - 3) // 2] = False
    actions = ACT_MEAN + ACT_STD * torch.randn(6, h, 2, generator=gen)
    return obs, act, actions, mask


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
    model = trained_like_model(layout, pos)
    obs, act, actions, mask = history(t, h, seed=t * 100 + h)
    fast = model.imagine(obs, act, actions, mask)
    slow = model.imagine(obs, act, actions, mask, reference=True)
    assert fast.shape == (6, h, 3)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)
    # The comparison is not trivial: the rollouts move far from the current state.
    assert float((slow - obs[:, -1:]).abs().max()) > 0.1


@pytest.mark.parametrize("layout,pos", VARIANTS)
def test_kv_cache_equality_check_catches_shifted_positions(layout, pos, monkeypatch):
    # Mutation check: with every imagined token one position later than it should be, the
    # cached rollout must differ clearly from re-encoding, so the test above would fail.
    model = trained_like_model(layout, pos)
    obs, act, actions, mask = history(3, 5, seed=7)  # fits the window: all steps cached
    slow = model.imagine(obs, act, actions, mask, reference=True)
    torch.testing.assert_close(model.imagine(obs, act, actions, mask), slow, atol=1e-5, rtol=1e-5)
    correct = decode._imagined_positions
    monkeypatch.setattr(decode, "_imagined_positions", lambda last, h: correct(last, h) + 1)
    broken = model.imagine(obs, act, actions, mask)
    assert float((broken - slow).abs().max()) > 1e-2  # a thousand times the tolerance


@pytest.mark.parametrize("layout,pos", VARIANTS)
@pytest.mark.parametrize("t,h", [(4, 3), (8, 12)])  # on the cache; past the window
def test_batched_imagine_equals_one_history_at_a_time(layout, pos, t, h):
    # B histories x N candidates in one pass give each history's own rollout, with each
    # history's padding (a fresh episode next to a long one) and positions kept apart.
    model = trained_like_model(layout, pos)
    b, n = 3, 4
    g = torch.Generator().manual_seed(5)
    obs, act = torch.randn(b, t, 3, generator=g), torch.randn(b, t - 1, 2, generator=g)
    mask = torch.ones(b, t, dtype=torch.bool)
    mask[1, : t - 2] = False  # a history with only two real steps
    actions = torch.randn(b, n, h, 2, generator=g)
    batched = model.imagine(obs, act, actions, mask)
    assert batched.shape == (b, n, h, 3)
    slow = model.imagine(obs, act, actions, mask, reference=True)
    torch.testing.assert_close(batched, slow, atol=1e-5, rtol=1e-5)
    for i in range(b):
        one = model.imagine(obs[i : i + 1], act[i : i + 1], actions[i], mask[i : i + 1])
        torch.testing.assert_close(batched[i], one, atol=1e-5, rtol=1e-5)
    assert float((batched[0] - batched[1]).abs().max()) > 1e-3  # histories are not mixed up


@pytest.mark.parametrize("b, n", [(3, 500), (1, 1100)])  # whole histories; candidate slices
def test_imagine_in_passes_equals_one_pass(b, n):
    # On a CPU imagine decodes at most 1024 candidates per pass.
    model = trained_like_model("step", "rope")
    g = torch.Generator().manual_seed(9)
    obs, act = torch.randn(b, 4, 3, generator=g), torch.randn(b, 3, 2, generator=g)
    actions = torch.randn(b, n, 3, 2, generator=g)
    whole = model.imagine(obs, act, actions)
    for i in range(b):
        for c in range(0, n, 400):  # one pass each
            part = model.imagine(obs[i : i + 1], act[i : i + 1], actions[i : i + 1, c : c + 400])
            torch.testing.assert_close(whole[i : i + 1, c : c + 400], part, atol=1e-6, rtol=1e-6)


def test_a_diverging_candidate_leaves_the_other_passes_alone():
    # Every pass decodes into the same cache buffers: a NaN that one pass wrote must not be
    # read (masked, but 0 * NaN is NaN) by the candidates of the next.
    model = trained_like_model("step", "rope")
    g = torch.Generator().manual_seed(9)
    obs, act = torch.randn(1, 4, 3, generator=g), torch.randn(1, 3, 2, generator=g)
    actions = torch.randn(1, 1100, 3, 2, generator=g)
    actions[0, 0] = float("nan")  # the first candidate of the first pass diverges
    whole = model.imagine(obs, act, actions)
    assert whole[0, 0].isnan().all() and whole[0, 1:].isfinite().all()
    torch.testing.assert_close(whole[:, 1024:], model.imagine(obs, act, actions[:, 1024:]))


def test_folded_decode_follows_weight_updates_and_inference_mode():
    # The folded weights are cached; an optimizer step (in place) must refresh them.
    model = trained_like_model("step", "rope")
    obs, act, actions, mask = history(4, 5, seed=3)
    before = model.imagine(obs, act, actions, mask)
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(1.1)
    after = model.imagine(obs, act, actions, mask)
    torch.testing.assert_close(after, model.imagine(obs, act, actions, mask, reference=True))
    assert float((after - before).abs().max()) > 1e-3
    with torch.inference_mode():  # weights made here keep no version counter
        fresh = TransformerWorldModel(model.config)
        fresh.load_state_dict(model.state_dict())
        torch.testing.assert_close(fresh.imagine(obs, act, actions, mask), after)


def test_imagine_in_training_mode_with_dropout_is_the_reference():
    # The fast decode has no dropout: in training mode imagine re-encodes, drawing the same
    # dropout as the reference rollout.
    model = small_model("interleaved", "learned", dropout=0.2).train()
    obs, act, actions, mask = history(4, 3, seed=4)
    torch.manual_seed(1)
    got = model.imagine(obs, act, actions, mask)
    torch.manual_seed(1)
    torch.testing.assert_close(got, model.imagine(obs, act, actions, mask, reference=True))
    torch.manual_seed(2)
    assert float((model.imagine(obs, act, actions, mask) - got).abs().max()) > 1e-4  # dropout


def test_batched_imagine_refuses_a_history_count_that_does_not_match():
    model = small_model()
    with pytest.raises(ValueError, match="one history per batch element"):
        model.imagine(torch.randn(2, 3, 3), torch.randn(2, 2, 2), torch.randn(3, 4, 5, 2))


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
    assert model.in_keys == ["observation", "action", ("collector", "mask")] and model.out_keys == [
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
    model = trained_like_model("interleaved", "learned")
    path = tmp_path / "m.pt"
    model.save(path, env_id="Pendulum-v1")
    loaded = TransformerWorldModel.load(path)
    assert loaded.config == model.config
    assert loaded.checkpoint_extra == {"env_id": "Pendulum-v1"}
    obs, act = OBS_MEAN + torch.randn(2, 8, 3), ACT_MEAN + torch.randn(2, 8, 2)
    torch.testing.assert_close(loaded.predict_next(obs, act), model.predict_next(obs, act))
    for name, buf in model.normalizer.state_dict().items():
        torch.testing.assert_close(loaded.normalizer.state_dict()[name], buf)
    ckpt = load_checkpoint(path)
    assert ckpt["format"] == CHECKPOINT_FORMAT
    assert ckpt["config"] == dataclasses.asdict(model.config)  # every field, heads' too
    assert ckpt["kind"] == "TransformerWorldModel" and "train_state" not in ckpt


def test_base_class_load_dispatches_on_the_kind(tmp_path):
    small_model().save(tmp_path / "t.pt")
    MLPDynamics(3, 2, hidden=8, layers=1).save(tmp_path / "m.pt")
    assert type(DynamicsModel.load(tmp_path / "t.pt")) is TransformerWorldModel
    assert type(DynamicsModel.load(tmp_path / "m.pt")) is MLPDynamics


def test_wrong_kind_is_named(tmp_path):
    MLPDynamics(3, 2, hidden=8, layers=1).save(tmp_path / "m.pt")
    with pytest.raises(ValueError, match="kind MLPDynamics, not TransformerWorldModel"):
        TransformerWorldModel.load(tmp_path / "m.pt")


def test_corrupt_and_mismatched_checkpoints_raise_clearly(tmp_path):
    model = small_model()
    path = tmp_path / "m.pt"
    model.save(path)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="truncated, corrupt"):
        TransformerWorldModel.load(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ValueError, match=f"is not a {CHECKPOINT_FORMAT} checkpoint"):
        TransformerWorldModel.load(foreign)
    old = tmp_path / "old.pt"
    torch.save({"format": "tdm_mbrl.TransformerWorldModel/1", "config": {}}, old)
    with pytest.raises(ValueError, match="format is 'tdm_mbrl.TransformerWorldModel/1'"):
        DynamicsModel.load(old)
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["n_embd"] = 64
    mismatched = tmp_path / "mismatched.pt"
    torch.save(ckpt, mismatched)
    with pytest.raises(ValueError, match="does not match its config"):
        TransformerWorldModel.load(mismatched)
    ckpt["config"]["colour"] = "red"
    torch.save(ckpt, mismatched)
    with pytest.raises(ValueError, match="unknown fields"):
        TransformerWorldModel.load(mismatched)
    with pytest.raises(FileNotFoundError):
        TransformerWorldModel.load(tmp_path / "missing.pt")


def test_checkpoint_with_pickled_code_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "config": {}, "payload": object()}, path)
    with pytest.raises(ValueError, match="corrupt or not a torch file"):
        TransformerWorldModel.load(path)


def test_extra_must_be_json(tmp_path):
    with pytest.raises(TypeError, match="JSON-able"):
        small_model().save(tmp_path / "m.pt", data=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_training_checkpoint_with_train_state_loads_as_a_model(tmp_path):
    # What the training loop writes as last.pt: the model plus everything needed to resume.
    model = trained_like_model()
    opt = model.configure_optimizers(0.1, 1e-3, (0.9, 0.95), "cpu")
    obs, act = OBS_MEAN + torch.randn(2, 8, 3), ACT_MEAN + torch.randn(2, 8, 2)
    model.predict_delta(obs, act).square().mean().backward()
    opt.step()
    gen = torch.Generator().manual_seed(3)
    history = {"train_loss": [(1, 0.5), (2, 0.25)], "val_loss": [(2, 0.3)], "best_val": math.inf}
    train_state = {"optimizer": opt.state_dict(), "generator": gen.get_state(), "step": 2}
    path = tmp_path / "ckpt" / "last.pt"  # the folder is created
    model.save(path, train_state={**train_state, "history": history}, step=2)
    loaded = TransformerWorldModel.load(path)
    assert loaded.checkpoint_extra == {"step": 2}
    torch.testing.assert_close(loaded.predict_next(obs, act), model.predict_next(obs, act))
    state = load_checkpoint(path)["train_state"]
    assert state["step"] == 2 and state["history"] == history
    resumed = torch.Generator()
    resumed.set_state(state["generator"])
    assert torch.equal(torch.rand(4, generator=resumed), torch.rand(4, generator=gen))
    opt2 = loaded.configure_optimizers(0.1, 1e-3, (0.9, 0.95), "cpu")
    opt2.load_state_dict(state["optimizer"])
    assert opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]


def test_save_is_atomic(tmp_path, monkeypatch):
    model = small_model()
    path = tmp_path / "m.pt"
    model.save(path, version=1)
    model.save(path, version=2)  # overwrites in place
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # no temporary file left

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        model.save(path, version=3)
    # A write that dies keeps the previous checkpoint intact and leaves nothing behind.
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]
    assert TransformerWorldModel.load(path).checkpoint_extra == {"version": 2}


def test_forward_honours_in_and_out_keys_and_refuses_flat_steps():
    from tensordict import TensorDict

    torch.manual_seed(0)
    m = TransformerWorldModel(WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1, n_embd=16))
    obs, act = torch.randn(2, 5, 3), torch.randn(2, 5, 1)
    default = m(TensorDict({"observation": obs, "action": act}, [2, 5]))["next", "observation"]
    m.in_keys, m.out_keys = ["x", "u", "valid"], ["x_next"]
    renamed = m(TensorDict({"x": obs, "u": act}, [2, 5]))["x_next"]
    torch.testing.assert_close(renamed, default)
    with pytest.raises(ValueError, match="time dimension"):
        m(TensorDict({"x": obs[0], "u": act[0]}, [5]))  # flat [N] steps, not one sequence
