"""``ChunkDecoder``: fixed time queries cross-attending to latent slots, the decoder of the OAT and QueST tokenizers.

A chunk of ``H`` steps is read out of ``K`` slots (a tokenizer's codes, embedded) by ``H`` sin/cos time queries,
causal among themselves, through pre-norm blocks of :mod:`torchrl_oat.transformer`. The first block's
self-attention sees only the constant queries, so without gradients it is computed once and kept
(:meth:`ChunkDecoder.first_half`); a compiled decoding is handed it as an input.

Examples:
    >>> import torch
    >>> dec = ChunkDecoder(horizon=16, action_dim=4, dim=32, depth=1, heads=4, ff_dim=64).eval()
    >>> dec(torch.randn(2, 8, 32)).shape
    torch.Size([2, 16, 4])
    >>> with torch.no_grad():
    ...     torch.equal(dec(torch.ones(1, 8, 32)), dec(torch.ones(1, 8, 32), first=dec.first_half()))
    True
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_oat.transformer import Block, additive, causal_mask, sincos


class ChunkDecoder(nn.Module):
    """``H`` fixed sin/cos time queries, causal among themselves, cross-attending to ``K`` latent slots.

    Shared by OAT (whose slots may be masked by nested dropout) and QueST. With ``query_sets = n > 0`` the
    queries also get one of ``n`` learned offsets (zero at initialisation), chosen per sample by
    ``query_set [B]``: OAT tells its decoder how many slots a sample keeps this way.

    Shape:
        - slots: ``[B, K, d]`` → chunk ``[B, H, D]``.
    """

    def __init__(self, horizon: int, action_dim: int, dim: int, depth: int, heads: int, ff_dim: int,
                 dropout: float = 0.0, query_sets: int = 0):
        super().__init__()
        self.register_buffer("queries", sincos(horizon, dim), persistent=False)  # [H, d]
        self.query_offsets = nn.Parameter(torch.zeros(query_sets, 1, dim)) if query_sets else None  # [n, 1, d]
        self.register_buffer("mask", additive(causal_mask(horizon)), persistent=False)
        self.blocks = nn.ModuleList(Block(dim, heads, ff_dim, dropout, cross=True) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, action_dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, slots: torch.Tensor, context_mask: torch.Tensor | None = None,
                query_set: torch.Tensor | None = None, first: torch.Tensor | None = None) -> torch.Tensor:
        """``context_mask``: additive, broadcast to ``[B, heads, H, K]`` (e.g. ``[B, 1, 1, K]``: hidden slots);
        ``query_set``: long ``[B]`` in ``[0, query_sets)``, required when the decoder has query sets;
        ``first``: :meth:`first_half`, if computed already (a compiled decoding is handed it, so that the
        program has no eager part)."""
        B = slots.shape[0]
        if self.query_offsets is None:
            query_set = None
        elif query_set is None:
            raise ValueError("this decoder has query sets: pass query_set [B]")
        block, *rest = self.blocks
        if block.drop.p and self.training:  # dropout differs per sample: no shared first half
            queries = self._queries()
            x = queries.expand(B, -1, -1) if query_set is None else queries.index_select(0, query_set)
            x = block.self_attend(x, self.mask)  # [B, H, d]
        else:  # the queries are constants, so the first self-attention is shared by the samples of one set
            x = self.first_half() if first is None else first  # [1 or n, H, d]
            # index_select, not x[query_set]: advanced indexing's backward accumulates in a thread-dependent order on
            # the CPU, so seeded trainings differed run to run; index_select's (index_add) is ordered
            x = x.expand(B, -1, -1) if query_set is None else x.index_select(0, query_set)  # [B, H, d]
        x = block.attend_context(x, context=slots, context_mask=context_mask)
        for block in rest:
            x = block(x, mask=self.mask, context=slots, context_mask=context_mask)
        return self.head(self.norm(x))  # [B, H, D]

    def _queries(self) -> torch.Tensor:
        """The time queries ``[1, H, d]``, or with query sets one per set ``[n, H, d]``."""
        queries = self.queries[None]
        return queries if self.query_offsets is None else queries + self.query_offsets

    @torch.compiler.disable  # eager even inside a compiled program (which is better handed it: ``first``)
    def first_half(self) -> torch.Tensor:
        """The first block's self-attention over the constant queries, ``[1 or n, H, d]``. Without gradients it
        is computed once and kept until a weight it reads changes (an optimiser step, a ``load_state_dict``): at
        batch 1 it is a quarter of a decode."""
        block = self.blocks[0]
        if torch.is_grad_enabled():
            return block.self_attend(self._queries(), self.mask)
        norm, attn = block.norm1, block.attn  # what self_attend reads (named: parameters() costs more at batch 1)
        reads = (norm.weight, norm.bias, attn.qkv.weight, attn.qkv.bias, attn.out.weight, attn.out.bias, self.queries,
                 self.query_offsets)
        key = (self.queries.dtype, self.queries.device, *((t.data_ptr(), t._version) for t in reads if t is not None))
        cached = getattr(self, "_first_cache", None)
        if cached is None or cached[0] != key:  # only then are the queries built
            cached = (key, block.self_attend(self._queries(), self.mask))
            self._first_cache = cached
        return cached[1]


__all__ = ["ChunkDecoder"]
