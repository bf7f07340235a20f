"""The fast path of ``TransformerWorldModel.imagine``: a KV-cached decode with folded weights.

Each real history is encoded once (:func:`encode_history`) and its keys and values copied into
the cache of each of its candidates; each imagined token then decodes against the cache with
every per-token constant folded into the weights (:func:`fold`): the input normalization into
the embeddings, the rotary angles and the attention scale into the q/k projections, the delta
denormalization into the head. One decode serves both token layouts: the ``"step"`` layout
decodes one token per imagined step, the ``"interleaved"`` one the true u_t token and then
the predicted x_{t+1} token. Once history and imagined steps no longer fit in
``context_length`` the window slides, and the rest of the rollout re-encodes (the reference).

It equals the re-encoding reference, :meth:`DynamicsModel._imagine`, to float rounding; the
property test in ``tests/test_properties.py`` checks it over the model's configuration space.

Example:
    >>> import torch
    >>> from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig
    >>> model = TransformerWorldModel(WorldModelConfig(3, 1, n_layer=1, layout="interleaved"))
    >>> obs, act, actions = torch.randn(2, 4, 3), torch.randn(2, 3, 1), torch.randn(2, 8, 5, 1)
    >>> mask = torch.ones(2, 4, dtype=torch.bool)
    >>> with torch.no_grad():
    ...     fast = imagine(model.eval(), obs, act, actions, mask)  # (B, N, H, O)
    ...     slow = model.imagine(obs, act, actions, mask, reference=True)
    >>> fast.shape, torch.allclose(fast, slow, atol=1e-5)
    (torch.Size([2, 8, 5, 3]), True)
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tdm_mbrl.attention import KV, apply_rotary, attention, causal_bias
from tdm_mbrl.dynamics import DynamicsModel

if TYPE_CHECKING:  # annotations only: world_model imports this module
    from tdm_mbrl.world_model import TransformerWorldModel


def imagine(
    model: TransformerWorldModel, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor
) -> Tensor:
    """KV-cached rollout of ``N`` candidate sequences ``(B, N, H, A)`` from each of ``B`` real
    histories ``(B, T, O)``, ``(B, T-1, A)``, ``(B, T)``: ``(B, N, H, O)``.

    While history plus imagined steps fit in ``context_length`` this is the cached decode.
    Beyond that, every further step re-encodes the last ``context_length`` steps, which is
    what the model's semantics require (once the window slides, the history's first steps
    drop out and every kept token's keys change), one history per candidate, so the result
    equals :meth:`DynamicsModel._imagine` in all cases.
    """
    b, t, _ = obs.shape
    _, n, h, a = actions.shape
    length = model.context_length
    # Leading steps that are padding for every history are dropped: they are masked anyway,
    # and without them more imagined steps fit in the window.
    first_real = int(mask.any(0).long().argmax()) if t > 1 else 0
    keep = min(t - first_real, length)  # only the last context_length steps can matter
    if keep < t:
        obs, mask = obs[:, -keep:], mask[:, -keep:]
        action = action[:, action.shape[1] - (keep - 1) :]
        t = keep
    cached = min(h, length - t + 1)  # imagined steps that fit in the window
    preds = _imagine_chunked(model, obs, action, actions[:, :, :cached], mask)  # (B, N, c, O)
    if cached == h:
        return preds
    # The window slides from here on: continue with the exact re-encoding rollout, with
    # one history per candidate.
    m = b * n
    rows = lambda x: x.repeat_interleave(n, dim=0)  # noqa: E731 - (B, ...) -> (M, ...)
    flat = actions.reshape(m, h, a)
    hist_obs = torch.cat([rows(obs), preds.reshape(m, cached, -1)], dim=1)
    hist_act = torch.cat([rows(action), flat[:, :cached]], dim=1)
    hist_mask = torch.cat([rows(mask), mask.new_ones(m, cached)], dim=1)
    rest = DynamicsModel._imagine(
        model, hist_obs, hist_act, flat[:, None, cached:], hist_mask
    )  # (M, 1, H - c, O)
    return torch.cat([preds, rest.view(b, n, h - cached, -1)], dim=2)


def _imagine_chunked(
    model: TransformerWorldModel, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor
) -> Tensor:
    """:func:`_imagine_cached` in passes of at most 1024 candidates on a CPU (all of them on a
    GPU): whole histories while their candidates fit, else slices of one history's
    candidates. On a CPU a pass of ~1000 candidates keeps its KV cache (~7 MB per layer for
    the 2x64 model) in the processor's caches: 20-35 % faster than one huge pass. On a GPU
    bigger passes are better. Every pass decodes into the same cache buffers: fresh ones per
    pass cost page faults that made the decode up to ~15 % slower."""
    b, n = actions.shape[:2]
    rows = 1024 if obs.device.type == "cpu" else 1 << 30
    if b * n <= rows:
        parts = [(slice(0, b), slice(0, n))]
    elif n <= rows:
        per = rows // n
        parts = [(slice(g, g + per), slice(0, n)) for g in range(0, b, per)]
    else:  # one history at a time, its candidates in slices
        parts = [(slice(g, g + 1), slice(c, c + rows)) for g in range(b) for c in range(0, n, rows)]
    cfg = model.config
    slots = sum(_slots(cfg.tokens_per_step, obs.shape[1], actions.shape[2]))  # P + J
    most = max(len(range(b)[g]) * len(range(n)[c]) for g, c in parts)
    shape = (most, cfg.n_head, slots, cfg.n_embd // cfg.n_head)  # (M, h, S, hd)
    store = [(obs.new_empty(shape), obs.new_empty(shape)) for _ in range(cfg.n_layer)]
    preds = [
        _imagine_cached(model, obs[g], action[g], actions[g, c], mask[g], store) for g, c in parts
    ]  # (B_g, N_c, H, O) each: histories in order, and a history's candidate slices in order
    if len(preds) == 1:
        return preds[0]
    if n <= rows:
        return torch.cat(preds)
    per_history = -(-n // rows)
    return torch.cat(
        [torch.cat(preds[g : g + per_history], dim=1) for g in range(0, len(preds), per_history)]
    )


def _slots(tps: int, t: int, h: int) -> tuple[int, int]:
    """Cache slots of a history of ``t`` steps and ``h`` imagined ones, ``tps`` tokens per
    step: the ``P`` history tokens and the ``J`` imagined ones (see :func:`_imagine_cached`);
    the last predicted x is never fed back."""
    return (t - 1) * tps + (tps - 1), h * tps - (tps - 1)


def _imagined_positions(last_pos: Tensor, h: int) -> Tensor:
    """Step positions ``(B, H)`` of imagined steps t..t+H-1 from that of x_t, ``(B, 1)``."""
    return last_pos + torch.arange(h, device=last_pos.device)


def _imagine_cached(
    model: TransformerWorldModel,
    obs: Tensor,
    action: Tensor,
    actions: Tensor,
    mask: Tensor,
    store: list[KV],
) -> Tensor:
    """The cached decode of ``H`` imagined steps that fit in the window: ``(B, N, H, O)``.

    Cache slots, in token order: the ``P`` history tokens (the pairs (x_k, u_k) before the
    current step and, interleaved, the current x_t token), then the ``J`` imagined tokens:
    ``u_t, u_{t+1}, ...`` (``"step"``, J = H) or ``u_t, x_{t+1}, u_{t+1}, ..., u_{t+H-1}``
    (interleaved, J = 2H - 1). Under rotary positions slot s is also the token's position.
    ``store`` holds every layer's cache buffers ``(>= M, h, P + J, hd)``, with whatever a
    previous pass left in them.
    """
    b, t, _ = obs.shape
    _, n, h, _ = actions.shape
    m, cfg = b * n, model.config  # rows of the decode: every candidate of every history
    tps = cfg.tokens_per_step
    prefix, tokens = _slots(tps, t, h)  # P, J
    step_pos = model._step_positions(mask)  # (B, T)
    if model.rotary is not None:
        # Rotary attention depends only on relative positions: shifting each history so
        # that its current step sits at t - 1 changes nothing, and gives every history the
        # same imagined positions, so their rotations can be folded into shared weights.
        step_pos = step_pos + (t - 1 - step_pos[:, -1:])
    hist_mask = torch.cat(
        [mask[:, :-1].repeat_interleave(tps, dim=1), mask[:, -1:].expand(b, tps - 1)], dim=1
    )  # (B, P)
    # Every candidate's cache holds its own copy of its history, then its imagined slots.
    caches = [(kc[:m], vc[:m]) for kc, vc in store]  # (M, h, S, hd) each
    if prefix > 0:  # copy each history into its N caches
        hist_kv = encode_history(model, obs, action, step_pos, hist_mask)
        for (kc, vc), (kb, vb) in zip(caches, hist_kv, strict=True):
            kc.view(b, n, *kc.shape[1:])[:, :, :, :prefix] = kb[:, None]
            vc.view(b, n, *vc.shape[1:])[:, :, :, :prefix] = vb[:, None]
    # The imagined slots start at zero: a slot is read (masked) before it is written, and a
    # stale NaN there would still reach the query (0 * NaN is NaN).
    for kc, vc in caches:
        kc[:, :, prefix:].zero_()
        vc[:, :, prefix:].zero_()
    # bias_q[:, j] is the additive mask of imagined token j (slot P + j) over the cache: it
    # sees the real history and the imagined slots <= its own. Per history, shared by its N
    # candidates.
    full = torch.cat([hist_mask, mask.new_ones(b, tokens)], dim=1)  # (B, S)
    bias_q = causal_bias(full, obs.dtype)[:, 0, prefix:]  # (B, J, S)
    # Every rebased x_t sits at step t - 1, known on the host: the first imagined position
    # says them all, with no device sync.
    first_step = int(_imagined_positions(torch.full((1, 1), t - 1), 1)[0, 0])
    f = folded(model, first_step * tps + tps - 1 if model.rotary is not None else 0, tokens)
    # The action part of every u token at once, (H, M, D), and the constant part of every fed
    # back x token, (H - 1, 1 or M, D); plus the learned step positions.
    d = cfg.n_embd
    tok_u = torch.matmul(actions.reshape(m, h, -1).transpose(0, 1), f.embed_act) + f.act_b
    tok_x = f.obs_b.expand(h - 1, 1, d) if tps == 2 else None
    if model.wpe is not None:
        pe = model.wpe(_imagined_positions(step_pos[:, -1:], h)).transpose(0, 1)  # (H, B, D)
        tok_u = (tok_u.view(h, b, n, d) + pe[:, :, None]).view(h, m, d)
        if tok_x is not None:  # x_{t+k} is at step t + k, the position of u_{t+k}
            tok_x = (pe[1:] + f.obs_b).repeat_interleave(n, dim=1)  # (H - 1, M, D)
    cur = obs[:, -1].repeat_interleave(n, dim=0)  # (M, O)
    return decode_steps(f, tok_u, tok_x, cur, caches, bias_q, prefix, b)


def encode_history(
    model: TransformerWorldModel, obs: Tensor, action: Tensor, step_pos: Tensor, hist_mask: Tensor
) -> list[KV]:
    """Keys and values ``(B, h, P, hd)`` of every layer over the ``P`` tokens of each real
    history: the pairs (x_k, u_k) before the current step and, interleaved, the current x_t
    token. Encoded once per history, whatever the number of its candidates."""
    pre_pos, last_pos = step_pos[:, :-1], step_pos[:, -1:]
    x = model._tokens(obs[:, :-1], action, pre_pos)  # (B, 2(T-1) or T-1, D)
    tok_pos = model._token_pos(pre_pos)
    if model.config.tokens_per_step == 2:  # the current state token x_t ends the history
        x_t = model.embed_obs(model.normalizer.norm_input(obs[:, -1:]))
        if model.wpe is not None:
            x_t = x_t + model.wpe(last_pos)
        x = torch.cat([x, x_t], dim=1)
        tok_pos = torch.cat([tok_pos, 2 * last_pos], dim=1)
    bias = causal_bias(hist_mask, obs.dtype)  # (B, 1, P, P)
    _, kv = model._attend(x, model._rope(tok_pos), bias, fused=False)
    return kv


# ---------------------------------------------------------------------- folded weights
@dataclass
class FoldedLayer:
    """One block's weights for imagined-token decoding, transposed for ``x @ W``."""

    ln_1: tuple[Tensor, Tensor | None]
    qkv_w: Tensor  # (J, 3, D, D): q, k, v of imagined token j; q, k rotated, q pre-scaled
    qkv_b: Tensor  # (J, 3, 1, D)
    proj_w: Tensor  # (D, D)
    proj_b: Tensor  # (D,)
    ln_2: tuple[Tensor, Tensor | None]
    fc_w: Tensor  # (D, 4D)
    fc_b: Tensor  # (4D,)
    fc2_w: Tensor  # (4D, D)
    fc2_b: Tensor  # (D,)


