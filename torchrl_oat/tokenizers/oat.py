"""OAT: Ordered Action Tokenization (Liu et al., RSS 2026), and its OAT× ablation (no nested dropout).

Encoder: each action step is embedded (linear + fixed sin/cos time embedding) and ``K`` learned register
tokens are appended; pre-norm transformer layers run under a mask where actions attend to all actions (not
to registers) and register ``i`` attends to all actions and registers ``0..i`` (causal among registers).
A zero-initialised head maps each register to the FSQ latent (``C`` dims), and FSQ gives one id per register.

Decoder: the ``K`` latents are embedded (linear + sin/cos slot embedding); ``H`` fixed time queries, causal
among themselves, cross-attend to them. Nested dropout keeps a prefix of ``k`` slots and replaces the rest by
one learned mask vector, so early tokens carry the coarse structure and any prefix decodes. Decoding ``k < K``
ids does the same.

The objective (nested dropout's prefix distribution and weighting, the curriculum, the per-step loss weights)
is configured by :class:`~torchrl_oat.tokenizers.oat_config.OATConfig`, described in that module.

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

from dataclasses import asdict

import torch
from torch import nn

from torchrl_oat.chunk_decoder import ChunkDecoder
from torchrl_oat.config import make_config
from torchrl_oat.keys import PAD
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.tokenizers.fsq import FSQ, saturation
from torchrl_oat.tokenizers.oat_config import OATConfig, prefix_lengths, prefix_probabilities, step_weights
from torchrl_oat.transformer import Block, additive, ff_width, sincos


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


class OATTokenizer(ChunkTokenizer):
    """The OAT tokenizer (``kind="oat"``); ``nested_dropout=False`` gives OAT× (``kind="oatx"``).

    Args:
        normalizer: the action normaliser (``D = normalizer.action_dim``).
        horizon: ``H`` (32 in the paper).
        config: an :class:`OATConfig` (default: the CPU defaults).
        **fields: :class:`OATConfig` fields to override (``width=64``...).

    Shape:
        - ``encode``: ``[*B, H, D]`` → ``[*B, K]``; ``decode``: ``[*B, k]`` → ``[*B, H, D]``, 1 ≤ k ≤ K.
    """

    kind = "oat"
    prefix_decodable = True
    learned = True
    lattice_ids = True

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, config: OATConfig | None = None, **fields):
        cfg = make_config(OATConfig, config, fields, f"{type(self).__name__}")
        super().__init__(normalizer, horizon, asdict(cfg))
        num_tokens, levels, width, heads, dropout = cfg.num_tokens, cfg.levels, cfg.width, cfg.heads, cfg.dropout
        self.K, self.nested_dropout = num_tokens, cfg.nested_dropout
        self.nested_loss, self.nested_warmup, self.slot_masking = cfg.nested_loss, cfg.nested_warmup, cfg.slot_masking
        self.nested_encoder_grad, self.nested_balance = cfg.nested_encoder_grad, cfg.nested_balance
        self.saturation_penalty = cfg.saturation_penalty
        self.progress = 1.0  # share of the training run done; set by the fit loop (a custom loop may leave it)
        self.fsq = FSQ(levels)
        D, d, C = self.action_dim, width, self.fsq.dim
        # encoder
        self.action_embed = nn.Linear(D, d)
        self.registers = nn.Parameter(torch.randn(num_tokens, d) * 0.02)
        self.register_buffer("time_embed", sincos(horizon, d), persistent=False)  # [H, d]
        self.register_buffer("enc_mask", additive(register_mask(horizon, num_tokens)), persistent=False)
        self.encoder = nn.ModuleList(Block(d, heads, ff_width(d), dropout) for _ in range(cfg.encoder_depth))
        self.enc_norm = nn.LayerNorm(d)
        self.to_latent = nn.Linear(d, C)
        nn.init.zeros_(self.to_latent.weight)
        nn.init.zeros_(self.to_latent.bias)
        # decoder
        self.latent_embed = nn.Linear(C, d)
        self.register_buffer("slot_embed", sincos(num_tokens, d), persistent=False)  # [K, d]
        self.mask_token = nn.Parameter(torch.randn(d) * 0.02)
        lengths = prefix_lengths(num_tokens, cfg.nested_mode)
        self.register_buffer("prefix_choices", lengths, persistent=False)
        self.register_buffer("prefix_probs", prefix_probabilities(lengths, cfg.nested_power), persistent=False)
        self.decoder = ChunkDecoder(horizon, D, d, cfg.decoder_depth, heads, ff_width(d), dropout,
                                    query_sets=num_tokens if cfg.prefix_queries else 0)
        self.register_buffer("step_weights", step_weights(horizon, cfg.loss_steps, cfg.tail_weight),
                             persistent=False)  # [H], or None: every step weighs the same

    @property
    def num_tokens(self) -> int:
        return self.K

    @property
    def vocab_size(self) -> int:
        return self.fsq.vocab_size

    # -- model ---------------------------------------------------------------------------------------
    def latents(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised chunk ``[B, H, D]`` → (FSQ codes ``[B, K, C]``, ids ``[B, K]``)."""
        return self.fsq(self.pre_latents(x))

    def pre_latents(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised chunk ``[B, H, D]`` → the registers' latents before FSQ's bound, ``[B, K, C]``."""
        B, H, _ = x.shape
        h = self.action_embed(x) + self.time_embed  # [B, H, d]
        h = torch.cat([h, self.registers.expand(B, -1, -1).to(h.dtype)], dim=1)  # [B, H + K, d]
        *first, final = self.encoder
        for block in first:
            h = block(h, mask=self.enc_mask)
        h = final(h, mask=self.enc_mask, last=self.K)  # [B, K, d]: only the registers' outputs are used
        return self.to_latent(self.enc_norm(h))  # [B, K, C]

    def reconstruct(self, codes: torch.Tensor, keep: torch.Tensor | None = None,
                    first: torch.Tensor | None = None) -> torch.Tensor:
        """Codes ``[B, K, C]`` → normalised chunk ``[B, H, D]``, keeping the first ``keep [B]`` slots
        (``first``: the decoder's :meth:`~torchrl_oat.chunk_decoder.ChunkDecoder.first_half`, if computed)."""
        slots = self.latent_embed(codes) + self.slot_embed  # [B, K, d]
        if keep is None:
            full = torch.full(codes.shape[:1], self.K - 1, device=codes.device)
            return self.decoder(slots, query_set=full, first=first)
        masked = torch.arange(self.K, device=codes.device) >= keep[:, None]  # [B, K], a suffix
        if self.slot_masking == "attention":
            hidden = torch.zeros(masked.shape, device=codes.device).masked_fill(masked, float("-inf"))
            # [B, 1, 1, K]: broadcast over heads and queries
            return self.decoder(slots, context_mask=hidden[:, None, None, :], query_set=keep - 1, first=first)
        slots = torch.where(masked[..., None], self.mask_token.to(slots.dtype), slots)
        return self.decoder(slots, query_set=keep - 1, first=first)

    def sample_prefix(self, batch: int, shorter: bool = False) -> torch.Tensor:
        """Nested dropout: a kept prefix length per sample ``[B]`` (``shorter``: only lengths below ``K``)."""
        probs = self.prefix_probs[:-1] if shorter else self.prefix_probs  # the support ends with K
        return self.prefix_choices[torch.multinomial(probs, batch, replacement=True)]

    def set_progress(self, fraction: float) -> None:
        """Tell the curriculum how far training is (``step / steps``; called by the fit loop every step)."""
        self.progress = fraction

    def training_prefixes(self, batch: int) -> torch.Tensor | None:
        """The prefix lengths the loss decodes each sample at, ``[P, B]`` (``P`` = 1, 2 or the support size);
        ``None`` when this step trains the full length alone (OAT×, or during ``nested_warmup``)."""
        if not self.nested_dropout or self.progress < self.nested_warmup or len(self.prefix_choices) == 1:
            return None
        if self.nested_loss == "one":
            return self.sample_prefix(batch)[None]
        if self.nested_loss == "full+one":
            full = torch.full((1, batch), self.K, device=self.prefix_choices.device)
            return torch.cat([full, self.sample_prefix(batch, shorter=True)[None]])
        return self.prefix_choices[:, None].expand(-1, batch)  # "all"

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss on a normalised batch ``[B, H, D]``: MSE of the nested-dropout reconstructions, plus the
        saturation penalty on the latents (the reported ``mse`` is the reconstruction's alone)."""
        z = self.pre_latents(x)
        codes, _ = self.fsq(z)
        penalty = self.saturation_penalty * saturation(z) if self.saturation_penalty else 0.0
        keep = self.training_prefixes(x.shape[0])  # [P, B] or None
        if keep is None:
            loss = self.squared_error(self.reconstruct(codes), x).mean()
        else:  # every (prefix, sample) pair in one decoder pass over P * B rows
            P, keep = keep.shape[0], keep.reshape(-1)
            codes = codes.repeat(P, 1, 1)  # [P * B, K, C]
            if self.nested_encoder_grad != 1.0:  # shorter prefixes press on the encoder by this factor only
                scaled = codes.detach() + self.nested_encoder_grad * (codes - codes.detach())
                codes = torch.where((keep < self.K)[:, None, None], scaled, codes)
            recon = self.reconstruct(codes, keep)  # [P * B, H, D]
            err = self.squared_error(recon, x.repeat(P, 1, 1)).mean(dim=(1, 2))  # [P * B]
            loss = err.mean()
            if self.nested_balance:
                loss = (err * self.balance_weights(err.detach(), keep)).mean()
            return loss + penalty, {"mse": err.mean().item()}
        return loss + penalty, {"mse": loss.item()}

    def squared_error(self, recon: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Per-element squared error ``[N, H, D]`` of a reconstruction against its target, each step weighted by
        ``loss_steps`` / ``tail_weight``."""
        err = (recon.float() - x).square()
        return err if self.step_weights is None else err * self.step_weights[:, None]

    def balance_weights(self, err: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """``nested_balance``: per-sample weights ``(mean(err) / mean(err | k)) ** γ`` ``[N]`` from errors ``err [N]``
        of samples decoded at prefix lengths ``keep [N]`` (the batch's own means; no gradient flows through them).

        Examples:
            >>> norm = ActionNormalizer(-torch.ones(2), torch.ones(2))
            >>> tok = OATTokenizer(norm, horizon=4, width=16, heads=2, nested_balance=1.0)
            >>> tok.balance_weights(torch.tensor([4.0, 4.0, 1.0, 1.0]), torch.tensor([1, 1, 8, 8]))
            tensor([0.6250, 0.6250, 2.5000, 2.5000])
        """
        total = torch.zeros(self.K + 1, device=err.device).index_add_(0, keep, err)
        count = torch.zeros(self.K + 1, device=err.device).index_add_(0, keep, torch.ones_like(err))
        return (err.mean() / (total / count.clamp(min=1)).clamp(min=1e-12)[keep]) ** self.nested_balance

    # -- ChunkTokenizer ------------------------------------------------------------------------------
    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.latents(x)[1]

    def decode_constants(self) -> tuple[torch.Tensor, ...]:
        return (self.decoder.first_half(),)

    def _decode(self, ids: torch.Tensor, first: torch.Tensor | None = None) -> torch.Tensor:
        B, k = ids.shape
        full = torch.zeros(B, self.K, dtype=torch.long, device=ids.device)
        full[:, :k] = ids.clamp_min(0)  # the suffix (and a ragged row's PAD) is replaced by the mask token below
        codes = self.fsq.ids_to_codes(full)  # [B, K, C]
        keep = (ids != PAD).sum(1)  # [B]: each row's prefix (k when no row is ragged)
        return self.reconstruct(codes, keep, first).float()


class OATxTokenizer(OATTokenizer):
    """OAT× — OAT trained without nested dropout (the paper's ordering ablation)."""

    kind = "oatx"

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, config: OATConfig | None = None, **fields):
        super().__init__(normalizer, horizon, config, **{**fields, "nested_dropout": False})
