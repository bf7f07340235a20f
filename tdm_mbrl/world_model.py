"""A causal transformer world model, x_{t+1} = f(x_{<=t}, u_{<=t}), in the style of nanoGPT.

Two token layouts:

- ``"step"``: one token per step, an embedding of the concatenated (x_t, u_t). The token of
  step t predicts x_{t+1}.
- ``"interleaved"`` (TransDynaMo's): a state token x_t and an action token u_t per step. The
  output at the token of u_t predicts x_{t+1}, so the true action is always seen before the
  next state is predicted.

Every prediction is of the normalized delta ``x_{t+1} - x_t`` from normalized inputs, and
conditions on at most the last ``context_length`` steps: that is the model's semantics, both in
training (windows of ``context_length`` steps) and at inference.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Self

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.heads import TransitionHeads
from tdm_mbrl.normalizer import Normalizer


@dataclass
class WorldModelConfig:
    obs_dim: int
    action_dim: int
    context_length: int = 48  # steps of history each prediction may see (train = eval)
    n_layer: int = 3  # the paper's size: 3 layers, 4 heads, 128-d embedding
    n_head: int = 4
    n_embd: int = 128
    mlp_ratio: int = 4
    dropout: float = 0.0
    bias: bool = True
    layout: str = "step"  # "step": one token per (x_t, u_t); "interleaved": x_t and u_t tokens
    pos: str = "rope"  # "rope": rotary (relative); "learned": learned position in the window
    reward: bool = False  # also learn r_t from (x_t, u_t, x_{t+1}) (envs with no known reward)
    termination: bool = False  # also learn whether x_{t+1} ends the episode

    def __post_init__(self) -> None:
        if self.obs_dim < 1 or self.action_dim < 1:
            raise ValueError(
                f"obs_dim and action_dim must be >= 1, got {self.obs_dim}, {self.action_dim}"
            )
        if self.context_length < 1:
            raise ValueError(f"context_length must be >= 1, got {self.context_length}")
        if self.n_embd % self.n_head != 0:
            raise ValueError(f"n_embd={self.n_embd} is not divisible by n_head={self.n_head}")
        if self.layout not in ("step", "interleaved"):
            raise ValueError(f"layout must be 'step' or 'interleaved', got {self.layout!r}")
        if self.pos not in ("rope", "learned"):
            raise ValueError(f"pos must be 'rope' or 'learned', got {self.pos!r}")
        if self.pos == "rope" and (self.n_embd // self.n_head) % 2:
            raise ValueError("rotary embeddings need an even head dimension")

    @classmethod
    def paper(cls, obs_dim: int, action_dim: int, episode_steps: int, **overrides) -> Self:
        """TransDynaMo's architecture: GPT-2 blocks (3 layers, 4 heads, 128 wide, dropout
        0.1) over interleaved x_t and u_t tokens, both with a learned embedding of their env
        timestep ``embed_t(t)`` added, on whole trajectories (context = episode length).

        Windows of whole episodes start at t = 0, so the learned step position
        (``pos="learned"``, counted from the window's first real step) is the env timestep.

        Example:
            >>> cfg = WorldModelConfig.paper(3, 1, episode_steps=200)
            >>> cfg.layout, cfg.pos, cfg.context_length, cfg.block_size
            ('interleaved', 'learned', 200, 400)
        """
        base = dict(n_layer=3, n_head=4, n_embd=128, dropout=0.1, layout="interleaved")
        kwargs = base | {"pos": "learned", "context_length": episode_steps} | overrides
        return cls(obs_dim=obs_dim, action_dim=action_dim, **kwargs)

    @property
    def tokens_per_step(self) -> int:
        return 1 if self.layout == "step" else 2

    @property
    def block_size(self) -> int:
        """Window length in tokens."""
        return self.context_length * self.tokens_per_step


class Rotary(nn.Module):
    """Rotary position embedding; relative, so cached keys stay valid as the sequence grows."""

    def __init__(self, head_dim: int, max_positions: int, base: float = 10000.0) -> None:
        super().__init__()
        inv_freq = 1.0 / (base ** (torch.arange(0, head_dim, 2).float() / head_dim))
        angles = torch.outer(torch.arange(max_positions).float(), inv_freq)  # (P, hd/2)
        self.register_buffer("cos", angles.cos(), persistent=False)
        self.register_buffer("sin", angles.sin(), persistent=False)

    def forward(self, pos: Tensor) -> tuple[Tensor, Tensor]:
        # pos: (B, T) -> cos, sin broadcastable to (B, T, 2, h, hd/2); computed once per
        # forward and shared by every layer
        b, t = pos.shape
        return self.cos[pos].view(b, t, 1, 1, -1), self.sin[pos].view(b, t, 1, 1, -1)


def apply_rotary(x: Tensor, rope: tuple[Tensor, Tensor]) -> Tensor:
    """Rotate pairs of channels of x (B, T, ..., hd) by the angles of its positions."""
    cos, sin = rope
    x1, x2 = x[..., 0::2], x[..., 1::2]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


Rope = tuple[Tensor, Tensor] | None
KV = tuple[Tensor, Tensor]  # one layer's keys and values (B, h, S, hd)


def _rope_slice(rope: Rope, start: int, stop: int) -> Rope:
    """The rotary angles of tokens ``start .. stop - 1`` out of those precomputed for all."""
    return None if rope is None else (rope[0][:, start:stop], rope[1][:, start:stop])


def _step_rope(rope: Rope, k: int) -> Rope:
    """The rotary angles of imagined step k out of those precomputed for all steps."""
    return _rope_slice(rope, k, k + 1)


def _imagined_positions(last_pos: Tensor, h: int) -> Tensor:
    """Step positions ``(B, H)`` of imagined steps t..t+H-1 from that of x_t, ``(B, 1)``."""
    return last_pos + torch.arange(h, device=last_pos.device)


def _causal_mask(tok_mask: Tensor) -> Tensor:
    """Boolean mask ``(B, 1, S, S)`` of causal attention over tokens ``tok_mask`` ``(B, S)``
    (True: real): query j sees the real tokens <= j, and itself, so no row is all masked."""
    s, dev = tok_mask.shape[1], tok_mask.device
    causal = torch.ones(s, s, dtype=torch.bool, device=dev).tril()
    eye = torch.eye(s, dtype=torch.bool, device=dev)  # a padded query sees itself
    return causal & (tok_mask[:, None, None, :] | eye)


def _causal_bias(tok_mask: Tensor, dtype: torch.dtype) -> Tensor:
    """:func:`_causal_mask` as an additive mask, 0 where visible and -inf elsewhere."""
    visible = _causal_mask(tok_mask)
    zeros = torch.zeros(visible.shape, device=visible.device, dtype=dtype)
    return zeros.masked_fill(~visible, float("-inf"))


class CausalSelfAttention(nn.Module):
    def __init__(self, config: WorldModelConfig) -> None:
        super().__init__()
        self.n_head = config.n_head
        self.head_dim = config.n_embd // config.n_head
        self.c_attn = nn.Linear(config.n_embd, 3 * config.n_embd, bias=config.bias)
        self.c_proj = nn.Linear(config.n_embd, config.n_embd, bias=config.bias)
        self.dropout = config.dropout
        self.resid_dropout = nn.Dropout(config.dropout)

    def _qkv(self, x: Tensor, rope: Rope) -> tuple[Tensor, Tensor, Tensor]:
        b, t, _ = x.shape
        qkv = self.c_attn(x).view(b, t, 3, self.n_head, self.head_dim)
        if rope is not None:  # q and k rotated in one go
            q, k = apply_rotary(qkv[:, :, :2], rope).unbind(2)  # (B, T, h, hd) each
        else:
            q, k = qkv[:, :, 0], qkv[:, :, 1]
        v = qkv[:, :, 2]
        return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)  # (B, h, T, hd)

    def _out(self, y: Tensor) -> Tensor:
        b, _, t, _ = y.shape
        y = y.transpose(1, 2).reshape(b, t, self.n_head * self.head_dim)  # (B, T, D)
        return self.resid_dropout(self.c_proj(y))

    def forward(self, x: Tensor, rope: Rope, attn_mask: Tensor) -> Tensor:
        return self.attend(x, rope, attn_mask)[0]

    def attend(
        self, x: Tensor, rope: Rope, attn_mask: Tensor, past: KV | None = None
    ) -> tuple[Tensor, KV]:
        """Attention of new tokens ``x`` ``(B, T, D)`` over the ``P`` tokens before them
        (``past``, their keys and values ``(B, h, P, hd)``) and themselves, under the boolean
        ``attn_mask`` ``(B, 1, T, P + T)``; also the keys and values of all ``P + T`` tokens.
        The cache grows by concatenation, not by an in-place write, so autograd follows it."""
        q, k, v = self._qkv(x, rope)  # (B, h, T, hd)
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)  # (B, h, P+T, hd)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self._out(y), (k, v)

    def decode(
        self, x: Tensor, rope: Rope, cache: tuple[Tensor, Tensor], n: int, bias: Tensor
    ) -> Tensor:
        """Attend from new tokens at cache slots ``[n, n+T)`` to every slot of the cache.

        ``cache`` holds preallocated, zero-initialised buffers of keys and values
        ``(M, h, S, hd)``, filled in place (a contiguous write per new token). ``bias``
        ``(G, 1, T, S)`` is 0 where a query may look and -inf elsewhere (the future, unfilled
        slots, padding); it is per group of ``M / G`` consecutive rows (one history's
        candidates).
        Attending over the whole fixed-size cache keeps every matmul contiguous, which on CPU
        is several times faster than the fused kernel or slicing the filled part.
        """
        q, k, v = self._qkv(x, rope)  # (M, h, T, hd)
        t = x.shape[1]
        kc, vc = cache
        kc[:, :, n : n + t] = k
        vc[:, :, n : n + t] = v
        att = (q @ kc.transpose(-1, -2)) * (self.head_dim**-0.5)  # (M, h, T, S)
        g = bias.shape[0]  # histories; each owns M / g consecutive rows (its candidates)
        att = (att.view(g, -1, *att.shape[1:]) + bias[:, None]).view_as(att)
        return self._out(torch.softmax(att, dim=-1) @ vc)  # (M, T, D)


class MLP(nn.Module):
    def __init__(self, config: WorldModelConfig) -> None:
        super().__init__()
        hidden = config.mlp_ratio * config.n_embd
        self.c_fc = nn.Linear(config.n_embd, hidden, bias=config.bias)
        self.c_proj = nn.Linear(hidden, config.n_embd, bias=config.bias)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x))))


class Block(nn.Module):
    def __init__(self, config: WorldModelConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.n_embd, bias=config.bias)
        self.attn = CausalSelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.n_embd, bias=config.bias)
        self.mlp = MLP(config)

    def forward(self, x: Tensor, rope: Rope, attn_mask: Tensor) -> Tensor:
        return self.attend(x, rope, attn_mask)[0]

    def attend(
        self, x: Tensor, rope: Rope, attn_mask: Tensor, past: KV | None = None
    ) -> tuple[Tensor, KV]:
        """The block on new tokens after ``past`` ones (see :meth:`CausalSelfAttention.attend`)."""
        y, kv = self.attn.attend(self.ln_1(x), rope, attn_mask, past)
        x = x + y
        return x + self.mlp(self.ln_2(x)), kv

    def decode(
        self, x: Tensor, rope: Rope, cache: tuple[Tensor, Tensor], n: int, bias: Tensor
    ) -> Tensor:
        x = x + self.attn.decode(self.ln_1(x), rope, cache, n, bias)
        return x + self.mlp(self.ln_2(x))


@dataclass
class _FoldedLayer:
    """One block's weights for imagined-step decoding, transposed for ``x @ W``."""

    ln_1: tuple[Tensor, Tensor | None]
    qkv_w: Tensor  # (H, 3, D, D): q, k, v of imagined step k; q, k rotated, q pre-scaled
    qkv_b: Tensor  # (H, 3, 1, D)
    proj_w: Tensor  # (D, D)
    proj_b: Tensor  # (D,)
    ln_2: tuple[Tensor, Tensor | None]
    fc_w: Tensor  # (D, 4D)
    fc_b: Tensor  # (4D,)
    fc2_w: Tensor  # (4D, D)
    fc2_b: Tensor  # (D,)


@dataclass
class _Folded:
    """The ``"step"`` layout's imagined-step decoder with every per-step constant folded into
    its weights: the input normalization into the embedding, the rotary angles and the
    attention scale into the q/k projections, the delta denormalization into the head. A
    decoded step is then a handful of large ops with no Python per candidate."""

    embed_obs: Tensor  # (O, D)
    embed_act: Tensor  # (A, D)
    embed_b: Tensor  # (D,)
    layers: list[_FoldedLayer]
    ln_f: tuple[Tensor, Tensor | None]
    head_w: Tensor  # (D, O)
    head_b: Tensor  # (O,)


def _bias_or_zeros(linear: nn.Linear) -> Tensor:
    if linear.bias is not None:
        return linear.bias
    return torch.zeros(linear.out_features, device=linear.weight.device)


class TransformerWorldModel(DynamicsModel, TensorDictModuleBase):
    """Causal transformer dynamics model and TensorDict module.

    Reads ``in_keys`` (default ``observation``, ``action``, and an optional boolean mask,
    :data:`~tdm_mbrl.data.MASK_KEY`, TorchRL's ``("collector", "mask")``, marking real steps
    ``[*B, T]``: left padding at an episode's start) shaped ``[*B, T, D]`` and writes
    ``out_keys[0]`` (default ``("next", "observation")``) for every step, each conditioned on
    steps ``<= t`` only.
    Set other keys with ``model.in_keys = [...]`` / ``model.out_keys = [...]``. A flat batch of
    steps ``[N]`` has no time dimension and is refused: reshape it into windows first.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = TransformerWorldModel(WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1))
        >>> td = TensorDict({"observation": torch.randn(2, 8, 3), "action": torch.randn(2, 8, 1)},
        ...                 batch_size=[2, 8])
        >>> model(td)["next", "observation"].shape
        torch.Size([2, 8, 3])
        >>> model.imagine(torch.randn(1, 4, 3), torch.randn(1, 3, 1), torch.randn(16, 10, 1)).shape
        torch.Size([16, 10, 3])
    """

    in_keys = ["observation", "action", MASK_KEY]
    out_keys = [("next", "observation")]

    def __init__(self, config: WorldModelConfig, normalizer: Normalizer | None = None) -> None:
        super().__init__()
        self.config = config
        self.obs_dim, self.action_dim = config.obs_dim, config.action_dim
        self.context_length = config.context_length
        self.normalizer = (
            normalizer if normalizer is not None else Normalizer(config.obs_dim, config.action_dim)
        )
        d = config.n_embd
        if config.layout == "step":
            self.embed_step = nn.Linear(config.obs_dim + config.action_dim, d)
        else:
            self.embed_obs = nn.Linear(config.obs_dim, d)
            self.embed_act = nn.Linear(config.action_dim, d)
        # The learned position is that of the step inside the window, counted from its first
        # real step, so left padding does not shift it.
        self.wpe = nn.Embedding(config.context_length, d) if config.pos == "learned" else None
        head_dim = d // config.n_head
        self.rotary = Rotary(head_dim, config.block_size) if config.pos == "rope" else None
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList([Block(config) for _ in range(config.n_layer)])
        self.ln_f = nn.LayerNorm(d, bias=config.bias)
        self.head = nn.Linear(d, config.obs_dim)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():
            if name.endswith("c_proj.weight"):  # GPT-2's scaled init of residual projections
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * config.n_layer))
        if config.reward or config.termination:  # after the GPT init: an MLP's own init
            self.transition_heads = TransitionHeads(
                config.obs_dim, config.action_dim, config.reward, config.termination
            )

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)

    # ------------------------------------------------------------------ tokens
    def _tokens(self, obs: Tensor, action: Tensor, step_pos: Tensor) -> Tensor:
        """Token embeddings ``(B, T * tokens_per_step, D)`` from raw (obs, action)."""
        xo = self.normalizer.norm_input(obs)
        xa = self.normalizer.norm_act(action)
        if self.config.layout == "step":
            tok = self.embed_step(torch.cat([xo, xa], dim=-1))  # (B, T, D)
            if self.wpe is not None:
                tok = tok + self.wpe(step_pos)
            return tok
        to, ta = self.embed_obs(xo), self.embed_act(xa)  # (B, T, D) each
        if self.wpe is not None:
            pe = self.wpe(step_pos)
            to, ta = to + pe, ta + pe
        return torch.stack([to, ta], dim=2).flatten(1, 2)  # (B, 2T, D): x_0, u_0, x_1, u_1, ...

    def _token_pos(self, step_pos: Tensor) -> Tensor:
        """Rotary positions per token from positions per step."""
        if self.config.layout == "step":
            return step_pos
        return torch.stack([2 * step_pos, 2 * step_pos + 1], dim=2).flatten(1, 2)

    def _rope(self, tok_pos: Tensor) -> Rope:
        return self.rotary(tok_pos) if self.rotary is not None else None

    def _tok_mask(self, mask: Tensor) -> Tensor:
        """Real tokens ``(B, S)`` from real steps ``(B, T)``."""
        tps = self.config.tokens_per_step
        return mask if tps == 1 else mask.repeat_interleave(tps, dim=1)

    @staticmethod
    def _step_positions(mask: Tensor) -> Tensor:
        return (mask.long().cumsum(-1) - 1).clamp_min(0)  # (B, T)

    def _read_tokens(self, h: Tensor) -> Tensor:
        """Select the tokens whose outputs predict x_{t+1}: the step token or the u_t token."""
        return h if self.config.layout == "step" else h[:, 1::2]

    # ------------------------------------------------------------------ forward
    def predict_delta(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """Normalized predicted delta ``(B, T, O)`` for a window of at most ``context_length`` steps."""
        self.check_inputs(obs, action)
        if obs.dim() != 3 or action.shape[:-1] != obs.shape[:-1]:
            raise ValueError(
                f"expected observation (B, T, {self.obs_dim}) and action (B, T, {self.action_dim}) "
                f"with matching B, T; got {tuple(obs.shape)} and {tuple(action.shape)}"
            )
        b, t, _ = obs.shape
        if t > self.context_length:
            raise ValueError(
                f"window of {t} steps is longer than context_length={self.context_length}"
            )
        if mask is None:
            mask = torch.ones(b, t, dtype=torch.bool, device=obs.device)
        step_pos = self._step_positions(mask)
        x = self.drop(self._tokens(obs, action, step_pos))  # (B, S, D)
        # Padded keys are hidden; a padded query still sees itself so no row is all-masked.
        attn_mask = _causal_mask(self._tok_mask(mask))  # (B, 1, S, S)
        rope = self._rope(self._token_pos(step_pos))
        for block in self.blocks:
            x = block(x, rope, attn_mask)
        return self.head(self._read_tokens(self.ln_f(x)))  # (B, T, O)

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        return obs + self.normalizer.denorm_delta(self.predict_delta(obs, action, mask))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs_key, action_key, *rest = self.in_keys
        obs, action = tensordict.get(obs_key), tensordict.get(action_key)
        mask = tensordict.get(rest[0], None) if rest else None
        if obs.dim() < 3 or tensordict.batch_dims < 1 or obs.shape[:-1] != action.shape[:-1]:
            raise ValueError(
                f"expected {obs_key!r} and {action_key!r} over a time dimension [*B, T, D], got "
                f"{tuple(obs.shape)} and {tuple(action.shape)} (batch {list(tensordict.batch_size)});"
                " reshape flat steps [N] into windows [B, T] first"
            )
        batch = obs.shape[:-2]
        flat = lambda x: x.reshape(-1, *x.shape[len(batch) :])  # noqa: E731
        nxt = self.predict_next(flat(obs), flat(action), None if mask is None else flat(mask))
        tensordict.set(self.out_keys[0], nxt.reshape(obs.shape))
        return tensordict

    # ------------------------------------------------------------------ open loop, with gradients
    def open_loop(
        self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor | None = None
    ) -> Tensor:
        """Open-loop rollout with autograd: the true ``actions`` fed in turn, each predicted
        state fed back as the next input, on a KV cache (the k-step loss's rollout).

        The real prefix is encoded once; each rolled step then decodes its one token (two,
        interleaved: the predicted x and the true u) against the keys and values of the
        tokens before it, which grow by concatenation so that gradients reach every one of
        them. It equals re-encoding the growing sequence with :meth:`predict_next` at every
        step (to float rounding). In training mode with dropout each token draws its dropout
        once here, where re-encoding draws it anew at every step: both are dropout, but the
        two draws differ, so their values do.

        Args:
            obs: ``(B, T, O)`` real observations x_0..x_{T-1}.
            action: ``(B, T-1, A)`` the real actions between them.
            actions: ``(B, H, A)`` the true actions u_{T-1}..u_{T+H-2}.
            mask: ``(B, T)`` or ``(B, T+H-1)`` bool, True for real steps of the sequence
                x_0..x_{T+H-2} (left padding); the rolled steps are real unless it says.
        Returns:
            the predicted x_T..x_{T+H-1}, ``(B, H, O)``. The sequence the last of them reads,
            ``T + H - 1`` steps, must fit in ``context_length`` (no sliding window).
        """
        self.check_inputs(obs, actions)
        b, t, _ = obs.shape
        h = actions.shape[1]
        w = t + h - 1  # steps of the longest sequence read
        if action.shape != (b, t - 1, self.action_dim) or actions.shape[0] != b or h < 1:
            raise ValueError(
                f"expected obs (B, T, O), action (B, T-1, A), actions (B, H, A) with H >= 1; got "
                f"{tuple(obs.shape)}, {tuple(action.shape)} and {tuple(actions.shape)}"
            )
        if w > self.context_length:
            raise ValueError(
                f"{t} real steps and {h} rolled steps read {w} steps, more than "
                f"context_length={self.context_length}"
            )
        if mask is None:
            mask = torch.ones(b, t, dtype=torch.bool, device=obs.device)
        if mask.shape[1] == t:
            mask = torch.cat([mask, mask.new_ones(b, w - t)], dim=1)  # (B, W)
        tps = self.config.tokens_per_step
        # Positions, rotary angles and attention mask of the whole sequence, sliced per step:
        # a prefix of re-encoding's, which is why the cache equals it.
        step_pos = self._step_positions(mask)  # (B, W)
        rope = self._rope(self._token_pos(step_pos))  # (B, W * tps, 1, 1, hd/2) each, or None
        attn_mask = _causal_mask(self._tok_mask(mask))  # (B, 1, S, S), S = W * tps
        # The real prefix x_0..x_{T-1} with u_0..u_{T-1}, in one pass; its last token reads x_T.
        p = t * tps
        x = self.drop(self._tokens(obs, torch.cat([action, actions[:, :1]], 1), step_pos[:, :t]))
        x, kv = self._attend(x, _rope_slice(rope, 0, p), attn_mask[:, :, :p, :p])  # (B, P, D)
        cur = obs[:, -1]  # (B, O)
        preds = []
        for k in range(h):
            if k:  # step i = T-1+k: the predicted x_i and the true u_i
                i, s0 = t - 1 + k, (t - 1 + k) * tps
                tok = self._tokens(cur[:, None], actions[:, k : k + 1], step_pos[:, i : i + 1])
                x, kv = self._attend(
                    self.drop(tok),  # (B, tps, D)
                    _rope_slice(rope, s0, s0 + tps),
                    attn_mask[:, :, s0 : s0 + tps, : s0 + tps],
                    kv,
                )
            cur = cur + self.normalizer.denorm_delta(self.head(self.ln_f(x[:, -1])))  # (B, O)
            preds.append(cur)
        return torch.stack(preds, dim=1)  # (B, H, O)

    def _attend(
        self, x: Tensor, rope: Rope, attn_mask: Tensor, past: list[KV] | None = None
    ) -> tuple[Tensor, list[KV]]:
        """Every block on new tokens ``x`` after the tokens whose keys and values are ``past``
        (one pair per layer): the outputs and every layer's grown keys and values."""
        kv = []
        for i, block in enumerate(self.blocks):
            x, layer_kv = block.attend(x, rope, attn_mask, None if past is None else past[i])
            kv.append(layer_kv)
        return x, kv

    # ------------------------------------------------------------------ imagination
    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        """KV-cached rollout of ``N`` candidate sequences from each of ``B`` real histories.

        Each history is encoded once and its keys and values copied into the cache of each of
        its candidates; each imagined step then costs one (or, interleaved, two) token decodes
        of all ``B * N`` candidates against the cache.
        While history plus imagined steps fit in ``context_length`` this is exact. Beyond
        that, every further step re-encodes the last ``context_length`` steps, which is what
        the model's semantics require (once the window slides, the history's first steps drop
        out and every kept token's keys change), one history per candidate, so the result
        equals :meth:`DynamicsModel._imagine` in all cases.
        """
        b, t, _ = obs.shape
        _, n, h, a = actions.shape
        length = self.context_length
        # Leading steps that are padding for every history are dropped: they are masked anyway,
        # and without them more imagined steps fit in the window.
        first_real = int(mask.any(0).long().argmax()) if t > 1 else 0
        keep = min(t - first_real, length)  # only the last context_length steps can matter
        if keep < t:
            obs, mask = obs[:, -keep:], mask[:, -keep:]
            action = action[:, action.shape[1] - (keep - 1) :]
            t = keep
        cached = min(h, length - t + 1)  # imagined steps that fit in the window
        preds = self._imagine_chunked(obs, action, actions[:, :, :cached], mask)  # (B, N, c, O)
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
            self, hist_obs, hist_act, flat[:, None, cached:], hist_mask
        )  # (M, 1, H - c, O)
        return torch.cat([preds, rest.view(b, n, h - cached, -1)], dim=2)

    def _imagine_chunked(
        self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor
    ) -> Tensor:
        """:meth:`_imagine_cached` in passes of at most 1024 candidates on a CPU (all of them
        on a GPU): whole histories while their candidates fit, else slices of one history's
        candidates. On a CPU a pass of ~1000 candidates keeps its KV cache (~7 MB per layer for
        the 2x64 model) in the processor's caches: 20-35 % faster than one huge pass. On a GPU
        bigger passes are better."""
        b, n = actions.shape[:2]
        rows = 1024 if obs.device.type == "cpu" else 1 << 30
        if b * n <= rows:
            return self._imagine_cached(obs, action, actions, mask)
        if n <= rows:
            per = rows // n
            parts = [slice(g, g + per) for g in range(0, b, per)]
            return torch.cat(
                [self._imagine_cached(obs[g], action[g], actions[g], mask[g]) for g in parts]
            )
        rollouts = []  # one history at a time, its candidates in slices
        for g in range(b):
            one = slice(g, g + 1)
            slices = [actions[one, c : c + rows] for c in range(0, n, rows)]
            rollouts.append(
                torch.cat(
                    [self._imagine_cached(obs[one], action[one], a, mask[one]) for a in slices],
                    dim=1,
                )
            )
        return torch.cat(rollouts)

    def _imagine_cached(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        b, t, _ = obs.shape
        _, n, h, _ = actions.shape
        m = b * n  # rows of the decode: every candidate of every history
        cfg = self.config
        tps = cfg.tokens_per_step
        # Prefix: real pairs (x_k, u_k) of the history; interleaved adds the current x_t token.
        prefix_tokens = (t - 1) * tps + (tps - 1)
        step_pos = self._step_positions(mask)  # (B, T)
        if self.rotary is not None:
            # Rotary attention depends only on relative positions: shifting each history so
            # that its current step sits at t - 1 changes nothing, and gives every history the
            # same imagined positions, so their rotations can be folded into shared weights.
            step_pos = step_pos + (t - 1 - step_pos[:, -1:])
        last_pos = step_pos[:, -1:]  # position of x_t, (B, 1)
        hist_mask = torch.cat(
            [mask[:, :-1].repeat_interleave(tps, dim=1), mask[:, -1:].expand(b, tps - 1)], dim=1
        )  # (B, P)
        hist_kv = self._encode_history(obs, action, step_pos, hist_mask) if prefix_tokens else []
        hd, dev, dt = cfg.n_embd // cfg.n_head, obs.device, obs.dtype
        # Every candidate's cache holds its own copy of its history, then its imagined slots.
        # bias[:, :, j] is the additive mask of the query in slot j: it sees real slots <= j.
        # It is per history (B), broadcast over its N candidates.
        slots, first_slot = prefix_tokens + h * tps, prefix_tokens
        bias = _causal_bias(torch.cat([hist_mask, mask.new_ones(b, h * tps)], dim=1), dt)
        shape = (m, cfg.n_head, slots, hd)  # (M, h, S, hd)
        caches = [
            (torch.zeros(shape, device=dev, dtype=dt), torch.zeros(shape, device=dev, dtype=dt))
            for _ in self.blocks
        ]
        if prefix_tokens > 0:  # copy each history into its N caches
            for (kc, vc), (kb, vb) in zip(caches, hist_kv, strict=True):
                kc.view(b, n, *kc.shape[1:])[:, :, :, :prefix_tokens] = kb[:, None]
                vc.view(b, n, *vc.shape[1:])[:, :, :, :prefix_tokens] = vb[:, None]
        # The fast decode: folded weights. The interleaved layout, and dropout in training
        # mode, decode block by block below.
        if tps == 1 and not (self.training and cfg.dropout > 0):
            return self._decode_folded(
                obs[:, -1], last_pos, actions, caches, bias[:, 0, first_slot:], prefix_tokens
            )
        # Positions of all imagined steps at once, one row per candidate.
        step_p = _imagined_positions(last_pos, h).repeat_interleave(n, dim=0)  # (M, H)
        if tps == 1:
            rope_u = self._rope(step_p)
        else:
            rope_u, rope_x = self._rope(2 * step_p + 1), self._rope(2 * step_p)
        wpe = self.wpe(step_p) if self.wpe is not None else None  # (M, H, D)
        cur = obs[:, -1].repeat_interleave(n, dim=0)  # (M, O)
        actions = actions.reshape(m, h, -1)  # (M, H, A)
        preds = []
        slot = first_slot
        for k in range(h):
            u = actions[:, k : k + 1]  # (M, 1, A)
            if tps == 1:
                tok = self.embed_step(
                    torch.cat(
                        [self.normalizer.norm_input(cur[:, None]), self.normalizer.norm_act(u)], -1
                    )
                )  # (M, 1, D)
            else:
                tok = self.embed_act(self.normalizer.norm_act(u))
            if wpe is not None:
                tok = tok + wpe[:, k : k + 1]
            rope = _step_rope(rope_u, k)
            y = self._decode(tok, rope, caches, slot, bias[:, :, slot : slot + 1])
            slot += 1
            cur = cur + self.normalizer.denorm_delta(self.head(self.ln_f(y))[:, 0])  # (M, O)
            preds.append(cur)
            if tps == 2 and k + 1 < h:  # feed the predicted state token x_{t+k+1}
                tok = self.embed_obs(self.normalizer.norm_input(cur))[:, None]
                if wpe is not None:
                    tok = tok + wpe[:, k + 1 : k + 2]
                rope = _step_rope(rope_x, k + 1)
                self._decode(tok, rope, caches, slot, bias[:, :, slot : slot + 1])
                slot += 1
        return torch.stack(preds, dim=1).view(b, n, h, -1)  # (B, N, H, O)

    def _encode_history(
        self, obs: Tensor, action: Tensor, step_pos: Tensor, hist_mask: Tensor
    ) -> list[tuple[Tensor, Tensor]]:
        """Keys and values ``(B, h, P, hd)`` of every layer over the ``P`` tokens of each real
        history: the pairs (x_k, u_k) before the current step and, interleaved, the current x_t
        token. Encoded once per history, whatever the number of its candidates."""
        cfg = self.config
        b, p = hist_mask.shape
        pre_pos, last_pos = step_pos[:, :-1], step_pos[:, -1:]
        x = self._tokens(obs[:, :-1], action, pre_pos)  # (B, 2(T-1) or T-1, D)
        tok_pos = self._token_pos(pre_pos)
        if cfg.tokens_per_step == 2:  # the current state token x_t ends the history
            x_t = self.embed_obs(self.normalizer.norm_input(obs[:, -1:]))
            if self.wpe is not None:
                x_t = x_t + self.wpe(last_pos)
            x = torch.cat([x, x_t], dim=1)
            tok_pos = torch.cat([tok_pos, 2 * last_pos], dim=1)
        rope = self._rope(tok_pos)
        bias = _causal_bias(hist_mask, obs.dtype)  # (B, 1, P, P)
        shape = (b, cfg.n_head, p, cfg.n_embd // cfg.n_head)
        kv = []
        for block in self.blocks:
            kb = torch.zeros(shape, device=obs.device, dtype=obs.dtype)
            vb = torch.zeros(shape, device=obs.device, dtype=obs.dtype)
            x = block.decode(x, rope, (kb, vb), 0, bias)
            kv.append((kb, vb))
        return kv

    def _folded(self, first_pos: int, h: int) -> _Folded:
        """The folded decoder of imagined steps at positions ``first_pos .. first_pos + h - 1``
        (cached until a weight or statistic changes, e.g. by an optimizer step)."""
        tensors = [*self.parameters(), *self.normalizer.buffers()]
        try:
            key = (first_pos, h, tuple((t.data_ptr(), t._version) for t in tensors))
        except RuntimeError:  # inference-mode tensors keep no version counter: never cache
            key = None
        cached = getattr(self, "_folded_cache", None)
        if key is not None and cached is not None and cached[0] == key:
            return cached[1]
        with torch.no_grad():
            folded = self._fold(first_pos, h)
        self._folded_cache = (key, folded)
        return folded

    def _fold(self, first_pos: int, h: int) -> _Folded:
        cfg, norm = self.config, self.normalizer
        d, nh, o = cfg.n_embd, cfg.n_head, cfg.obs_dim
        hd = d // nh
        if self.rotary is not None:
            cos = self.rotary.cos[first_pos : first_pos + h]  # (H, hd/2)
            sin = self.rotary.sin[first_pos : first_pos + h]
            rope_w = (cos.view(h, 1, 1, 1, -1), sin.view(h, 1, 1, 1, -1))
            rope_b = (cos.view(h, 1, 1, -1), sin.view(h, 1, 1, -1))
        layers = []
        for block in self.blocks:
            attn, mlp = block.attn, block.mlp
            w = attn.c_attn.weight.t().reshape(1, d, 3, nh, hd).expand(h, -1, -1, -1, -1)
            b = _bias_or_zeros(attn.c_attn).reshape(1, 3, nh, hd).expand(h, -1, -1, -1)
            if self.rotary is not None:  # rotate the q and k outputs of every step's position
                w = torch.cat([apply_rotary(w[:, :, :2], rope_w), w[:, :, 2:]], dim=2)
                b = torch.cat([apply_rotary(b[:, :2], rope_b), b[:, 2:]], dim=1)
            scale = torch.tensor([hd**-0.5, 1.0, 1.0], device=w.device)  # q only
            w = w * scale.view(1, 1, 3, 1, 1)
            b = b * scale.view(1, 3, 1, 1)
            layers.append(
                _FoldedLayer(
                    ln_1=(block.ln_1.weight, block.ln_1.bias),
                    qkv_w=w.permute(0, 2, 1, 3, 4).reshape(h, 3, d, d).contiguous(),
                    qkv_b=b.reshape(h, 3, 1, d).contiguous(),
                    proj_w=attn.c_proj.weight.t().contiguous(),
                    proj_b=_bias_or_zeros(attn.c_proj),
                    ln_2=(block.ln_2.weight, block.ln_2.bias),
                    fc_w=mlp.c_fc.weight.t().contiguous(),
                    fc_b=_bias_or_zeros(mlp.c_fc),
                    fc2_w=mlp.c_proj.weight.t().contiguous(),
                    fc2_b=_bias_or_zeros(mlp.c_proj),
                )
            )
        we, be = self.embed_step.weight, self.embed_step.bias  # (D, O + A), (D,)
        # The embedding of norm_input(x) = (x - mean) / std * keep: an invariant dim's column
        # is zeroed, so the folded decode reads exactly what the reference path reads.
        we_o = we[:, :o] * (norm.obs_keep / norm.obs_std)
        we_a = we[:, o:] / norm.act_std
        head_w = self.head.weight * norm.delta_std[:, None]  # (O, D)
        return _Folded(
            embed_obs=we_o.t().contiguous(),
            embed_act=we_a.t().contiguous(),
            embed_b=be - we_o @ norm.obs_mean - we_a @ norm.act_mean,
            layers=layers,
            ln_f=(self.ln_f.weight, self.ln_f.bias),
            head_w=head_w.t().contiguous(),
            head_b=self.head.bias * norm.delta_std + norm.delta_mean,
        )

    def _decode_folded(
        self,
        x_t: Tensor,
        last_pos: Tensor,
        actions: Tensor,
        caches: list,
        bias_q: Tensor,
        prefix_tokens: int,
    ) -> Tensor:
        """Imagined steps of the ``"step"`` layout on the filled cache, with folded weights.

        ``x_t`` ``(B, O)`` current observations, ``last_pos`` ``(B, 1)`` their positions
        (under rotary positions rebased to ``T - 1`` for every history, ``T = prefix + 1``
        steps), ``actions`` ``(B, N, H, A)``, ``bias_q`` the additive mask of each imagined
        query over the cache, ``(B, H, S)``, and ``caches`` every candidate's keys and values
        ``(M, h, S, hd)``, a copy of its history in the first ``prefix_tokens`` slots.
        Equals re-encoding (and the block-by-block decode) to float rounding.
        """
        b, n, h, _ = actions.shape
        m, d = b * n, self.config.n_embd
        # Every rebased x_t sits at T - 1, known on the host: the first imagined rotary
        # position says them all, with no device sync.
        t_last = torch.full((1, 1), prefix_tokens)
        first = int(_imagined_positions(t_last, 1)[0, 0]) if self.rotary is not None else 0
        f = self._folded(first, h)
        # The action part of every imagined token at once: (H, M, D), plus learned positions.
        acts = actions.reshape(m, h, -1).transpose(0, 1)  # (H, M, A)
        tok_u = torch.matmul(acts, f.embed_act) + f.embed_b  # (H, M, D)
        if self.wpe is not None:
            pe = self.wpe(_imagined_positions(last_pos, h))  # (B, H, D)
            tok_u = (tok_u.view(h, b, n, d) + pe.transpose(0, 1)[:, :, None]).view(h, m, d)
        cur = x_t.repeat_interleave(n, dim=0)  # (M, O)
        return self._decode_steps(f, tok_u, cur, caches, bias_q, prefix_tokens, b)

    def _decode_steps(
        self,
        f: _Folded,
        tok_u: Tensor,
        cur: Tensor,
        caches: list,
        bias_q: Tensor,
        first_slot: int,
        b: int,
    ) -> Tensor:
        """The decode loop of :meth:`_decode_folded`: only tensor ops, no host sync (the
        piece ``torch.compile`` can take whole)."""
        h, m, d = tok_u.shape
        n, nh = m // b, self.config.n_head
        preds = []
        for k in range(h):
            slot = first_slot + k
            x = torch.addmm(tok_u[k], cur, f.embed_obs)  # (M, D)
            bias_k = bias_q[:, k].view(b, 1, 1, 1, -1)  # the query's mask, per history
            for layer, (kc, vc) in zip(f.layers, caches, strict=True):
                z = F.layer_norm(x, (d,), *layer.ln_1)
                qkv = torch.baddbmm(layer.qkv_b[k], z.expand(3, m, d), layer.qkv_w[k])  # (3, M, D)
                kc[:, :, slot] = qkv[1].view(m, nh, -1)
                vc[:, :, slot] = qkv[2].view(m, nh, -1)
                att = torch.matmul(qkv[0].view(m, nh, 1, -1), kc.transpose(-1, -2))
                att = (att.view(b, n, nh, 1, -1) + bias_k).view(m, nh, 1, -1)  # (M, h, 1, S)
                y = torch.matmul(torch.softmax(att, dim=-1), vc).view(m, d)  # (M, D)
                x = torch.addmm(x, y, layer.proj_w).add_(layer.proj_b)
                z = F.layer_norm(x, (d,), *layer.ln_2)
                hidden = F.gelu(torch.addmm(layer.fc_b, z, layer.fc_w))  # (M, 4D)
                x = torch.addmm(x, hidden, layer.fc2_w).add_(layer.fc2_b)
            z = F.layer_norm(x, (d,), *f.ln_f)
            cur = torch.addmm(f.head_b, z, f.head_w).add_(cur)  # (M, O)
            preds.append(cur)
        return torch.stack(preds, dim=1).view(b, n, h, -1)  # (B, N, H, O)

    def _decode(self, x: Tensor, rope: Rope, caches: list, slot: int, bias: Tensor) -> Tensor:
        for block, cache in zip(self.blocks, caches, strict=True):
            x = block.decode(x, rope, cache, slot, bias)
        return x

    # ------------------------------------------------------------------ checkpoints
    # save / load are DynamicsModel's; the config is the WorldModelConfig.
    def config_dict(self) -> dict:
        return asdict(self.config)

    @classmethod
    def from_config_dict(cls, config: dict) -> TransformerWorldModel:
        unknown = set(config) - {f.name for f in fields(WorldModelConfig)}
        if unknown:
            raise ValueError(f"checkpoint config has unknown fields {sorted(unknown)}")
        return cls(WorldModelConfig(**config))