@dataclass
class Folded:
    """The imagined-token decoder with every per-token constant folded into its weights. A
    decoded token is then a handful of large ops with no Python per candidate."""

    embed_obs: Tensor  # (O, D): x's part of a token, from raw x
    obs_b: Tensor  # (D,): an x token's constant part (interleaved; "step" puts it in act_b)
    embed_act: Tensor  # (A, D): u's part of a token, from raw u
    act_b: Tensor  # (D,)
    layers: list[FoldedLayer]
    ln_f: tuple[Tensor, Tensor | None]
    head_w: Tensor  # (D, O): the raw delta x_{t+1} - x_t
    head_b: Tensor  # (O,)


# Each model's folded decoder and the key it was folded for; weak, so a model is freed as usual.
_FOLDED: weakref.WeakKeyDictionary[nn.Module, tuple[tuple, Folded]] = weakref.WeakKeyDictionary()


def folded(model: TransformerWorldModel, first_pos: int, tokens: int) -> Folded:
    """The folded decoder of imagined tokens at rotary positions ``first_pos ..
    first_pos + tokens - 1`` (kept until a weight or statistic changes, e.g. by an optimizer
    step)."""
    tensors = [*model.parameters(), *model.normalizer.buffers()]
    try:
        key = (first_pos, tokens, tuple((t.data_ptr(), t._version) for t in tensors))
    except RuntimeError:  # inference-mode tensors keep no version counter: never cache
        key = None
    cached = _FOLDED.get(model)
    if key is not None and cached is not None and cached[0] == key:
        return cached[1]
    with torch.no_grad():
        f = fold(model, first_pos, tokens)
    if key is not None:
        _FOLDED[model] = (key, f)
    return f


