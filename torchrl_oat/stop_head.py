"""``StopHead``: the learned stop decision of a token policy with adaptive depth.

At each allowed prefix length ``i`` (``lengths``, e.g. 1, 2, 4 of ``K = 8``) a decision may stop instead of
writing id ``i + 1``. The head is a linear map to a stop logit ``s_i``; the decision stops with probability
``σ(s_i)``. What the map reads (``reads``):

- ``"next"``: the decoder's (normalised) state at position ``i`` — the one that predicts id ``i + 1``, so a
  decision that stops after ``i`` ids has run ``i + 1`` forward passes;
- ``"drawn"``: the state at position ``i − 1`` (the one id ``i`` was drawn from) and the embedding row of id
  ``i``: the decision is taken right after drawing id ``i``, before the next pass, so stopping after ``i`` ids
  costs ``i`` passes, as a fixed prefix ``i`` does.

Its log-probability belongs to the decision's per-token log-probabilities: ``log σ(s_i)`` at the first ``PAD``
of a row that stops, ``log(1 − σ(s_i))`` added to the next id of a row that goes on. :meth:`StopHead.joint` gives
the same thing as one categorical per position over the ids and a last category, STOP, which is how the policy's
``get_dist`` scores stored ids; :meth:`StopHead.position_logits` places each reading's logits at the position
whose STOP they score.

A fresh head has zero weights and the bias ``logit(init)``: every observation stops with probability ``init``
at each length, and ``init = 0`` (bias ``−inf``) never stops — :meth:`StopHead.decide` then draws no random
number, so the policy writes the ids it would write without the head.

Examples:
    >>> import torch
    >>> head = StopHead(width=16, num_tokens=8, lengths=(1, 2, 4), init=0.25)
    >>> s = head.logit(torch.randn(3, 16))
    >>> torch.sigmoid(s)
    tensor([0.2500, 0.2500, 0.2500], grad_fn=<SigmoidBackward0>)
    >>> logp = head.joint(torch.zeros(3, 8, 5), torch.zeros(3, 8))  # 5 ids, then STOP
    >>> logp.shape, round(logp[0, 1].exp().sum().item(), 4), logp[0, 3, -1].item()
    (torch.Size([3, 8, 6]), 1.0, -inf)
    >>> drawn = StopHead(16, 8, (1, 2, 4), init=0.25, reads="drawn")  # reads [state, id row]: 32 inputs
    >>> drawn.position_logits(torch.randn(3, 8, 16), torch.randn(3, 8, 16)).shape
    torch.Size([3, 8])
    >>> never = StopHead(16, 8, (1,), init=0.0)
    >>> never.decide(never.logit(torch.randn(3, 16)), greedy=False)[0]  # no draw: it cannot stop
    tensor([False, False, False])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

READS = ("next", "drawn")
"""What a stop head may read: the state after the last id (``"next"``) or the one it was drawn from and its
embedding row (``"drawn"``)."""


class StopHead(nn.Linear):
    """The stop logit ``s = w · x + b`` (an ``nn.Linear(d_in, 1)``: its parameters are ``weight`` and ``bias``) at
    the prefix lengths ``lengths`` (each in ``[1, K)``), of a decoder state ``x [..., d]`` (``reads="next"``,
    ``d_in = d``) or of a state and an id's embedding row concatenated ``[..., 2d]`` (``"drawn"``)."""

    def __init__(self, width: int, num_tokens: int, lengths: Sequence[int], init: float = 0.0,
                 reads: str = "next"):
        if reads not in READS:
            raise ValueError(f"reads must be one of {READS}, got {reads!r}")
        super().__init__(width if reads == "next" else 2 * width, 1)
        if not 0.0 <= init < 1.0:
            raise ValueError(f"init must lie in [0, 1), got {init}")
        self.reads = reads
        self.lengths = tuple(lengths)
        nn.init.zeros_(self.weight)
        nn.init.constant_(self.bias, math.log(init / (1 - init)) if init > 0 else float("-inf"))
        at = torch.zeros(num_tokens, dtype=torch.bool)
        at[list(self.lengths)] = True
        self.register_buffer("at", at, persistent=False)  # [K]: the positions where a row may stop

    def logit(self, x: torch.Tensor, row: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised decoder states ``[..., d]`` (and, reading ``"drawn"``, the embedding rows ``[..., d]`` of the
        ids drawn from them) → stop logits ``[...]`` (fp32)."""
        if (row is None) != (self.reads == "next"):
            raise ValueError(f"a stop head reading {self.reads!r} takes "
                             f"{'a state only' if self.reads == 'next' else 'a state and the drawn id row'}")
        if row is not None:  # an embedding row's scale is the embedding's; the state is normalised already
            x = torch.cat([x, F.layer_norm(row, row.shape[-1:])], dim=-1)
        return super().forward(x).squeeze(-1).float()

    def position_logits(self, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Teacher-forced: normalised states ``[*B, k, d]`` and the embedding rows of the ids at the same
        positions ``[*B, k, d]`` → the logit of STOP at each position ``[*B, k]`` (at position ``i``: stopping
        after ``i`` ids; read from position ``i`` itself, or from position ``i − 1`` and its id, per ``reads``)."""
        if self.reads == "next":
            return self.logit(x)
        s = self.logit(x, rows)  # [*B, k]: stop after the id at each position, i.e. at the next one
        return F.pad(s[..., :-1], (1, 0))  # position 0 never stops (``at`` excludes it)

    def joint(self, logits: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Per-position logits over the ids ``[*B, k, V]`` and stop logits ``[*B, k]`` → log-probabilities over
        the ids and STOP ``[*B, k, V + 1]``: ``log σ(s)`` for STOP and ``log(1 − σ(s))`` added to the ids' where
        a row may stop; STOP impossible elsewhere."""
        at = self.at[: logits.shape[-2]]
        go = torch.where(at, F.logsigmoid(-s), 0.0)
        halt = torch.where(at, F.logsigmoid(s), float("-inf"))
        return torch.cat([logits.log_softmax(-1) + go[..., None], halt[..., None]], dim=-1)

    def decide(self, s: torch.Tensor, greedy: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Stop logits ``[B]`` → (the rows that stop ``[B]`` bool, ``log σ(s)``, ``log(1 − σ(s))``). Greedy: where
        ``σ(s) > 1/2``; else a Bernoulli draw — skipped (no random number used) where no row can stop."""
        if greedy:
            halt = s > 0
        elif torch.isneginf(s).all():
            halt = torch.zeros_like(s, dtype=torch.bool)
        else:
            halt = torch.rand_like(s) < torch.sigmoid(s)
        return halt, F.logsigmoid(s), F.logsigmoid(-s)
