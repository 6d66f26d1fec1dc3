"""OAT: Ordered Action Tokenization (Liu et al., RSS 2026), and its OAT× ablation (no nested dropout).

Encoder: each action step is embedded (linear + fixed sin/cos time embedding) and ``K`` learned register
tokens are appended; pre-norm transformer layers run under a mask where actions attend to all actions (not
to registers) and register ``i`` attends to all actions and registers ``0..i`` (causal among registers).
A zero-initialised head maps each register to the FSQ latent (``C`` dims), and FSQ gives one id per register.

Decoder: the ``K`` latents are embedded (linear + sin/cos slot embedding); ``H`` fixed time queries, causal
among themselves, cross-attend to them. Nested dropout keeps a prefix of ``k`` slots per sample (``k`` from
{1, 2, 4, ..., K} in ``pow2`` mode, 1..K in ``uniform``) and replaces the rest by one learned mask vector, so
early tokens carry the coarse structure and any prefix decodes. Decoding ``k < K`` ids does the same.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> norm = ActionNormalizer(-torch.ones(4), torch.ones(4))
    >>> tok = OATTokenizer(norm, horizon=32, num_tokens=8, width=64, heads=4)
    >>> ids = tok.encode(torch.rand(3, 32, 4) * 2 - 1)
    >>> ids.shape, ids.dtype, tok.vocab_size
    (torch.Size([3, 8]), torch.int64, 1000)
    >>> tok.decode(ids[:, :2]).shape  # any prefix decodes
    torch.Size([3, 32, 4])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.tokenizers.fsq import FSQ
from torchrl_oat.tokenizers.layers import Block, ChunkDecoder, additive, ff_width, sincos

NESTED_MODES = ("pow2", "uniform")


def register_mask(horizon: int, num_tokens: int) -> torch.Tensor:
    """``[H + K, H + K]`` boolean mask (True = may attend) of the OAT encoder.

    Examples:
        >>> register_mask(2, 2).int()
        tensor([[1, 1, 0, 0],
                [1, 1, 0, 0],
                [1, 1, 1, 0],
                [1, 1, 1, 1]], dtype=torch.int32)
    """
    n = horizon + num_tokens
    mask = torch.zeros(n, n, dtype=torch.bool)
    mask[:horizon, :horizon] = True  # actions see actions
    mask[horizon:, :horizon] = True  # registers see actions
    mask[horizon:, horizon:] = torch.ones(num_tokens, num_tokens, dtype=torch.bool).tril()  # causal registers
    return mask


def prefix_lengths(num_tokens: int, mode: str) -> torch.Tensor:
    """The prefix lengths nested dropout draws from: powers of two up to ``K`` (and ``K``), or 1..K."""
    if mode == "uniform":
        return torch.arange(1, num_tokens + 1)
    if mode == "pow2":
        ks = sorted({2**i for i in range(num_tokens.bit_length()) if 2**i <= num_tokens} | {num_tokens})
        return torch.tensor(ks)
    raise ValueError(f"nested_mode must be one of {NESTED_MODES}, got {mode!r}")


class OATTokenizer(ChunkTokenizer):
    """The OAT tokenizer (``kind="oat"``); ``nested_dropout=False`` gives OAT× (``kind="oatx"``).

    Args:
        normalizer: the action normaliser (``D = normalizer.action_dim``).
        horizon: ``H`` (32 in the paper).
        num_tokens: ``K`` registers (8).
        levels: FSQ levels (``[8, 5, 5, 5]``: 1000 codes, ``C = 4``).
        width: model width ``d`` (256 in the paper).
        encoder_depth: encoder layers (2).
        decoder_depth: decoder layers (4).
        heads: attention heads (4).
        dropout: dropout rate (the paper: 0.1; 0 by default here, see :mod:`~torchrl_oat.tokenizers.layers`).
        nested_dropout: train with nested dropout (OAT) or without (OAT×).
        nested_mode: ``"pow2"`` or ``"uniform"`` prefix-length distribution.

    Shape:
        - ``encode``: ``[*B, H, D]`` → ``[*B, K]``; ``decode``: ``[*B, k]`` → ``[*B, H, D]``, 1 ≤ k ≤ K.
    """

    kind = "oat"
    prefix_decodable = True
    learned = True

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, *, num_tokens: int = 8,
                 levels: Sequence[int] = (8, 5, 5, 5), width: int = 256, encoder_depth: int = 2,
                 decoder_depth: int = 4, heads: int = 4, dropout: float = 0.0, nested_dropout: bool = True,
                 nested_mode: str = "pow2"):
        config = dict(num_tokens=num_tokens, levels=list(levels), width=width, encoder_depth=encoder_depth,
                      decoder_depth=decoder_depth, heads=heads, dropout=dropout, nested_dropout=nested_dropout,
                      nested_mode=nested_mode)
        super().__init__(normalizer, horizon, config)
        if num_tokens < 1:
            raise ValueError(f"num_tokens must be >= 1, got {num_tokens}")
        self.K, self.nested_dropout = num_tokens, nested_dropout
        self.fsq = FSQ(levels)
        D, d, C = self.action_dim, width, self.fsq.dim
        # encoder
        self.action_embed = nn.Linear(D, d)
        self.registers = nn.Parameter(torch.randn(num_tokens, d) * 0.02)
        self.register_buffer("time_embed", sincos(horizon, d), persistent=False)  # [H, d]
        self.register_buffer("enc_mask", additive(register_mask(horizon, num_tokens)), persistent=False)
        self.encoder = nn.ModuleList(Block(d, heads, ff_width(d), dropout) for _ in range(encoder_depth))
        self.enc_norm = nn.LayerNorm(d)
        self.to_latent = nn.Linear(d, C)
        nn.init.zeros_(self.to_latent.weight)
        nn.init.zeros_(self.to_latent.bias)
        # decoder
        self.latent_embed = nn.Linear(C, d)
        self.register_buffer("slot_embed", sincos(num_tokens, d), persistent=False)  # [K, d]
        self.mask_token = nn.Parameter(torch.randn(d) * 0.02)
        self.register_buffer("prefix_choices", prefix_lengths(num_tokens, nested_mode), persistent=False)
        self.decoder = ChunkDecoder(horizon, D, d, decoder_depth, heads, ff_width(d), dropout)

    @property
    def num_tokens(self) -> int:
        return self.K

    @property
    def vocab_size(self) -> int:
        return self.fsq.vocab_size

    # -- model ---------------------------------------------------------------------------------------
    def latents(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised chunk ``[B, H, D]`` → (FSQ codes ``[B, K, C]``, ids ``[B, K]``)."""
        B, H, _ = x.shape
        h = self.action_embed(x) + self.time_embed  # [B, H, d]
        h = torch.cat([h, self.registers.expand(B, -1, -1).to(h.dtype)], dim=1)  # [B, H + K, d]
        for block in self.encoder:
            h = block(h, mask=self.enc_mask)
        z = self.to_latent(self.enc_norm(h[:, H:]))  # [B, K, C]
        return self.fsq(z)

    def reconstruct(self, codes: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """Codes ``[B, K, C]`` → normalised chunk ``[B, H, D]``, keeping the first ``keep [B]`` slots."""
        slots = self.latent_embed(codes) + self.slot_embed  # [B, K, d]
        if keep is not None:
            masked = torch.arange(self.K, device=codes.device) >= keep[:, None]  # [B, K], a suffix
            slots = torch.where(masked[..., None], self.mask_token.to(slots.dtype), slots)
        return self.decoder(slots)

    def sample_prefix(self, batch: int) -> torch.Tensor:
        """Nested dropout: a kept prefix length per sample ``[B]``."""
        return self.prefix_choices[torch.randint(len(self.prefix_choices), (batch,))]

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss on a normalised batch ``[B, H, D]``: MSE of the nested-dropout reconstruction."""
        codes, _ = self.latents(x)
        keep = self.sample_prefix(x.shape[0]) if self.nested_dropout else None
        loss = F.mse_loss(self.reconstruct(codes, keep).float(), x)
        return loss, {"mse": loss.item()}

    # -- ChunkTokenizer ------------------------------------------------------------------------------
    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.latents(x)[1]

    def _decode(self, ids: torch.Tensor) -> torch.Tensor:
        B, k = ids.shape
        full = torch.zeros(B, self.K, dtype=torch.long, device=ids.device)
        full[:, :k] = ids  # the suffix is replaced by the mask token below
        codes = self.fsq.ids_to_codes(full)  # [B, K, C]
        return self.reconstruct(codes, torch.full((B,), k, device=ids.device)).float()


class OATxTokenizer(OATTokenizer):
    """OAT× — OAT trained without nested dropout (the paper's ordering ablation)."""

    kind = "oatx"

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, **config):
        config["nested_dropout"] = False
        super().__init__(normalizer, horizon, **config)