def _bias_or_zeros(linear: nn.Linear) -> Tensor:
    if linear.bias is not None:
        return linear.bias
    return torch.zeros(linear.out_features, device=linear.weight.device)


def fold(model: TransformerWorldModel, first_pos: int, tokens: int) -> Folded:
    """:class:`Folded` weights of ``model`` for ``tokens`` imagined tokens from ``first_pos``."""
    cfg, norm = model.config, model.normalizer
    d, nh, o, j = cfg.n_embd, cfg.n_head, cfg.obs_dim, tokens
    hd = d // nh
    if model.rotary is not None:
        cos = model.rotary.cos[first_pos : first_pos + j]  # (J, hd/2)
        sin = model.rotary.sin[first_pos : first_pos + j]
        rope_w = (cos.view(j, 1, 1, 1, -1), sin.view(j, 1, 1, 1, -1))
        rope_b = (cos.view(j, 1, 1, -1), sin.view(j, 1, 1, -1))
    layers = []
    for block in model.blocks:
        attn, mlp = block.attn, block.mlp
        w = attn.c_attn.weight.t().reshape(1, d, 3, nh, hd).expand(j, -1, -1, -1, -1)
        b = _bias_or_zeros(attn.c_attn).reshape(1, 3, nh, hd).expand(j, -1, -1, -1)
        if model.rotary is not None:  # rotate the q and k outputs of every token's position
            w = torch.cat([apply_rotary(w[:, :, :2], rope_w), w[:, :, 2:]], dim=2)
            b = torch.cat([apply_rotary(b[:, :2], rope_b), b[:, 2:]], dim=1)
        scale = torch.tensor([hd**-0.5, 1.0, 1.0], device=w.device)  # q only
        w = w * scale.view(1, 1, 3, 1, 1)
        b = b * scale.view(1, 3, 1, 1)
        layers.append(
            FoldedLayer(
                ln_1=(block.ln_1.weight, block.ln_1.bias),
                qkv_w=w.permute(0, 2, 1, 3, 4).reshape(j, 3, d, d).contiguous(),
                qkv_b=b.reshape(j, 3, 1, d).contiguous(),
                proj_w=attn.c_proj.weight.t().contiguous(),
                proj_b=_bias_or_zeros(attn.c_proj),
                ln_2=(block.ln_2.weight, block.ln_2.bias),
                fc_w=mlp.c_fc.weight.t().contiguous(),
                fc_b=_bias_or_zeros(mlp.c_fc),
                fc2_w=mlp.c_proj.weight.t().contiguous(),
                fc2_b=_bias_or_zeros(mlp.c_proj),
            )
        )
    if cfg.layout == "step":
        we, be = model.embed_step.weight, model.embed_step.bias  # (D, O + A), (D,)
        we_o, we_a = we[:, :o], we[:, o:]
    else:
        we_o, we_a = model.embed_obs.weight, model.embed_act.weight  # (D, O), (D, A)
    # The embedding of norm_input(x) = (x - mean) / std * keep: an invariant dim's column
    # is zeroed, so the folded decode reads exactly what the reference path reads.
    we_o = we_o * (norm.obs_keep / norm.obs_std)
    we_a = we_a / norm.act_std
    if cfg.layout == "step":  # one embedding of (x, u): its constant goes with u's part
        obs_b, act_b = torch.zeros_like(be), be - we_o @ norm.obs_mean - we_a @ norm.act_mean
    else:
        obs_b = model.embed_obs.bias - we_o @ norm.obs_mean
        act_b = model.embed_act.bias - we_a @ norm.act_mean
    head_w = model.head.weight * norm.delta_std[:, None]  # (O, D)
    return Folded(
        embed_obs=we_o.t().contiguous(),
        obs_b=obs_b,
        embed_act=we_a.t().contiguous(),
        act_b=act_b,
        layers=layers,
        ln_f=(model.ln_f.weight, model.ln_f.bias),
        head_w=head_w.t().contiguous(),
        head_b=model.head.bias * norm.delta_std + norm.delta_mean,
    )


