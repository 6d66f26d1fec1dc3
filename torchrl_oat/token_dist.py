"""``TokenDist``: the token policy's per-position categorical, which reads ``PAD`` suffixes.

A variable-length sequence (FAST) ends at ``EOS`` and is stored with ``PAD`` after it; a fixed-length prefix that
stopped early (adaptive depth) is stored with ``PAD`` after it too. ``after_end`` marks the positions past a
sequence's end.

Examples:
    >>> import torch
    >>> dist = TokenDist(torch.zeros(1, 3, 4), eos=3)   # uniform over 4 ids, id 3 is EOS
    >>> dist.log_prob(torch.tensor([[0, -1, -1]])).exp()  # t1, then EOS, then nothing
    tensor([[0.2500, 0.2500, 1.0000]])
"""

from __future__ import annotations

import torch

from torchrl_oat.keys import PAD


def after_end(pad: torch.Tensor) -> torch.Tensor:
    """``[*B, k]`` PAD mask → the positions whose predecessor is PAD too (past the end-of-sequence slot)."""
    return torch.cat([torch.zeros_like(pad[..., :1]), pad[..., :-1]], dim=-1)


class TokenDist(torch.distributions.Categorical):
    """Per-position categorical over the policy's output ids ``[*B, k]`` that understands ``PAD`` suffixes.

    ``log_prob(ids)`` scores the first ``PAD`` of a sequence as its ``EOS`` and every later position as 0
    (log 1): the sequence has ended. For a fixed-length tokenizer a ``PAD`` suffix is a prefix that stopped
    early (adaptive depth): its positions score 0.
    """

    def __init__(self, logits: torch.Tensor, eos: int | None, raw_logits: torch.Tensor | None = None):
        super().__init__(logits=logits)
        self.eos = eos
        self.raw_logits = logits if raw_logits is None else raw_logits
        """The temperature-scaled logits before the top-k truncation ``[*B, k, V_out]`` (finite everywhere:
        what a KL penalty to a reference policy compares)."""

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        pad = value == PAD
        if not pad.any():
            return super().log_prob(value)
        if self.eos is None:  # a fixed-length tokenizer's ragged prefix (adaptive depth): the ids after it are unused
            return super().log_prob(value.clamp_min(0)).masked_fill(pad, 0.0)
        lp = super().log_prob(torch.where(pad, self.eos, value))
        return lp.masked_fill(after_end(pad), 0.0)


__all__ = ["TokenDist", "after_end"]
