"""Finite scalar quantisation (Mentzer et al. 2023) with ids as ``long``: a thin layer over
vector-quantize-pytorch's ``FSQ``.

Each of the ``C`` latent dims is bounded (``tanh(z + shift) * half_l - offset``) and rounded with a
straight-through estimator to one of ``L_c`` levels; a code is the mixed-radix number of its levels
(basis ``[1, L_0, L_0 L_1, ...]``), so ``V = prod(L)`` and ids ↔ codes are exact inverses.

Examples:
    >>> fsq = FSQ([8, 5, 5, 5])
    >>> fsq.vocab_size
    1000
    >>> ids = torch.arange(1000)
    >>> torch.equal(fsq.codes_to_ids(fsq.ids_to_codes(ids)), ids)
    True
    >>> codes, ids = fsq(torch.randn(2, 8, 4))
    >>> codes.shape, ids.shape, ids.dtype
    (torch.Size([2, 8, 4]), torch.Size([2, 8]), torch.int64)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from vector_quantize_pytorch import FSQ as _LibFSQ

SATURATION_START = 2.0
"""Where FSQ's ``tanh`` bound turns flat: beyond ``|z| = 2`` its slope is at most 0.07, while every level is
reached inside ``|z| <= 1.5``."""


def saturation(z: torch.Tensor) -> torch.Tensor:
    """Mean of ``relu(|z| - 2) ** 2`` over pre-bound latents ``z [*B, C]``: zero inside the bound's working
    range, growing where the bound is flat and the codes stop receiving gradient.

    A tokenizer adds ``λ · saturation(z)`` to its loss (``saturation_penalty``): early in training a head can
    push the whole batch's latents into the tails together, every input then gets the same code and the gradient
    through the bound vanishes.

    Examples:
        >>> saturation(torch.tensor([0.0, 1.9, -3.0, 4.0])).item()
        1.25
    """
    return (z.float().abs() - SATURATION_START).clamp_min(0).square().mean()


class FSQ(nn.Module):
    """FSQ over the last dim ``C = len(levels)``; no projections (the caller owns them).

    Args:
        levels: levels per latent dim, e.g. ``[8, 5, 5, 5]`` (1000 codes).

    Shape:
        - forward: ``z [*B, C]`` → ``(codes [*B, C]`` in [-1, 1], ``ids [*B]`` long).
    """

    def __init__(self, levels: Sequence[int]):
        super().__init__()
        if len(levels) < 1 or min(levels) < 3:
            raise ValueError(f"FSQ levels must be >= 3 each, got {list(levels)}")
        self.levels = list(levels)
        self.fsq = _LibFSQ(levels=self.levels, dim=len(self.levels))

    @property
    def vocab_size(self) -> int:
        return math.prod(self.levels)

    @property
    def dim(self) -> int:
        return len(self.levels)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = z.shape[:-1]
        codes, ids = self.fsq(z.reshape(-1, 1, self.dim).float())  # the library wants [B, N, C]
        return codes.reshape(*batch, self.dim), ids.reshape(batch).long()

    def ids_to_codes(self, ids: torch.Tensor) -> torch.Tensor:
        """Ids ``[*B]`` → codes ``[*B, C]``."""
        return self.fsq.indices_to_codes(ids.long())

    def codes_to_ids(self, codes: torch.Tensor) -> torch.Tensor:
        """Codes ``[*B, C]`` → ids ``[*B]`` (long)."""
        return self.fsq.codes_to_indices(codes).long()