# ---------------------------------------------------------------------- the decode loop
def decode_steps(
    f: Folded,
    tok_u: Tensor,
    tok_x: Tensor | None,
    cur: Tensor,
    caches: list[KV],
    bias_q: Tensor,
    first_slot: int,
    b: int,
) -> Tensor:
    """The decode loop on the filled cache: only tensor ops, no host sync (the piece
    ``torch.compile`` can take whole).

    ``tok_u`` ``(H, M, D)`` the u part of each imagined step's token; ``tok_x`` ``(H - 1, 1
    or M, D)`` the constant part of each fed-back x token (interleaved) or None (``"step"``,
    where x and u share one token); ``cur`` ``(M, O)`` the current observations; ``caches``
    every candidate's keys and values ``(M, h, S, hd)``, its history in the first
    ``first_slot`` slots; ``bias_q`` ``(B, J, S)`` each imagined token's mask, per history of
    ``M / B`` candidates. Returns ``(B, N, H, O)``.
    """
    h, m, _ = tok_u.shape
    preds, j = [], 0
    for k in range(h):
        if tok_x is None:  # "step": x_{t+k} and u_{t+k} in one token
            x = torch.addmm(tok_u[k], cur, f.embed_obs)  # (M, D)
        else:
            if k:  # the predicted x_{t+k} is fed back first; only its keys and values count
                xk = torch.addmm(tok_x[k - 1], cur, f.embed_obs)  # (M, D)
                _decode_token(f, xk, j, first_slot + j, caches, bias_q[:, j], b, readout=False)
                j += 1
            x = tok_u[k]
        x = _decode_token(f, x, j, first_slot + j, caches, bias_q[:, j], b)
        j += 1
        z = F.layer_norm(x, x.shape[-1:], *f.ln_f)
        cur = torch.addmm(f.head_b, z, f.head_w).add_(cur)  # (M, O)
        preds.append(cur)
    return torch.stack(preds, dim=1).view(b, m // b, h, -1)  # (B, N, H, O)


def _decode_token(
    f: Folded,
    x: Tensor,
    j: int,
    slot: int,
    caches: list[KV],
    bias: Tensor,
    b: int,
    readout: bool = True,
) -> Tensor:
    """Every block on imagined token ``j`` ``(M, D)`` at cache ``slot``: writes its keys and
    values and returns its output. With ``readout=False`` (a token whose output is never read)
    the last block stops once its keys and values are written."""
    m, d = x.shape
    nh = caches[0][0].shape[1]
    bias = bias.view(b, 1, 1, 1, -1)  # (B, 1, 1, 1, S): the query's mask, per history
    grouped = lambda t: t.view(b, m // b, nh, -1, t.shape[-1])  # noqa: E731 - (B, N, h, *, hd)
    for i, (layer, (kc, vc)) in enumerate(zip(f.layers, caches, strict=True)):
        z = F.layer_norm(x, (d,), *layer.ln_1)
        qkv = torch.baddbmm(layer.qkv_b[j], z.expand(3, m, d), layer.qkv_w[j])  # (3, M, D)
        kc[:, :, slot] = qkv[1].view(m, nh, -1)
        vc[:, :, slot] = qkv[2].view(m, nh, -1)
        if not readout and i == len(f.layers) - 1:
            break
        # Each candidate's query (B, N, h, 1, hd) over its own cache (B, N, h, S, hd), under
        # its history's mask: the whole fixed-size cache, so every matmul is contiguous.
        q = grouped(qkv[0].view(m, nh, 1, -1))
        y = attention(q, grouped(kc), grouped(vc), bias, scale=1.0, fused=False)
        x = torch.addmm(x, y.view(m, d), layer.proj_w).add_(layer.proj_b)
        z = F.layer_norm(x, (d,), *layer.ln_2)
        hidden = F.gelu(torch.addmm(layer.fc_b, z, layer.fc_w))  # (M, 4D)
        x = torch.addmm(x, hidden, layer.fc2_w).add_(layer.fc2_b)
    return x
