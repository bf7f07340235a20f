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

Four paths compute these predictions and must agree (``tests/test_properties.py``): encode
(:meth:`TransformerWorldModel.predict_delta`, the training forward),
:meth:`~TransformerWorldModel.open_loop` (a rollout with gradients, the k-step loss's), the
re-encoding reference (:meth:`DynamicsModel._imagine`) and the fast KV decode of ``imagine``
(:mod:`tdm_mbrl.decode`). All of them attend with :func:`tdm_mbrl.attention.attention`.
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

from tdm_mbrl import decode
from tdm_mbrl.attention import KV, Rope, Rotary, apply_rotary, attention, causal_bias
from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.heads import TransitionHeads
from tdm_mbrl.normalizer import Normalizer


@dataclass
class WorldModelConfig:
    """The model's architecture; :class:`TransformerWorldModel` is built from it alone.

    Example:
        >>> cfg = WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, layout="interleaved")
        >>> cfg.tokens_per_step, cfg.block_size
        (2, 16)
    """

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


def _rope_slice(rope: Rope, start: int, stop: int) -> Rope:
    """The rotary angles of tokens ``start .. stop - 1`` out of those precomputed for all."""
    return None if rope is None else (rope[0][:, start:stop], rope[1][:, start:stop])


class CausalSelfAttention(nn.Module):
    def __init__(self, config: WorldModelConfig) -> None:
        super().__init__()
        self.n_head = config.n_head
        self.head_dim = config.n_embd // config.n_head
        self.c_attn = nn.Linear(config.n_embd, 3 * config.n_embd, bias=config.bias)
        self.c_proj = nn.Linear(config.n_embd, config.n_embd, bias=config.bias)
        self.dropout = config.dropout
        self.resid_dropout = nn.Dropout(config.dropout)

    def forward(
        self, x: Tensor, rope: Rope, bias: Tensor, past: KV | None = None, fused: bool = True
    ) -> tuple[Tensor, KV]:
        """Attention of new tokens ``x`` ``(B, T, D)`` over the ``P`` tokens before them
        (``past``, their keys and values ``(B, h, P, hd)``) and themselves, under the additive
        ``bias`` ``(B, 1, T, P + T)``; also the keys and values of all ``P + T`` tokens.
        The cache grows by concatenation, not by an in-place write, so autograd follows it.
        ``fused=False`` attends with the fast decode's kernel (:func:`attention`), as the
        decode's encoding of a history does, so that its keys round as the decode's own."""
        b, t, d = x.shape
        qkv = self.c_attn(x).view(b, t, 3, self.n_head, self.head_dim)
        if rope is not None:  # q and k rotated in one go
            q, k = apply_rotary(qkv[:, :, :2], rope).unbind(2)  # (B, T, h, hd) each
        else:
            q, k = qkv[:, :, 0], qkv[:, :, 1]
        q, k, v = (z.transpose(1, 2) for z in (q, k, qkv[:, :, 2]))  # (B, h, T, hd)
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)  # (B, h, P+T, hd)
        p = self.dropout if self.training else 0.0
        y = attention(q, k, v, bias, p, fused=fused).transpose(1, 2).reshape(b, t, d)  # (B, T, D)
        return self.resid_dropout(self.c_proj(y)), (k, v)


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

    def forward(
        self, x: Tensor, rope: Rope, bias: Tensor, past: KV | None = None, fused: bool = True
    ) -> tuple[Tensor, KV]:
        """The block on new tokens after ``past`` ones (see :meth:`CausalSelfAttention.forward`)."""
        y, kv = self.attn(self.ln_1(x), rope, bias, past, fused)
        x = x + y
        return x + self.mlp(self.ln_2(x)), kv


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
        bias = causal_bias(self._tok_mask(mask), x.dtype)  # (B, 1, S, S)
        x, _ = self._attend(x, self._rope(self._token_pos(step_pos)), bias)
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
        bias = causal_bias(self._tok_mask(mask), obs.dtype)  # (B, 1, S, S), S = W * tps
        # The real prefix x_0..x_{T-1} with u_0..u_{T-1}, in one pass; its last token reads x_T.
        p = t * tps
        x = self.drop(self._tokens(obs, torch.cat([action, actions[:, :1]], 1), step_pos[:, :t]))
        x, kv = self._attend(x, _rope_slice(rope, 0, p), bias[:, :, :p, :p])  # (B, P, D)
        cur = obs[:, -1]  # (B, O)
        preds = []
        for k in range(h):
            if k:  # step i = T-1+k: the predicted x_i and the true u_i
                i, s0 = t - 1 + k, (t - 1 + k) * tps
                tok = self._tokens(cur[:, None], actions[:, k : k + 1], step_pos[:, i : i + 1])
                x, kv = self._attend(
                    self.drop(tok),  # (B, tps, D)
                    _rope_slice(rope, s0, s0 + tps),
                    bias[:, :, s0 : s0 + tps, : s0 + tps],
                    kv,
                )
            cur = cur + self.normalizer.denorm_delta(self.head(self.ln_f(x[:, -1])))  # (B, O)
            preds.append(cur)
        return torch.stack(preds, dim=1)  # (B, H, O)

    def _attend(
        self,
        x: Tensor,
        rope: Rope,
        bias: Tensor,
        past: list[KV] | None = None,
        fused: bool = True,
    ) -> tuple[Tensor, list[KV]]:
        """Every block on new tokens ``x`` ``(B, T, D)`` after the tokens whose keys and values
        are ``past`` (one pair per layer): the outputs and every layer's grown keys and values."""
        kv = []
        for i, block in enumerate(self.blocks):
            x, layer_kv = block(x, rope, bias, None if past is None else past[i], fused)
            kv.append(layer_kv)
        return x, kv

    # ------------------------------------------------------------------ imagination
    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        """``imagine``'s rollout on the fast KV decode of :mod:`tdm_mbrl.decode`, which equals
        the re-encoding reference. The decode has no dropout: in training mode with dropout
        the rollout re-encodes, the one path whose dropout is the model's."""
        if self.training and self.config.dropout > 0:
            return DynamicsModel._imagine(self, obs, action, actions, mask)
        return decode.imagine(self, obs, action, actions, mask)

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
