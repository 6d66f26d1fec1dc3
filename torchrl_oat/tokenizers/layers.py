"""Small pre-norm transformer blocks shared by the learned tokenizers (OAT, QueST).

Written out rather than taken from ``nn.TransformerEncoderLayer`` for two reasons measured on a 2-core CPU:
the backward pass of ``F.scaled_dot_product_attention`` is very slow under bf16 autocast on this CPU, so
attention is spelled out (matmul, softmax, matmul) when gradients flow (SDPA serves inference); and
dropout's per-element random numbers cost 30-40% of a step, so dropout here draws one Bernoulli per
(sample, token) row (``RowDropout``) — and is 0 by default. Attention to few keys (the decoder's
cross-attention to ``K`` slots) lays its scores out keys-first (``SHORT_KEYS``), for the same reason.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def sincos(length: int, dim: int) -> torch.Tensor:
    """Fixed sinusoidal embedding ``[length, dim]`` (positions 0..length-1)."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    emb = torch.zeros(length, dim)
    emb[:, 0::2] = torch.sin(pos * freq)
    emb[:, 1::2] = torch.cos(pos * freq)[:, : dim // 2]
    return emb


class RowDropout(nn.Module):
    """Drops whole token vectors ``[B, T, d]`` with one random draw per (sample, token)."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.empty(x.shape[:-1] + (1,), device=x.device).bernoulli_(1.0 - self.p)
        return x * keep.to(x.dtype) / (1.0 - self.p)


SHORT_KEYS = 16
"""Below this many keys, training attention computes its scores as ``[B, h, S, T]`` and softmaxes over dim -2:
on a 2-core CPU a softmax over 8 keys in the last dim costs ~9× more than the same softmax laid out this way
(cross-attention to K = 8 slots: 1.54 → 1.16 ms forward + backward in bf16, batch 64)."""


class Attention(nn.Module):
    """Multi-head attention with an optional additive mask (0 = may attend, -inf = may not), written out.

    Self-attention (``context=None``) uses one fused ``qkv`` projection; cross-attention projects the
    queries and the context separately.
    """

    def __init__(self, dim: int, heads: int, cross: bool = False):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        if cross:
            self.q, self.kv = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim)
        else:
            self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                mask: torch.Tensor | None = None, last: int | None = None) -> torch.Tensor:
        """``last`` (self-attention): only the last so many positions query (all are keys); the output has
        ``last`` positions."""
        B, T, d = x.shape
        h = self.heads
        if context is None:
            q, k, v = self.qkv(x).view(B, T, 3, h, d // h).permute(2, 0, 3, 1, 4)  # 3 x [B, h, T, d/h]
            if last is not None:
                q, T = q[:, :, -last:], last  # [B, h, last, d/h]
                mask = None if mask is None else mask[-last:]
        else:
            S = context.shape[1]
            q = self.q(x).view(B, T, h, d // h).transpose(1, 2)  # [B, h, T, d/h]
            k, v = self.kv(context).view(B, S, 2, h, d // h).permute(2, 0, 3, 1, 4)  # 2 x [B, h, S, d/h]
        if not torch.is_grad_enabled():  # inference: SDPA's forward is fast, and one op instead of four
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=None if mask is None else mask.to(q.dtype))
            return self.out(y.transpose(1, 2).reshape(B, T, d))
        scale = 1.0 / math.sqrt(d // h)
        if k.shape[2] < SHORT_KEYS:  # softmax over a short last dim is slow on CPU: keys go to dim -2 instead
            att = (k @ q.transpose(-2, -1)) * scale  # [B, h, S, T]
            if mask is not None:
                att = att + mask.to(att.dtype).transpose(-2, -1)
            y = att.softmax(dim=-2).transpose(-2, -1) @ v  # [B, h, T, d/h]
        else:
            att = (q @ k.transpose(-2, -1)) * scale  # [B, h, T, S]
            if mask is not None:
                att = att + mask.to(att.dtype)
            y = att.softmax(dim=-1) @ v  # [B, h, T, d/h]
        return self.out(y.transpose(1, 2).reshape(B, T, d))


class Block(nn.Module):
    """Pre-norm block: self-attention, optional cross-attention, GELU feed-forward."""

    def __init__(self, dim: int, heads: int, ff_dim: int, dropout: float = 0.0, cross: bool = False):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.cross = Attention(dim, heads, cross=True) if cross else None
        self.norm_x = nn.LayerNorm(dim) if cross else None
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_dim), nn.GELU(), nn.Linear(ff_dim, dim))
        self.drop = RowDropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, context: torch.Tensor | None = None,
                context_mask: torch.Tensor | None = None, last: int | None = None) -> torch.Tensor:
        """``last``: compute only the last so many positions' outputs (all positions are attended to)."""
        return self.attend_context(self.self_attend(x, mask, last), context, context_mask)

    def self_attend(self, x: torch.Tensor, mask: torch.Tensor | None = None, last: int | None = None) -> torch.Tensor:
        """The self-attention half: ``x + attn(norm(x))`` (for the last ``last`` positions only, if given)."""
        y = self.attn(self.norm1(x), mask=mask, last=last)
        return (x if last is None else x[:, -last:]) + self.drop(y)

    def attend_context(self, x: torch.Tensor, context: torch.Tensor | None = None,
                       context_mask: torch.Tensor | None = None) -> torch.Tensor:
        """The rest: cross-attention to ``context`` (if the block has it), then the feed-forward."""
        if self.cross is not None:
            x = x + self.drop(self.cross(self.norm_x(x), context=context, mask=context_mask))
        return x + self.drop(self.ff(self.norm2(x)))


def causal_mask(length: int) -> torch.Tensor:
    """``[length, length]`` boolean mask: position i attends to 0..i."""
    return torch.ones(length, length, dtype=torch.bool).tril()


def additive(mask: torch.Tensor) -> torch.Tensor:
    """Boolean mask (True = may attend) → additive float mask (0 or -inf) for :class:`Attention`."""
    return torch.zeros(mask.shape).masked_fill(~mask, float("-inf"))


class ChunkDecoder(nn.Module):
    """``H`` fixed sin/cos time queries, causal among themselves, cross-attending to ``K`` latent slots.

    Shared by OAT (whose slots may be masked by nested dropout) and QueST.

    Shape:
        - slots: ``[B, K, d]`` → chunk ``[B, H, D]``.
    """

    def __init__(self, horizon: int, action_dim: int, dim: int, depth: int, heads: int, ff_dim: int,
                 dropout: float = 0.0):
        super().__init__()
        self.register_buffer("queries", sincos(horizon, dim), persistent=False)  # [H, d]
        self.register_buffer("mask", additive(causal_mask(horizon)), persistent=False)
        self.blocks = nn.ModuleList(Block(dim, heads, ff_dim, dropout, cross=True) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, action_dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, slots: torch.Tensor, context_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``context_mask``: additive, broadcast to ``[B, heads, H, K]`` (e.g. ``[B, 1, 1, K]``: hidden slots)."""
        B = slots.shape[0]
        first, *rest = self.blocks
        if first.drop.p and self.training:  # dropout differs per sample: no shared first half
            x = first.self_attend(self.queries.expand(B, -1, -1), self.mask)  # [B, H, d]
        else:  # the queries are constants, so the first self-attention is the same for every sample
            x = first.self_attend(self.queries[None], self.mask).expand(B, -1, -1)  # [B, H, d]
        x = first.attend_context(x, context=slots, context_mask=context_mask)
        for block in rest:
            x = block(x, mask=self.mask, context=slots, context_mask=context_mask)
        return self.head(self.norm(x))  # [B, H, D]


def ff_width(dim: int) -> int:
    """The feed-forward width used with model width ``dim`` (4×, as the reference's 256 → 1024)."""
    return 4 * dim


__all__ = ["Attention", "Block", "ChunkDecoder", "RowDropout", "additive", "causal_mask", "ff_width", "sincos"]
