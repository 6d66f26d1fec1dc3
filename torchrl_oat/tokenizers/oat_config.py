"""OAT's hyper-parameters (:class:`OATConfig`): the architecture and the training objective.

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
  nested dropout switches on — a curriculum. The fit loop reports progress through
  :meth:`~torchrl_oat.tokenizers.oat.OATTokenizer.set_progress`;
- ``prefix_queries``: the decoder's time queries get a learned offset per kept-prefix length;
- ``nested_balance``: ``γ``, each sample's squared error weighted by ``(mse / mse_k) ** γ`` (batch means) — with
  the plain loss the short prefixes' large errors dominate the gradient and the full length trains slowly.

Apart from the order, ``loss_steps`` and ``tail_weight`` weigh the chunk's steps: a closed loop executes only
the first ``num_exec`` actions of each chunk before it re-plans, so the loss can spend less on the rest.
``saturation_penalty`` (OAT× too) keeps the latents where FSQ's bound still passes gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

NESTED_MODES = ("pow2", "uniform")
NESTED_LOSSES = ("one", "full+one", "all")
SLOT_MASKINGS = ("token", "attention")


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


def step_weights(horizon: int, loss_steps: int | None, tail_weight: float) -> torch.Tensor | None:
    """Loss weights ``[H]`` of a chunk's steps: 1 for the first ``loss_steps``, ``tail_weight`` after, scaled to a
    mean of 1; ``None`` when every step weighs the same.

    Examples:
        >>> step_weights(4, 2, 0.5)
        tensor([1.3333, 1.3333, 0.6667, 0.6667])
        >>> step_weights(4, None, 0.5) is None and step_weights(4, 4, 0.5) is None
        True
    """
    if loss_steps is not None and loss_steps > horizon:
        raise ValueError(f"loss_steps ({loss_steps}) is longer than the chunk ({horizon} steps)")
    if loss_steps is None or loss_steps == horizon or tail_weight == 1.0:
        return None
    weights = torch.full((horizon,), tail_weight)
    weights[:loss_steps] = 1.0
    return weights / weights.mean()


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
    saturation_penalty: float = 1.0
    """Weight of :func:`~torchrl_oat.tokenizers.fsq.saturation` on the registers' pre-quantisation latents
    (0: none, the reference). Keeps them out of the flat tails of FSQ's ``tanh`` bound: early in training the
    zero-initialised head can push the whole batch's latents there together, every chunk then gets the same code,
    the gradient through the bound vanishes, and the run stalls for hundreds of steps (some seeds end 3x worse).
    With 1.0 six seeds' k = 8 MSE spread 1.5x instead of 5.3x (docs/tokenizers.md)."""
    loss_steps: int | None = None
    """The first ``loss_steps`` of the ``H`` actions (the part an env executes, e.g. 16 of 32) weigh 1 in the
    reconstruction loss and the others ``tail_weight``, the weights scaled to a mean of 1; ``None``: every step
    weighs the same (the reference)."""
    tail_weight: float = 1.0
    """Loss weight of the steps after ``loss_steps`` (0: they are not trained at all)."""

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
        object.__setattr__(self, "saturation_penalty", float(self.saturation_penalty))
        if self.saturation_penalty < 0:
            raise ValueError(f"saturation_penalty must be >= 0, got {self.saturation_penalty}")
        if self.loss_steps is not None and self.loss_steps < 1:
            raise ValueError(f"loss_steps must be >= 1 (or None: every step), got {self.loss_steps}")
        object.__setattr__(self, "tail_weight", float(self.tail_weight))
        if self.tail_weight < 0:
            raise ValueError(f"tail_weight must be >= 0, got {self.tail_weight}")


OAT_REFERENCE: dict[str, object] = {"nested_mode": "pow2", "nested_power": 0.0, "nested_loss": "one",
                                    "nested_encoder_grad": 1.0, "slot_masking": "token", "nested_warmup": 0.0,
                                    "prefix_queries": False, "nested_balance": 0.0, "saturation_penalty": 0.0}
"""The OAT reference's nested-dropout objective (one prefix per sample, k uniform over {1, 2, 4, 8}, from the
first step; no saturation penalty), kept by name so the paper's setting stays reproducible:
``OATConfig(**OAT_REFERENCE)``."""


__all__ = ["NESTED_LOSSES", "NESTED_MODES", "OAT_REFERENCE", "SLOT_MASKINGS", "OATConfig", "prefix_lengths",
           "prefix_probabilities", "step_weights"]
