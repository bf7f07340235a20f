"""The attention maths every path of the world model shares: rotary positions, the causal
mask and one attention function.

:mod:`tdm_mbrl.world_model` (encode, ``open_loop``) and :mod:`tdm_mbrl.decode` (the fast KV
decode) both build on this module, so that the two never import each other.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

Rope = tuple[Tensor, Tensor] | None  # rotary cos, sin of some positions; None: no rotation
KV = tuple[Tensor, Tensor]  # one layer's keys and values (B, h, S, hd)


class Rotary(nn.Module):
    """Rotary position embedding; relative, so cached keys stay valid as the sequence grows.

    Example:
        >>> rotary = Rotary(head_dim=4, max_positions=8)
        >>> q = torch.randn(1, 3, 2, 4)  # (B, T, h, hd)
        >>> cos, sin = rotary(torch.arange(3)[None])  # (B, T, 1, 1, hd/2) each
        >>> apply_rotary(q[:, :, None], (cos, sin)).shape  # q rotated, its norm kept
        torch.Size([1, 3, 1, 2, 4])
    """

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


def causal_bias(tok_mask: Tensor, dtype: torch.dtype) -> Tensor:
    """Additive mask ``(B, 1, S, S)`` of causal attention over tokens ``tok_mask`` ``(B, S)``
    (True: real), 0 where visible and -inf elsewhere: query j sees the real tokens <= j, and
    itself, so that no row is all masked (a padded query's output is never read)."""
    s, dev = tok_mask.shape[1], tok_mask.device
    causal = torch.ones(s, s, dtype=torch.bool, device=dev).tril()
    eye = torch.eye(s, dtype=torch.bool, device=dev)
    visible = causal & (tok_mask[:, None, None, :] | eye)
    zeros = torch.zeros(visible.shape, device=dev, dtype=dtype)
    return zeros.masked_fill(~visible, float("-inf"))


def attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    bias: Tensor,
    dropout_p: float = 0.0,
    scale: float | None = None,
    fused: bool = True,
) -> Tensor:
    """``softmax(scale * q k^T + bias) v``, the attention of every path of the world model.

    ``q`` ``(..., T, hd)``, ``k``, ``v`` ``(..., S, hd)``; ``bias`` is additive (0 or -inf),
    broadcast to ``(..., T, S)``; ``scale`` defaults to ``hd ** -0.5`` (the fast decode passes
    1.0: it folds the scale into its q weights). ``fused`` (encode and ``open_loop``, with
    their backward and dropout) runs torch's ``scaled_dot_product_attention``; otherwise
    (the fast decode: one query per row over a fixed-size cache) the same maths is written
    out as two contiguous matmuls, several times faster than the fused kernel on a CPU.
    """
    if fused:
        return F.scaled_dot_product_attention(
            q, k, v, attn_mask=bias, dropout_p=dropout_p, scale=scale
        )
    att = q @ k.transpose(-1, -2)  # (..., T, S)
    if scale != 1.0:
        att = att * (q.shape[-1] ** -0.5 if scale is None else scale)
    att = torch.softmax(att + bias, dim=-1)
    if dropout_p > 0.0:
        att = F.dropout(att, dropout_p)
    return att @ v  # (..., T, hd)
