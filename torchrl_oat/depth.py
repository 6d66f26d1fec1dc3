"""Adaptive autoregressive depth: each decision decides how many of OAT's ordered ids it needs.

Any prefix of OAT's ids decodes, coarse to fine, so a decision may stop early where a short prefix is enough
and spend all ``K`` ids where it is not. A :class:`DepthRule` stops a row at one of its allowed lengths
(default ``1, 2, 4, .. K``); :class:`AdaptiveActor` runs a :class:`~torchrl_oat.policy.TokenPolicy` under a
rule and writes ragged ids ``[*B, K]`` (a ``PAD`` suffix after each row's prefix, which a prefix-decodable
tokenizer decodes row by row) and the length each decision used at ``("vla_action", "depth")``. No
retraining: the rules read what the policy and the tokenizer already compute.

- :class:`ConfidenceRule` — stop at length ``i`` when the policy's distribution of the next id is
  concentrated: its largest probability (under the policy's temperature and top-k) ≥ ``threshold``
  (``measure="max_prob"``), or its entropy ≤ ``threshold`` nats (``measure="entropy"``). Deciding costs the
  next id's forward pass, which is not sampled when the row stops. ``stop_when="uncertain"`` turns the test
  around (stop when the next id is *not* concentrated): a prefix decodes to the tokenizer's estimate over
  every continuation, which may serve better than one uncertain draw. ``reads="drawn"`` tests the
  distribution the last id was drawn from instead (the policy computed it already, so a decision that stops
  at ``i`` ids costs ``i`` forward passes, not ``i + 1``).
- :class:`RefinementRule` — at each allowed length after the first, decode the new prefix and the previous
  one and stop when the executed part of the chunk (its first ``num_exec`` actions) moved by less than
  ``threshold`` (root mean square, normalised action units): the prefix has converged. Its shortest length is
  the second allowed one. It reads ids only, so it decides right after drawing them (``reads = "drawn"``).

At the extremes each rule is a fixed prefix: a confidence threshold of 0 probability stops at the first
allowed length, one above 1 never stops (``K``) (the other way round with ``stop_when="uncertain"``); a
refinement threshold of 0 never stops, an infinite one stops at the second allowed length.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.policy import TokenPolicy
    >>> policy = TokenPolicy(obs_dim=5, num_tasks=1, vocab_size=1000, num_tokens=8, width=32, depth=1)
    >>> td = TensorDict({"observation_history": torch.randn(3, 2, 5), "task": torch.ones(3, 1)}, [3])
    >>> out = AdaptiveActor(policy, ConfidenceRule(0.0))(td)   # every row stops at the first length
    >>> out["vla_action", "tokens"][:, 1:].eq(-1).all().item(), out["vla_action", "depth"].tolist()
    (True, [1, 1, 1])
    >>> AdaptiveActor(policy, ConfidenceRule(1.1))(td)["vla_action", "depth"].tolist()  # never stops
    [8, 8, 8]
    >>> AdaptiveActor(policy, ConfidenceRule(0.0, reads="drawn"))(td)["vla_action", "depth"].tolist()
    [1, 1, 1]
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_oat import keys
from torchrl_oat.keys import DEPTH_KEY, LOG_PROB_KEY, PAD, TOKEN_LOG_PROB_KEY
from torchrl_oat.wrapper import Wrapper

MEASURES = ("max_prob", "entropy")
STOP_WHEN = ("confident", "uncertain")
READS = ("next", "drawn")


def default_lengths(num_tokens: int) -> tuple[int, ...]:
    """``1, 2, 4, .. K`` (powers of two below ``K``, then ``K``)."""
    return tuple(sorted({2**j for j in range(int(math.log2(num_tokens)) + 1) if 2**j < num_tokens} | {num_tokens}))


class DepthRule:
    """Where a decision may stop, and when. Subclasses implement :meth:`stops`.

    Args:
        lengths: the allowed prefix lengths (default ``1, 2, 4, .. K``); each a multiple of the policy's block
            size; ``K`` is always the last.

    ``reads``: which block's log-probabilities :meth:`stops` is given at length ``i``: ``"next"`` (ids
    ``i .. i + n - 1``, not drawn yet) or ``"drawn"`` (the block ending at ``i``).
    """

    reads = "next"

    def __init__(self, threshold: float, lengths: Sequence[int] | None = None):
        self.threshold = float(threshold)
        self.lengths = None if lengths is None else tuple(sorted({int(k) for k in lengths}))
        self._lengths: tuple[int, ...] = ()

    def bind(self, policy, tokenizer=None, num_exec: int | None = None) -> DepthRule:
        """Check the rule against a policy (and the tokenizer it writes for) before a decision."""
        K, b = policy.num_tokens, policy.block_size
        if getattr(policy, "stop_head", None) is not None:
            raise ValueError("this policy has a learned stop head: it decides its own depth, not a depth rule")
        if policy.eos is not None:
            raise ValueError("adaptive depth needs a fixed-length, prefix-decodable tokenizer; this policy writes "
                             "variable-length sequences (FAST)")
        if tokenizer is not None and not tokenizer.prefix_decodable:
            raise ValueError(f"adaptive depth needs a prefix-decodable tokenizer; {tokenizer.kind} decodes only "
                             f"{list(tokenizer.prefix_lengths)} ids")
        lengths = tuple(sorted(set(self.lengths or default_lengths(K)) | {K}))
        bad = [k for k in lengths if not 1 <= k <= K or k % b]
        if bad:
            raise ValueError(f"allowed lengths must lie in [1, {K}] and be multiples of the block size {b}, got {bad}")
        self._lengths = lengths
        return self

    def __call__(self, i: int, ids: torch.Tensor, logp: torch.Tensor) -> torch.Tensor | None:
        """The rows that end at ``i`` ids ``[B]`` (``None`` when ``i`` is not an allowed length)."""
        if i not in self._lengths[:-1]:
            return None
        return self.stops(i, ids, logp)

    def stops(self, i: int, ids: torch.Tensor, logp: torch.Tensor) -> torch.Tensor | None:
        """The rows that end at the allowed length ``i``: ids so far ``[B, i]``, the log-probabilities over what
        sampling draws from ``[B, n, V']`` (temperature, top-k) of the block :attr:`reads` names."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.threshold:g})"


class ConfidenceRule(DepthRule):
    """Stop at an allowed length when the next id's distribution is concentrated (see the module).

    Args:
        threshold: ``τ``: the largest probability at least ``τ`` (``max_prob``), or the entropy at most ``τ``
            nats (``entropy``).
        measure: ``"max_prob"`` or ``"entropy"``.
        stop_when: ``"confident"`` (the test above) or ``"uncertain"`` (its negation).
        reads: ``"next"`` (the next id's distribution; one forward pass more where a row stops) or ``"drawn"``
            (the distribution the last id was drawn from).
        lengths: the allowed lengths (default ``1, 2, 4, .. K``).
    """

    def __init__(self, threshold: float, measure: str = "max_prob", stop_when: str = "confident",
                 reads: str = "next", lengths: Sequence[int] | None = None):
        if measure not in MEASURES:
            raise ValueError(f"measure must be one of {', '.join(MEASURES)}, got {measure!r}")
        if stop_when not in STOP_WHEN:
            raise ValueError(f"stop_when must be one of {', '.join(STOP_WHEN)}, got {stop_when!r}")
        if reads not in READS:
            raise ValueError(f"reads must be one of {', '.join(READS)}, got {reads!r}")
        super().__init__(threshold, lengths)
        self.measure, self.stop_when, self.reads = measure, stop_when, reads
        self._log_threshold = math.log(self.threshold) if self.threshold > 0 else -math.inf

    def stops(self, i: int, ids: torch.Tensor, logp: torch.Tensor) -> torch.Tensor:
        if self.measure == "max_prob":
            confident = (logp.amax(-1) >= self._log_threshold).all(-1)  # every id of the block
        else:
            confident = (-(logp.exp() * logp).sum(-1) <= self.threshold).all(-1)
        return confident if self.stop_when == "confident" else ~confident

    def __repr__(self) -> str:
        return (f"ConfidenceRule({self.threshold:g}, {self.measure!r}, stop_when={self.stop_when!r}, "
                f"reads={self.reads!r})")


class RefinementRule(DepthRule):
    """Stop at an allowed length when it moved the executed part of the decoded chunk by less than
    ``threshold`` (RMS, normalised units) from the previous allowed length (see the module).

    Args:
        threshold: ``δ``.
        lengths: the allowed lengths (default ``1, 2, 4, .. K``).
    """

    reads = "drawn"  # it decodes the ids drawn so far: deciding needs no further forward pass

    def __init__(self, threshold: float, lengths: Sequence[int] | None = None):
        super().__init__(threshold, lengths)
        self.tokenizer, self.num_exec = None, None
        self._previous: torch.Tensor | None = None

    def bind(self, policy, tokenizer=None, num_exec: int | None = None) -> RefinementRule:
        if tokenizer is None or num_exec is None:
            raise ValueError("RefinementRule decodes prefixes: bind it with the tokenizer and num_exec")
        self.tokenizer, self.num_exec, self._previous = tokenizer, num_exec, None
        return super().bind(policy, tokenizer, num_exec)

    def stops(self, i: int, ids: torch.Tensor, logp: torch.Tensor) -> torch.Tensor | None:
        device = next(self.tokenizer.parameters()).device
        now = self.tokenizer.decode_normalized(ids.to(device))[:, : self.num_exec]  # [B, n, D]
        before, self._previous = self._previous, now  # the previous allowed length's, in this decision
        if i == self._lengths[0]:  # nothing to compare with yet
            return None
        moved = (now - before).square().mean(dim=(1, 2)).sqrt()  # [B]
        return (moved < self.threshold).to(ids.device)


class AdaptiveActor(Wrapper):
    """A :class:`~torchrl_oat.policy.TokenPolicy` deciding under a :class:`DepthRule`.

    Args:
        policy: the token policy (fixed-length ids, for a prefix-decodable tokenizer).
        rule: the depth rule.
        tokenizer, num_exec: what :class:`RefinementRule` decodes with.

    Shape:
        - in: ``observation_history [*B, To, O]``, ``task [*B, T]``.
        - out: ``("vla_action", "tokens") [*B, K]`` (``PAD`` after each row's prefix), the per-token
          log-probs (0 after it) and their sum, ``("vla_action", "depth") [*B]``.
    """

    def __init__(self, policy, rule: DepthRule, tokenizer=None, num_exec: int | None = None):
        super().__init__(policy)
        self.rule = rule.bind(policy, tokenizer, num_exec)
        self.out_keys = [*self.out_keys, DEPTH_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        ids, logps = self.module.sample(tensordict, stop=self.rule)
        tensordict.set(keys.ACTION_TOKENS_KEY, ids.reshape(*batch, -1))
        tensordict.set(TOKEN_LOG_PROB_KEY, logps.reshape(*batch, -1))
        tensordict.set(LOG_PROB_KEY, logps.sum(-1).reshape(batch))
        tensordict.set(DEPTH_KEY, (ids != PAD).sum(-1).reshape(batch))
        return tensordict


__all__ = ["DEPTH_KEY", "AdaptiveActor", "ConfidenceRule", "DepthRule", "RefinementRule", "default_lengths"]
