"""The k-step loss on the transformer's differentiable KV cache equals the re-encoding one.

``WorldModelLoss(kstep=k)`` rolls the model open loop over the last k steps of each window
with :meth:`TransformerWorldModel.open_loop`, which encodes the real prefix once and decodes
one token (two, interleaved) per rolled step. The same loss with the rollout re-encoding the
growing sequence with ``predict_next`` at every step (:func:`reencoded_open_loop`, written out
here) must agree with it, in value and in the gradients of every parameter, in float64 to near
rounding.
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.baselines import MLPDynamics
from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.normalizer import Normalizer
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

WINDOW = 6
OBS, ACT = 3, 2


# Tiny tensors: threads only add overhead and scheduling noise.
pytestmark = pytest.mark.usefixtures("one_thread")


def windows(b: int = 4, t: int = WINDOW, pad: list[int] | None = None, seed: int = 0) -> TensorDict:
    """Windows ``[B, T]`` of off-centre data; ``pad[i]`` left-padded steps in row i, with
    garbage in them."""
    g = torch.Generator().manual_seed(seed)
    obs = 2.0 + 1.5 * torch.randn(b, t, OBS, generator=g, dtype=torch.float64)
    act = -1.0 + 0.5 * torch.randn(b, t, ACT, generator=g, dtype=torch.float64)
    nxt = obs + 0.3 * torch.randn(b, t, OBS, generator=g, dtype=torch.float64)
    td = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [b, t])
    if pad is not None:
        mask = torch.arange(t) >= torch.tensor(pad)[:, None]  # (B, T)
        td["observation"][~mask] = 20.0
        td["action"][~mask] = -20.0
        td[MASK_KEY] = mask
    return td


def model_like(layout: str, pos: str, dropout: float = 0.0, **cfg) -> TransformerWorldModel:
    """A float64 model with weights off their init and a fitted, far-from-identity normalizer."""
    torch.manual_seed(0)
    sizes = dict(context_length=WINDOW, n_layer=2, n_head=2, n_embd=16) | cfg
    config = WorldModelConfig(OBS, ACT, layout=layout, pos=pos, dropout=dropout, **sizes)
    model = TransformerWorldModel(config).double()
    model.normalizer.load_state_dict(Normalizer.fit(windows(8, seed=1)).state_dict())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return model


def reencoded_open_loop(model, obs, action, actions, mask=None) -> torch.Tensor:
    """``open_loop`` written out: x_T..x_{T+H-1} ``(B, H, O)``, the growing sequence
    re-encoded with ``predict_next`` at every step, with gradients."""
    seq, preds = obs, []
    for k in range(actions.shape[1]):
        i = obs.shape[1] - 1 + k  # the step whose action is fed
        act = torch.cat([action, actions[:, : k + 1]], dim=1)  # u_0..u_i
        m = None if mask is None else mask[:, : i + 1]
        preds.append(model.predict_next(seq, act, m)[:, -1])  # x_{i+1}
        seq = torch.cat([seq, preds[-1][:, None]], dim=1)
    return torch.stack(preds, dim=1)


def loss_and_grads(
    model, td: TensorDict, reencode: bool = False, **kwargs
) -> tuple[torch.Tensor, dict]:
    """The k-step loss and its gradients, its rollout the model's ``open_loop`` or, with
    ``reencode``, :func:`reencoded_open_loop`."""
    model.zero_grad(set_to_none=True)
    loss_fn = WorldModelLoss(model, **kwargs)
    if reencode:
        model.open_loop = functools.partial(reencoded_open_loop, model)  # shadows the method
    try:
        out = loss_fn(td)
    finally:
        model.__dict__.pop("open_loop", None)
    out["loss_kstep"].backward()
    return out["loss_kstep"].detach(), {n: p.grad for n, p in model.named_parameters()}


def assert_same_loss_and_grads(model, td: TensorDict, **kwargs) -> None:
    cached, g_cached = loss_and_grads(model, td, **kwargs)
    reencoded, g_ref = loss_and_grads(model, td, reencode=True, **kwargs)
    torch.testing.assert_close(cached, reencoded, atol=1e-12, rtol=1e-10)
    assert g_cached.keys() == g_ref.keys()
    for name, grad in g_ref.items():
        if grad is None:  # a parameter the k-step loss never reads (none today)
            assert g_cached[name] is None, name
            continue
        torch.testing.assert_close(g_cached[name], grad, atol=1e-12, rtol=1e-9, msg=name)
    assert any(g is not None and g.abs().sum() > 0 for g in g_ref.values())


PADS = {"none": None, "left": [0, 1, 3, WINDOW - 1]}  # padding into the rolled steps, too


@pytest.mark.parametrize("layout", ["step", "interleaved"])
@pytest.mark.parametrize("pos", ["rope", "learned"])
@pytest.mark.parametrize("padding", list(PADS))
@pytest.mark.parametrize("kstep", [1, 3, WINDOW - 1])
def test_cached_kstep_loss_and_gradients_equal_reencoding(layout, pos, padding, kstep):
    model = model_like(layout, pos)
    assert_same_loss_and_grads(model, windows(pad=PADS[padding]), kstep=kstep)


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_cached_kstep_loss_equals_reencoding_in_training_mode_and_any_reduction(reduction):
    # Training mode without dropout: every dropout is the identity, so the paths still agree
    # (with dropout > 0 each token's dropout is drawn once on the cache and anew at every
    # re-encoding, so values differ; see test_cached_kstep_loss_trains_with_dropout).
    model = model_like("interleaved", "learned").train()
    td = windows(pad=[2, 0, 4, 1])
    assert_same_loss_and_grads(model, td, kstep=4, kstep_weight=2.5, reduction=reduction)


def test_cached_kstep_loss_on_flat_slices_and_a_context_longer_than_the_window():
    model = model_like("step", "rope", context_length=2 * WINDOW)  # windows shorter than it
    flat = windows(pad=[0, 2, 1, 5]).reshape(-1)
    assert_same_loss_and_grads(model, flat, slice_len=WINDOW, kstep=2)


def test_cached_kstep_loss_trains_with_dropout():
    """With dropout in training mode the cached loss is stochastic but finite and gives
    gradients; in eval mode it equals the re-encoding loss again."""
    model = model_like("interleaved", "rope", dropout=0.1, reward=True).train()
    td = windows(pad=[0, 1, 2, 3])
    td["next", "reward"] = torch.randn(4, WINDOW, 1, dtype=torch.float64)
    loss, grads = loss_and_grads(model, td, kstep=3)
    assert torch.isfinite(loss)
    assert all(torch.isfinite(g).all() for g in grads.values() if g is not None)
    model.eval()
    assert_same_loss_and_grads(model, td, kstep=3)


def test_open_loop_equals_predict_next_reencoding_with_garbage_in_padding():
    model = model_like("interleaved", "rope").eval()
    td = windows(pad=[0, 2, 4, 5])
    obs, act, mask = td["observation"], td["action"], td[MASK_KEY]
    t = 3  # real prefix x_0..x_2, then 3 rolled steps
    pred = model.open_loop(obs[:, :t], act[:, : t - 1], act[:, t - 1 :], mask)
    seq, ref = obs[:, :t], []
    for i in range(t - 1, WINDOW):
        ref.append(model.predict_next(seq, act[:, : i + 1], mask[:, : i + 1])[:, -1])
        seq = torch.cat([seq, ref[-1][:, None]], dim=1)
    torch.testing.assert_close(pred, torch.stack(ref, dim=1), atol=1e-12, rtol=1e-10)
    # A mask of the real prefix only: the rolled steps are real.
    short = model.open_loop(obs[:, :t], act[:, : t - 1], act[:, t - 1 :], mask[:, :t])
    full = torch.cat([mask[:, :t], mask.new_ones(4, WINDOW - t)], dim=1)
    torch.testing.assert_close(
        short, model.open_loop(obs[:, :t], act[:, : t - 1], act[:, t - 1 :], full)
    )


def test_open_loop_refuses_a_rollout_past_the_context_and_bad_shapes():
    model = model_like("step", "rope")
    obs, act = torch.zeros(2, 3, OBS, dtype=torch.float64), torch.zeros(2, 2, ACT).double()
    with pytest.raises(ValueError, match="more than context_length=6"):
        model.open_loop(obs, act, torch.zeros(2, 5, ACT, dtype=torch.float64))
    with pytest.raises(ValueError, match="expected obs"):
        model.open_loop(obs, act[:, :1], torch.zeros(2, 2, ACT, dtype=torch.float64))


def test_a_model_without_open_loop_rolls_with_the_reencoding_reference():
    torch.manual_seed(0)
    model = MLPDynamics(OBS, ACT, hidden=8, layers=1).double()
    assert not hasattr(model, "open_loop")
    td = windows(pad=[0, 1, 3, 2])
    loss, grads = loss_and_grads(model, td, kstep=3)
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    # The Markov model's rollout written out: x_{i+1} = f(x_i, u_i) from x_start.
    obs, act, nxt, mask = td["observation"], td["action"], td["next", "observation"], td[MASK_KEY]
    norm, x, total = model.normalizer, obs[:, 3], 0.0
    for i in range(3, WINDOW):
        x = model.predict_next(x[:, None], act[:, i : i + 1])[:, 0]
        err = ((norm.norm_obs(x) - norm.norm_obs(nxt[:, i])) ** 2).mean(-1)
        total = total + (err * mask[:, i]).sum() / mask[:, i].sum()
    torch.testing.assert_close(loss, (total / 3).detach())


@pytest.mark.parametrize("reencode", [False, True])
def test_a_row_whose_rollout_would_start_in_padding_does_not_count(reencode):
    # Row 1's episode begins inside the rolled steps: its x_start is padding, so a rollout
    # from it would chain from garbage. The loss is that of the other rows alone.
    model = model_like("step", "rope")
    td = windows(pad=[0, WINDOW - 2, 1, 0])  # start = WINDOW - 3 for kstep 3
    keep = torch.tensor([0, 2, 3])
    loss, _ = loss_and_grads(model, td, reencode, kstep=3)
    alone, _ = loss_and_grads(model, td[keep], reencode, kstep=3)
    torch.testing.assert_close(loss, alone, atol=1e-12, rtol=1e-10)
    td["next", "observation"][1, -2:] += 100.0  # nor do its real targets
    moved, _ = loss_and_grads(model, td, reencode, kstep=3)
    torch.testing.assert_close(moved, loss, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("kstep", [WINDOW, WINDOW + 2])
def test_kstep_as_long_as_the_window_raises_a_clear_error(kstep):
    loss_fn = WorldModelLoss(model_like("step", "rope"), kstep=kstep)
    msg = rf"kstep={kstep} must be shorter than the window \({WINDOW} steps\)"
    with pytest.raises(ValueError, match=msg):
        loss_fn(windows())
