"""The one transformer of the package: pre-norm blocks used by the OAT and QueST tokenizers and the token policy.

:class:`Block` runs a whole sequence under an additive mask (training, teacher forcing, the tokenizers) and,
with :meth:`Block.step`, one new position against a KV cache (the policy's autoregressive sampling). A block
has self-attention, optional cross-attention to a context (the tokenizer decoder's slots, the policy's
observation memory) and a GELU feed-forward. Cross-attention keys and values come from the block's own
projection of the context, or precomputed by the caller (the policy projects every layer's memory keys and
values in one matmul, once per decision).

Written out rather than taken from ``nn.TransformerEncoderLayer`` for reasons measured on a 2-core CPU:
the backward pass of ``F.scaled_dot_product_attention`` is very slow under bf16 autocast on this CPU, so
attention is spelled out (matmul, softmax, matmul) when gradients flow (SDPA serves inference); attention to
few keys (8 slots, 2 memory vectors) lays its scores out keys-first (``SHORT_KEYS``); dropout's per-element
random numbers cost 30-40% of a step, so dropout here draws one Bernoulli per (sample, token) row
(``RowDropout``) — and is 0 by default; and the cached step calls the functional ops on the weights directly,
because at batch 1 a decision is hundreds of tiny ops and module calls are a measurable part of its latency.

Examples:
    >>> import torch
    >>> block = Block(32, heads=4, ff_dim=128, cross=True).eval()
    >>> x, context = torch.randn(2, 5, 32), torch.randn(2, 3, 32)
    >>> causal = additive(causal_mask(5))
    >>> full = block(x, mask=causal, context=context)
    >>> cache = torch.empty(2, 2, 4, 5, 8)  # [2 (k, v), B, heads, L, d / heads]
    >>> kv = block.context_kv(context)
    >>> steps = [block.step(x[:, i : i + 1], cache, i, kv) for i in range(5)]
    >>> torch.allclose(torch.cat(steps, 1), full, atol=1e-5)
    True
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


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Softmax attention ``[B, h, T, e]`` of queries ``q [B, h, T, e]`` over keys/values ``[B, h, S, e]`` with an
    additive ``mask`` broadcast to ``[B, h, T, S]``: SDPA at inference, written out when gradients flow."""
    if not torch.is_grad_enabled():  # inference: SDPA's forward is fast, and one op instead of four
        return F.scaled_dot_product_attention(q, k, v, attn_mask=None if mask is None else mask.to(q.dtype))
    scale = 1.0 / math.sqrt(q.shape[-1])
    if k.shape[2] < SHORT_KEYS:  # softmax over a short last dim is slow on CPU: keys go to dim -2 instead
        att = (k @ q.transpose(-2, -1)) * scale  # [B, h, S, T]
        if mask is not None:
            att = att + mask.to(att.dtype).transpose(-2, -1)
        return att.softmax(dim=-2).transpose(-2, -1) @ v
    att = (q @ k.transpose(-2, -1)) * scale  # [B, h, T, S]
    if mask is not None:
        att = att + mask.to(att.dtype)
    return att.softmax(dim=-1) @ v


