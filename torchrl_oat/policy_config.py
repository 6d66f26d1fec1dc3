"""``TokenPolicyConfig``: the token policy's hyper-parameters (:class:`~torchrl_oat.policy.TokenPolicy`).

Examples:
    >>> TokenPolicyConfig().width, TokenPolicyConfig(stop_lengths=(4, 2, 2)).stop_lengths
    (128, (2, 4))
    >>> TokenPolicyConfig(width=100, heads=3)
    Traceback (most recent call last):
    ...
    ValueError: width 100 is not divisible by 3 heads
    >>> TokenPolicyConfig(block_size=3).check(num_tokens=8, variable_length=False)
    Traceback (most recent call last):
    ...
    ValueError: block_size 3 does not divide num_tokens 8
"""

from __future__ import annotations

from dataclasses import dataclass

from torchrl_oat.stop_head import READS


@dataclass(frozen=True)
class TokenPolicyConfig:
    """The token policy's hyper-parameters; the defaults are the CPU defaults the recipes use: the paper's shape
    (4 layers, 4 heads, a tied head) at width 128, because a decision at batch 1 is latency-bound by per-op
    overhead and by weights leaving the cache (width 256 fp32 GEMVs stream 14 MB per token on a 2-core CPU)."""

    width: int = 128
    """Decoder width ``d``."""
    depth: int = 4
    """Decoder layers."""
    heads: int = 4
    """Attention heads."""
    dropout: float = 0.0
    """Residual dropout in training (one draw per token row)."""
    temperature: float = 1.0
    """Sampling temperature."""
    top_k: int = 10
    """Sample among the ``top_k`` best ids (0: the whole vocabulary)."""
    block_size: int = 1
    """``b``: ids predicted per forward pass (BAR); divides ``K``; 1 for variable-length tokenizers."""
    position_vocab: bool = False
    """Each position has its own id table (input embedding and the tied head rows): id ``j`` read or scored at
    position ``p`` is row ``p * V + j``. A code's registers mean different things (the first ones may hold the
    chunk's coarse shape or its first actions, the last ones its details or its end), and one shared table makes
    every id's vector serve all of them; with ``K`` tables each row learns from ``1 / K`` of the data.
    Fixed-length ids only."""
    stop_lengths: tuple[int, ...] = ()
    """Learned adaptive depth: the prefix lengths after which the policy may stop (each in ``[1, K)`` and a
    multiple of ``b``; a stop head decides); ``()``: no stop head, every decision writes its ``k`` ids."""
    stop_init: float = 0.0
    """The fresh stop head's probability of stopping at each of those lengths, for every observation (its weights
    start at 0); 0 never stops: the policy then decides exactly as without the head."""
    stop_reads: str = "next"
    """What the stop head reads to stop after ``i`` ids: ``"next"``, the state at position ``i`` (which the next id's
    pass computes: stopping after ``i`` ids costs ``i + 1`` passes); ``"drawn"``, the state id ``i`` was drawn from
    and id ``i``'s embedding row (decided right after drawing it: ``i`` passes, as a fixed prefix ``i``). The field's
    default is ``"next"`` because every head saved before the field existed reads so;
    :meth:`~torchrl_oat.policy.TokenPolicy.with_stop_head` and ``rl_finetune.py`` add ``"drawn"`` heads."""

    def __post_init__(self):
        object.__setattr__(self, "stop_lengths", tuple(sorted({int(i) for i in self.stop_lengths})))
        if not 0.0 <= self.stop_init < 1.0:
            raise ValueError(f"stop_init must lie in [0, 1), got {self.stop_init}")
        if self.stop_reads not in READS:
            raise ValueError(f"stop_reads must be one of {READS}, got {self.stop_reads!r}")
        if self.block_size < 1:
            raise ValueError(f"block_size must be >= 1, got {self.block_size}")
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by {self.heads} heads")

    def check(self, num_tokens: int, variable_length: bool) -> None:
        """Refuse what these fields cannot do for a tokenizer of ``K = num_tokens`` ids per chunk (variable-length
        or not), naming the field."""
        if num_tokens % self.block_size:
            raise ValueError(f"block_size {self.block_size} does not divide num_tokens {num_tokens}")
        if variable_length and self.block_size > 1:
            raise ValueError("block-wise decoding (block_size > 1) needs a fixed-length tokenizer: a variable-length "
                             "sequence ends at an EOS the ids after it would not see")
        bad = [i for i in self.stop_lengths if not 1 <= i < num_tokens or i % self.block_size]
        if bad:
            raise ValueError(f"stop_lengths must lie in [1, {num_tokens}) and be multiples of the block size "
                             f"{self.block_size}, got {bad}")
        if self.position_vocab and variable_length:
            raise ValueError("position_vocab needs fixed-length ids: a variable-length sequence has no fixed positions "
                             "to give each its own table")
        if self.stop_lengths and variable_length:
            raise ValueError("a stop head needs fixed-length ids; a variable-length tokenizer ends at its own EOS")
