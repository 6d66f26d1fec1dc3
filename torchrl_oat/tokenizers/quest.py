"""QueST (Mete et al. 2024): causal-conv downsampling + causal transformer encoder + FSQ + chunk decoder.

Encoder: linear embedding of each action step, causal 1-D convolutions (kernels ``[5, 3, 3]``, strides
``[2, 2, 1]``: 32 steps → 8 tokens; GroupNorm(8) + Mish after each), sin/cos positions, causal transformer
layers, projection to the FSQ latent. Decoder: the codes projected back to width ``d`` and the shared
:class:`~torchrl_oat.chunk_decoder.ChunkDecoder` (``H`` causal time queries cross-attending to them).
L1 loss (plus, by default, a penalty that keeps the latents out of the flat tails of FSQ's bound). Not
prefix-decodable: a decode needs all ``K`` ids.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> tok = QueSTTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=32, width=64)
    >>> tok.num_tokens, tok.encode(torch.zeros(2, 32, 4)).shape
    (8, torch.Size([2, 8]))
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_oat.chunk_decoder import ChunkDecoder
from torchrl_oat.config import make_config
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.tokenizers.fsq import FSQ, saturation
from torchrl_oat.transformer import Block, additive, causal_mask, ff_width, sincos


class CausalConv(nn.Module):
    """Conv1d over time padded on the left only (step t sees steps ≤ t), then GroupNorm and Mish.

    Shape:
        - ``[B, d, T]`` → ``[B, d, floor((T - 1) / stride) + 1]``.
    """

    def __init__(self, dim: int, kernel: int, stride: int, groups: int = 8):
        super().__init__()
        self.pad = kernel - 1
        self.conv = nn.Conv1d(dim, dim, kernel, stride)
        self.norm = nn.GroupNorm(groups, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(self.norm(self.conv(F.pad(x, (self.pad, 0)))))


@dataclass(frozen=True)
class QueSTConfig:
    """QueST's hyper-parameters; the defaults are the CPU defaults the recipes use (QueST: ``width=256``)."""

    levels: tuple[int, ...] = (8, 5, 5, 5)
    """FSQ levels."""
    width: int = 128
    """Model width ``d``."""
    kernels: tuple[int, ...] = (5, 3, 3)
    """The causal conv stack's kernels ..."""
    strides: tuple[int, ...] = (2, 2, 1)
    """... and strides (``K = H / prod(strides)``)."""
    encoder_depth: int = 2
    """Encoder layers."""
    decoder_depth: int = 4
    """Decoder layers."""
    heads: int = 4
    """Attention heads."""
    dropout: float = 0.0
    """Dropout rate."""
    saturation_penalty: float = 1.0
    """Weight of :func:`~torchrl_oat.tokenizers.fsq.saturation` on the latents before FSQ's bound (0: none, as in
    QueST's paper). At a peak lr of 3e-3 most latents land in the bound's flat tails within 50 steps without it
    and the codes stay collapsed for hundreds of steps; at the default 1e-3 it changes nothing measurable and
    guards a higher lr (docs/tokenizers.md)."""

    def __post_init__(self):
        for name in ("levels", "kernels", "strides"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "saturation_penalty", float(self.saturation_penalty))
        if self.saturation_penalty < 0:
            raise ValueError(f"saturation_penalty must be >= 0, got {self.saturation_penalty}")
        if len(self.kernels) != len(self.strides):
            raise ValueError(f"kernels and strides differ in length: {list(self.kernels)}, {list(self.strides)}")


class QueSTTokenizer(ChunkTokenizer):
    """QueST (``kind="quest"``).

    Args:
        normalizer: the action normaliser.
        horizon: ``H``.
        config: a :class:`QueSTConfig` (default: the CPU defaults).
        **fields: :class:`QueSTConfig` fields to override.
    """

    kind = "quest"
    learned = True
    lattice_ids = True

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, config: QueSTConfig | None = None,
                 **fields):
        cfg = make_config(QueSTConfig, config, fields, "QueSTTokenizer")
        super().__init__(normalizer, horizon, asdict(cfg))
        levels, width, kernels, strides, heads, dropout = (cfg.levels, cfg.width, cfg.kernels, cfg.strides,
                                                           cfg.heads, cfg.dropout)
        encoder_depth, decoder_depth = cfg.encoder_depth, cfg.decoder_depth
        length = horizon
        for s in strides:
            length = (length - 1) // s + 1
        self.K = length
        self.saturation_penalty = cfg.saturation_penalty
        d = width
        self.fsq = FSQ(levels)
        self.embed = nn.Linear(self.action_dim, d)
        self.convs = nn.Sequential(*(CausalConv(d, k, s) for k, s in zip(kernels, strides, strict=True)))
        self.register_buffer("pos", sincos(self.K, d), persistent=False)
        self.register_buffer("mask", additive(causal_mask(self.K)), persistent=False)
        self.encoder = nn.ModuleList(Block(d, heads, ff_width(d), dropout) for _ in range(encoder_depth))
        self.enc_norm = nn.LayerNorm(d)
        self.project_in = nn.Linear(d, self.fsq.dim)
        self.project_out = nn.Linear(self.fsq.dim, d)
        self.decoder = ChunkDecoder(horizon, self.action_dim, d, decoder_depth, heads, ff_width(d), dropout)

    @property
    def num_tokens(self) -> int:
        return self.K

    @property
    def vocab_size(self) -> int:
        return self.fsq.vocab_size

    def latents(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised chunk ``[B, H, D]`` → (codes ``[B, K, C]``, ids ``[B, K]``)."""
        return self.fsq(self.pre_latents(x))

    def pre_latents(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised chunk ``[B, H, D]`` → the latents before FSQ's bound, ``[B, K, C]``."""
        h = self.convs(self.embed(x).transpose(1, 2)).transpose(1, 2) + self.pos  # [B, K, d]
        for block in self.encoder:
            h = block(h, mask=self.mask)
        return self.project_in(self.enc_norm(h))

    def reconstruct(self, codes: torch.Tensor, first: torch.Tensor | None = None) -> torch.Tensor:
        """Codes ``[B, K, C]`` → normalised chunk ``[B, H, D]`` (``first``: the decoder's
        :meth:`~torchrl_oat.chunk_decoder.ChunkDecoder.first_half`, if computed)."""
        return self.decoder(self.project_out(codes), first=first)

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """L1 reconstruction loss on a normalised batch ``[B, H, D]``, plus the saturation penalty on the latents
        (the reported ``l1`` is the reconstruction's alone)."""
        z = self.pre_latents(x)
        codes, _ = self.fsq(z)
        l1 = F.l1_loss(self.reconstruct(codes).float(), x)
        penalty = self.saturation_penalty * saturation(z) if self.saturation_penalty else 0.0
        return l1 + penalty, {"l1": l1.item()}

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.latents(x)[1]

    def decode_constants(self) -> tuple[torch.Tensor, ...]:
        return (self.decoder.first_half(),)

    def _decode(self, ids: torch.Tensor, first: torch.Tensor | None = None) -> torch.Tensor:
        return self.reconstruct(self.fsq.ids_to_codes(ids), first).float()