class Attention(nn.Module):
    """Multi-head attention with an optional additive mask (0 = may attend, -inf = may not).

    Self-attention (``cross=False``) uses one fused ``qkv`` projection; cross-attention projects the queries
    and (``context_proj``) the context's keys and values — without it, the caller passes them precomputed.
    """

    def __init__(self, dim: int, heads: int, cross: bool = False, context_proj: bool = True):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        if cross:
            self.q = nn.Linear(dim, dim)
            self.kv = nn.Linear(dim, 2 * dim) if context_proj else None
        else:
            self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def context_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Context ``[B, S, d]`` → its keys and values, 2 x ``[B, h, S, d/h]``."""
        B, S, d = context.shape
        k, v = self.kv(context).view(B, S, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                last: int | None = None, kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``x [B, T, d]`` → ``[B, T, d]``. Cross-attention: to ``context`` or to precomputed keys/values ``kv``.
        ``last`` (self-attention): only the last so many positions query (all are keys); the output has
        ``last`` positions."""
        B, T, d = x.shape
        h = self.heads
        if context is None and kv is None:
            q, k, v = self.qkv(x).view(B, T, 3, h, d // h).permute(2, 0, 3, 1, 4)  # 3 x [B, h, T, d/h]
            if last is not None:
                q, T = q[:, :, -last:], last  # [B, h, last, d/h]
                mask = None if mask is None else mask[-last:]
        else:
            q = self.q(x).view(B, T, h, d // h).transpose(1, 2)  # [B, h, T, d/h]
            k, v = kv if kv is not None else self.context_kv(context)
        return self.out(attend(q, k, v, mask).transpose(1, 2).reshape(B, T, d))


class Block(nn.Module):
    """Pre-norm block: self-attention, optional cross-attention, GELU feed-forward.

    Args:
        dim, heads, ff_dim: width, attention heads, feed-forward width.
        dropout: residual dropout (one draw per token row).
        cross: add cross-attention to a context.
        context_proj: the block projects the context's keys and values itself (else the caller passes them).
        gelu: ``"none"`` (exact) or ``"tanh"`` (the approximation, cheaper at batch 1).
    """

    def __init__(self, dim: int, heads: int, ff_dim: int, dropout: float = 0.0, cross: bool = False,
                 context_proj: bool = True, gelu: str = "none"):
        super().__init__()
        self.heads = heads
        self.norm1, self.attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.cross = Attention(dim, heads, cross=True, context_proj=context_proj) if cross else None
        self.norm_x = nn.LayerNorm(dim) if cross else None
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_dim), nn.GELU(approximate=gelu), nn.Linear(ff_dim, dim))
        self.gelu = gelu
        self.drop = RowDropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, context: torch.Tensor | None = None,
                context_mask: torch.Tensor | None = None, last: int | None = None,
                context_kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``last``: compute only the last so many positions' outputs (all positions are attended to)."""
        return self.attend_context(self.self_attend(x, mask, last), context, context_mask, context_kv)

    def self_attend(self, x: torch.Tensor, mask: torch.Tensor | None = None, last: int | None = None) -> torch.Tensor:
        """The self-attention half: ``x + attn(norm(x))`` (for the last ``last`` positions only, if given)."""
        y = self.attn(self.norm1(x), mask=mask, last=last)
        return (x if last is None else x[:, -last:]) + self.drop(y)

    def attend_context(self, x: torch.Tensor, context: torch.Tensor | None = None,
                       context_mask: torch.Tensor | None = None,
                       context_kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """The rest: cross-attention (if the block has it) to ``context`` or ``context_kv``, then the
        feed-forward."""
        if self.cross is not None:
            y = self.cross(self.norm_x(x), context=context, mask=context_mask, kv=context_kv)
            x = x + self.drop(y)
        return x + self.drop(self.ff(self.norm2(x)))

    def context_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The cross-attention keys and values of ``context [B, S, d]`` (to reuse over cached steps)."""
        return self.cross.context_kv(context)

    def step_weights(self) -> tuple[torch.Tensor, ...]:
        """The tensors :meth:`step` reads, gathered once (at batch 1, attribute lookups per step add up: a
        sampler gathers them once per decision and passes them to every step)."""
        a, fc1, fc2 = self.attn, self.ff[0], self.ff[2]
        weights = (self.norm1.weight, self.norm1.bias, a.qkv.weight, a.qkv.bias, a.out.weight, a.out.bias,
                   self.norm2.weight, self.norm2.bias, fc1.weight, fc1.bias, fc2.weight, fc2.bias)
        if self.cross is not None:
            c = self.cross
            weights += (self.norm_x.weight, self.norm_x.bias, c.q.weight, c.q.bias, c.out.weight, c.out.bias)
        return weights

    def step(self, x: torch.Tensor, cache: torch.Tensor, pos: int,
             context_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
             weights: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """``n`` new positions ``x [B, n, d]`` at indices ``pos..pos+n-1``: writes their keys/values into
        ``cache [2, B, h, L, d/h]`` and attends to positions ``0..pos+n-1`` (each other included); equals those
        rows of :meth:`forward` under a causal mask for ``n = 1``, under :func:`block_causal_mask` for blocks
        of ``n`` (inference: no dropout). ``weights``: :meth:`step_weights`, if gathered already."""
        B, n, d = x.shape
        h, e = self.heads, d // self.heads
        n1w, n1b, qkvw, qkvb, ow, ob, n2w, n2b, f1w, f1b, f2w, f2b, *cross = weights or self.step_weights()
        qkv = step_linear(F.layer_norm(x, (d,), n1w, n1b), qkvw, qkvb)
        if n == 1:  # one position: [B, 3d] is [B, 3, h, 1, e] without a permute (batch-1 decisions are op-bound)
            q, k, v = qkv.view(B, 3, h, 1, e).unbind(1)
        else:
            q, k, v = qkv.view(B, n, 3, h, e).permute(2, 0, 3, 1, 4)  # 3 x [B, h, n, e]
        cache[0, :, :, pos : pos + n] = k
        cache[1, :, :, pos : pos + n] = v
        y = step_attention(q, cache[0, :, :, : pos + n], cache[1, :, :, : pos + n])  # [B, h, n, e]
        x = x + step_linear(_merge_heads(y), ow, ob)
        if cross:
            nxw, nxb, cqw, cqb, cow, cob = cross
            q = step_linear(F.layer_norm(x, (d,), nxw, nxb), cqw, cqb)
            q = q.view(B, h, 1, e) if n == 1 else q.view(B, n, h, e).transpose(1, 2)
            mk, mv = context_kv
            x = x + step_linear(_merge_heads(step_attention(q, mk, mv)), cow, cob)
        y = step_linear(F.layer_norm(x, (d,), n2w, n2b), f1w, f1b)
        return x + step_linear(F.gelu(y, approximate=self.gelu), f2w, f2b)


GEMV_ROWS = 2
"""In a compiled program, a linear layer over at most this many rows is a broadcast multiply and a sum rather than
a matrix multiply (:func:`step_linear`). Measured on a 2-core CPU (the compiled 8-id decision of the default
policy, paired rounds): over 1 or 2 rows the sum is faster (batch 2: 2.6 against 3.9 ms); over 4 rows (batch 1,
blocks of 4) and 8 (batch 8) the matrix multiply is (1.0 against 1.4 ms; 6.9-7.3 against 9.4 ms)."""


def step_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear`` for the few rows of a cached step. Compiled, over at most :data:`GEMV_ROWS` rows it is
    written as ``(x[..., None, :] * weight).sum(-1)``: Inductor turns that into one vectorised loop over the
    weight, 2.3× faster than calling the BLAS matrix-vector product for each of a decision's 200 small layers
    (measured on a 2-core CPU, one row); eagerly (and over more rows) it is ``F.linear``.

    Examples:
        >>> x, w, b = torch.randn(2, 1, 8), torch.randn(4, 8), torch.randn(4)
        >>> torch.allclose(step_linear(x, w, b), x @ w.T + b)
        True
    """
    if torch.compiler.is_compiling() and x.shape[:-1].numel() <= GEMV_ROWS:
        y = (x[..., None, :] * weight.to(x.dtype)).sum(-1)
        return y if bias is None else y + bias
    return F.linear(x, weight, bias)


def step_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Softmax attention of a cached step's few queries ``q [B, h, n, e]`` over keys and values ``[B, h, S, e]``
    (no mask: a step attends to every cached position). Compiled, over at most :data:`GEMV_ROWS` query rows per
    head it is written as products and sums that Inductor fuses into the surrounding loops; else SDPA.

    Examples:
        >>> q, k, v = torch.randn(1, 2, 1, 4), torch.randn(1, 2, 3, 4), torch.randn(1, 2, 3, 4)
        >>> torch.allclose(step_attention(q, k, v), F.scaled_dot_product_attention(q, k, v), atol=1e-6)
        True
    """
    if torch.compiler.is_compiling() and q.shape[:-1].numel() <= GEMV_ROWS * q.shape[1]:
        scores = (q[..., None, :] * k[..., None, :, :]).sum(-1) / math.sqrt(q.shape[-1])  # [B, h, n, S]
        return (scores.softmax(-1)[..., None] * v[..., None, :, :]).sum(-2)  # [B, h, n, e]
    return F.scaled_dot_product_attention(q, k, v)


def _merge_heads(y: torch.Tensor) -> torch.Tensor:
    """``[B, h, n, e]`` → ``[B, n, h·e]`` (for ``n = 1`` a view)."""
    B, h, n, e = y.shape
    return y.view(B, 1, h * e) if n == 1 else y.transpose(1, 2).reshape(B, n, h * e)


def causal_mask(length: int) -> torch.Tensor:
    """``[length, length]`` boolean mask: position i attends to 0..i."""
    return torch.ones(length, length, dtype=torch.bool).tril()


def block_causal_mask(length: int, block: int) -> torch.Tensor:
    """``[length, length]`` boolean mask: position i attends to every position of its own block and of the
    blocks before it (blocks of ``block`` positions; ``block = 1`` is :func:`causal_mask`).

    Examples:
        >>> block_causal_mask(4, 2).int()
        tensor([[1, 1, 0, 0],
                [1, 1, 0, 0],
                [1, 1, 1, 1],
                [1, 1, 1, 1]], dtype=torch.int32)
    """
    index = torch.arange(length) // block
    return index[None, :] <= index[:, None]


def additive(mask: torch.Tensor) -> torch.Tensor:
    """Boolean mask (True = may attend) → additive float mask (0 or -inf) for :class:`Attention`."""
    return torch.zeros(mask.shape).masked_fill(~mask, float("-inf"))


def ff_width(dim: int) -> int:
    """The feed-forward width used with model width ``dim`` (4×, as the reference's 256 → 1024)."""
    return 4 * dim


__all__ = ["GEMV_ROWS", "SHORT_KEYS", "Attention", "Block", "RowDropout", "additive", "attend",
           "block_causal_mask", "causal_mask", "ff_width", "sincos", "step_attention", "step_linear"]
