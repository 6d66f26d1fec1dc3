"""OAT: Ordered Action Tokenization (Liu et al., RSS 2026), and its OAT× ablation (no nested dropout).

Encoder: each action step is embedded (linear + fixed sin/cos time embedding) and ``K`` learned register
tokens are appended; pre-norm transformer layers run under a mask where actions attend to all actions (not
to registers) and register ``i`` attends to all actions and registers ``0..i`` (causal among registers).
A zero-initialised head maps each register to the FSQ latent (``C`` dims), and FSQ gives one id per register.

Decoder: the ``K`` latents are embedded (linear + sin/cos slot embedding); ``H`` fixed time queries, causal
among themselves, cross-attend to them. Nested dropout keeps a prefix of ``k`` slots and replaces the rest by
one learned mask vector, so early tokens carry the coarse structure and any prefix decodes. Decoding ``k < K``
ids does the same.

The nested-dropout objective has eight knobs (the reference's: ``pow2``, power 0, ``"one"``, encoder factor 1,
``"token"``, no warm-up, no prefix queries, balance 0; the package default adds the warm-up, prefix queries and
balance 2):

- ``nested_mode``: the prefix lengths drawn from, {1, 2, 4, ..., K} (``"pow2"``) or 1..K (``"uniform"``);
- ``nested_power``: ``P(k) ∝ k ** power`` over them (0: uniform; larger values favour the full length);
- ``nested_loss``: how many prefixes each sample is decoded at — ``"one"`` drawn ``k``; ``"full+one"`` the full
  length and one drawn ``k < K`` (the loss averages both; the encoder runs once, the decoder on ``2B`` rows);
  ``"all"`` every length of the support (Matryoshka-style, ``len(support)`` decoder rows per sample);
- ``nested_encoder_grad``: the factor on the gradient that reconstructions from a shorter prefix send into
  the encoder (1: the reference; 0: the encoder learns from the full length alone and only the decoder learns
  to decode prefixes) — how hard the order is pressed on the code;
- ``slot_masking``: how a dropped slot is hidden — ``"token"`` (the reference) replaces it by the learned mask
  vector; ``"attention"`` removes it from the decoder's cross-attention, so a prefix is decoded from exactly its
  ``k`` slots and the full length sees no mask vectors;
- ``nested_warmup``: the share of the training run trained as OAT× (every sample at the full length) before
  nested dropout switches on — a curriculum. The fit loop reports progress through :meth:`set_progress`;
- ``prefix_queries``: the decoder's time queries get a learned offset per kept-prefix length;
- ``nested_balance``: ``γ``, each sample's squared error weighted by ``(mse / mse_k) ** γ`` (batch means) — with
  the plain loss the short prefixes' large errors dominate the gradient and the full length trains slowly.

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

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_oat.chunk_decoder import ChunkDecoder
from torchrl_oat.config import make_config
from torchrl_oat.keys import PAD
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.tokenizers.fsq import FSQ
from torchrl_oat.transformer import Block, additive, ff_width, sincos

NESTED_MODES = ("pow2", "uniform")
NESTED_LOSSES = ("one", "full+one", "all")
SLOT_MASKINGS = ("token", "attention")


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


def prefix_probabilities(lengths: torch.Tensor, power: float) -> torch.Tensor:
    """``P(k) ∝ k ** power`` over the prefix lengths (power 0: uniform).

    Examples:
        >>> prefix_probabilities(torch.tensor([1, 2, 4, 8]), 1.0)
        tensor([0.0667, 0.1333, 0.2667, 0.5333])
    """
    weights = lengths.double() ** power
    return (weights / weights.sum()).float()


@dataclass(frozen=True)
class OATConfig:
    """OAT's hyper-parameters. The defaults are the CPU defaults the recipes use; the paper's architecture is
    the same except ``width=256``, ``decoder_depth=4`` and ``dropout=0.1``, and its objective is
    :data:`OAT_REFERENCE` (no warm-up, no balance, no prefix queries)."""

    num_tokens: int = 8
    """``K`` registers."""
    levels: tuple[int, ...] = (8, 5, 5, 5)
    """FSQ levels (1000 codes, ``C = 4``)."""
    width: int = 128
    """Model width ``d`` (the paper: 256; 128 trains furthest in a few CPU minutes)."""
    encoder_depth: int = 2
    """Encoder layers."""
    decoder_depth: int = 2
    """Decoder layers (the paper: 4; 2 layers take 1.6x the steps in the same CPU time and reach a lower MSE
    there, docs/tokenizers.md)."""
    heads: int = 4
    """Attention heads."""
    dropout: float = 0.0
    """Dropout rate (the paper: 0.1; see :mod:`~torchrl_oat.transformer` for its CPU cost)."""
    nested_dropout: bool = True
    """Train with nested dropout (OAT) or without (OAT×)."""
    nested_mode: str = "pow2"
    """``"pow2"`` or ``"uniform"``: the prefix lengths nested dropout draws from."""
    nested_power: float = 0.0
    """``P(k) ∝ k ** nested_power`` over those lengths."""
    nested_loss: str = "one"
    """``"one"``, ``"full+one"`` or ``"all"`` prefixes decoded per sample (see the module)."""
    nested_encoder_grad: float = 1.0
    """Gradient factor of the shorter-prefix reconstructions into the encoder."""
    slot_masking: str = "token"
    """``"token"`` or ``"attention"`` (see the module)."""
    nested_warmup: float = 1 / 3
    """Share of the training run (in [0, 1)) trained as OAT× before nested dropout switches on (the reference:
    0). Over three seeds at the CPU budget, 1/3 gives a ~12% lower k = 8 MSE than 0, and a 10-20% higher k = 1
    and 2 MSE (docs/tokenizers.md)."""
    prefix_queries: bool = True
    """Give the decoder's time queries a learned offset per kept-prefix length (zero at initialisation), so that
    the decoder knows how many slots it decodes from, not only through the mask vectors it attends to."""
    nested_balance: float = 2.0
    """``γ`` (the reference: 0): weight each sample's squared error by ``(mse / mse_k) ** γ`` (batch means, no
    gradient). 0: the plain MSE, where the short prefixes' larger errors dominate the gradient; 1: every prefix
    length ``k`` contributes the same relative improvement (the gradient of ``Σ_k share_k log mse_k``, at the
    plain loss's scale); above 1 the longer prefixes, whose errors are smaller, weigh more still. γ = 2 trades a
    2.5x higher k = 1 MSE for a ~2x lower full-length one at the CPU budget (docs/tokenizers.md)."""

    def __post_init__(self):
        object.__setattr__(self, "levels", tuple(self.levels))
        if self.num_tokens < 1:
            raise ValueError(f"num_tokens must be >= 1, got {self.num_tokens}")
        if self.encoder_depth < 1 or self.decoder_depth < 1:
            raise ValueError(f"encoder_depth and decoder_depth must be >= 1, got {self.encoder_depth}, "
                             f"{self.decoder_depth}")
        if self.nested_mode not in NESTED_MODES:
            raise ValueError(f"nested_mode must be one of {NESTED_MODES}, got {self.nested_mode!r}")
        if self.nested_loss not in NESTED_LOSSES:
            raise ValueError(f"nested_loss must be one of {NESTED_LOSSES}, got {self.nested_loss!r}")
        if not 0.0 <= self.nested_warmup < 1.0:
            raise ValueError(f"nested_warmup must lie in [0, 1) (a share of the training run), "
                             f"got {self.nested_warmup}")
        if not 0.0 <= self.nested_encoder_grad <= 1.0:
            raise ValueError(f"nested_encoder_grad must lie in [0, 1], got {self.nested_encoder_grad}")
        object.__setattr__(self, "nested_balance", float(self.nested_balance))
        if self.nested_balance < 0:
            raise ValueError(f"nested_balance must be >= 0, got {self.nested_balance}")
        if self.slot_masking not in SLOT_MASKINGS:
            raise ValueError(f"slot_masking must be one of {SLOT_MASKINGS}, got {self.slot_masking!r}")


OAT_REFERENCE: dict[str, object] = {"nested_mode": "pow2", "nested_power": 0.0, "nested_loss": "one",
                                    "nested_encoder_grad": 1.0, "slot_masking": "token", "nested_warmup": 0.0,
                                    "prefix_queries": False, "nested_balance": 0.0}
"""The OAT reference's nested-dropout objective (one prefix per sample, k uniform over {1, 2, 4, 8}, from the
first step), kept by name so the paper's setting stays reproducible: ``OATConfig(**OAT_REFERENCE)``."""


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
        *first, final = self.encoder
        for block in first:
            h = block(h, mask=self.enc_mask)
        h = final(h, mask=self.enc_mask, last=self.K)  # [B, K, d]: only the registers' outputs are used
        z = self.to_latent(self.enc_norm(h))  # [B, K, C]
        return self.fsq(z)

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
        """Training loss on a normalised batch ``[B, H, D]``: MSE of the nested-dropout reconstructions."""
        codes, _ = self.latents(x)
        keep = self.training_prefixes(x.shape[0])  # [P, B] or None
        if keep is None:
            loss = F.mse_loss(self.reconstruct(codes).float(), x)
        else:  # every (prefix, sample) pair in one decoder pass over P * B rows
            P, keep = keep.shape[0], keep.reshape(-1)
            codes = codes.repeat(P, 1, 1)  # [P * B, K, C]
            if self.nested_encoder_grad != 1.0:  # shorter prefixes press on the encoder by this factor only
                scaled = codes.detach() + self.nested_encoder_grad * (codes - codes.detach())
                codes = torch.where((keep < self.K)[:, None, None], scaled, codes)
            recon = self.reconstruct(codes, keep)  # [P * B, H, D]
            err = (recon.float() - x.repeat(P, 1, 1)).square().mean(dim=(1, 2))  # [P * B]
            loss = err.mean()
            if self.nested_balance:
                loss = (err * self.balance_weights(err.detach(), keep)).mean()
            return loss, {"mse": err.mean().item()}
        return loss, {"mse": loss.item()}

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
