"""The token policy's decision loop: ``k`` ids drawn block by block with a KV cache (:meth:`TokenPolicy.sample`).

A decision projects the memory's cross keys and values once, then runs one forward pass per block of ``b`` ids
(``b = 1``: id by id), each new block attending only to the cached keys and values of the ones before it. Each
id is drawn by the inverse CDF of one uniform read from ``uniforms [B, k]`` (drawn before the loop, so the loop
holds only tensors and Python numbers and compiles; ``None``: every id is the argmax), or taken by argmax after
``greedy_after`` ids. A sequence ends early at the tokenizer's ``EOS`` (variable-length ids), where a depth
rule says so (``stop``), or where the policy's stop head stops (reading the state of the next id, or the id just
drawn and its state: then before the next pass); its later ids are ``PAD`` with log-prob 0.

Examples:
    >>> import torch
    >>> from torchrl_oat.policy import TokenPolicy
    >>> policy = TokenPolicy(obs_dim=5, num_tasks=2, vocab_size=100, num_tokens=4, width=16, depth=1).eval()
    >>> obs, task = torch.randn(3, 2, 5), torch.eye(2)[[0, 1, 1]]
    >>> ids, logps = decide_ids(policy, obs, task, None, 4, None)
    >>> cached = decide_ids(policy, obs, task, None, 4, None, use_cache=False)[0]
    >>> ids.shape, torch.equal(ids, cached)
    (torch.Size([3, 4]), True)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from torchrl_oat.keys import PAD

if TYPE_CHECKING:
    from torchrl_oat.policy import TokenPolicy
    from torchrl_oat.stop_head import StopHead

StopRule = Callable[[int, torch.Tensor, torch.Tensor], "torch.Tensor | None"]
"""``stop(i, ids [B, i], logp [B, n, V']) -> ended rows [B] | None``; ``logp`` of the next block, or of the block
just drawn where ``stop.reads == "drawn"`` (see :meth:`TokenPolicy.sample`)."""


def _stop_at(head: StopHead, s: torch.Tensor, i: int, ended: torch.Tensor, logps: torch.Tensor,
             greedy: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The stop head's decision at length ``i`` from its logits ``s [B]``: the rows that stop write their stop's
    log-prob at ``logps[:, i]`` (the first ``PAD`` carries it) → (the rows ended now ``[B]``, ``log(1 − σ(s))`` to
    add to the next id's)."""
    halt, stop_logp, go = head.decide(s, greedy)
    halt = halt & ~ended
    logps[:, i] = torch.where(halt, stop_logp, 0.0)
    return ended | halt, go


def decide_ids(policy: TokenPolicy, obs: torch.Tensor, task: torch.Tensor, uniforms: torch.Tensor | None, k: int,
               greedy_after: int | None, use_cache: bool = True,
               stop: StopRule | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """:meth:`TokenPolicy.sample` on tensors: ``obs [B, To, O]``, ``task [B, T]``; ``uniforms [B, k]`` (``None``:
    every id is the argmax). Only tensors and Python numbers, so that it compiles."""
    mk, mv = policy.memory_of(obs, task)
    B, d, h, b = mk.shape[1], policy.pos.shape[-1], policy.blocks[0].heads, policy.block_size
    greedy = uniforms is None
    device = mk.device
    ids = torch.full((B, k), PAD, dtype=torch.long, device=device)
    logps = torch.zeros(B, k, device=device)
    ended = torch.zeros(B, dtype=torch.bool, device=device)  # rows past their EOS, or stopped
    ragged = policy.eos is not None or stop is not None or policy.stop_head is not None
    after_draw = stop is not None and getattr(stop, "reads", "next") == "drawn"
    x = policy.embed.weight[policy.bos].expand(B, min(b, k), d) + policy.pos[: min(b, k)]  # [B, n, d]: the 1st block
    cache = x.new_empty(len(policy.blocks), 2, B, h, k, d // h) if use_cache else None
    weights = [block.step_weights() for block in policy.blocks] if use_cache else None
    heads = policy.heads()  # gathered once per decision, as the blocks' weights
    head = policy.stop_head
    head_next, head_drawn = head is not None and head.reads == "next", head is not None and head.reads == "drawn"
    go = None  # log(1 - σ(s)) of the rows that may have stopped before the next id: added to it
    for i in range(0, k, b):  # one forward pass per block of n = min(b, k - i) ids at i..i+n-1
        n = min(b, k - i)
        if use_cache:
            for j, block in enumerate(policy.blocks):
                x = block.step(x, cache[j], i, (mk[j], mv[j]), weights[j])
        else:
            x = policy.embed(policy.decoder_inputs(ids[:, : i + n].clamp_min(0))) + policy.pos[: i + n]  # [B, i + n, d]
            for j, block in enumerate(policy.blocks):
                x = block(x, mask=policy.causal[: i + n, : i + n], context_kv=(mk[j], mv[j]))
        logits = policy.sampling.scale(policy.output_logits(x[:, -n:], heads, i))  # [B, n, V_out]
        support, index = policy.sampling.support(logits)  # [B, n, V']
        if stop is not None and i > 0 and not after_draw:
            rows = stop(i, ids[:, :i], support)
            if rows is not None:
                ended = ended | rows
                if ended.all():
                    break
        if head_next and i in policy.stop_lengths:  # position i's state decides
            ended, go = _stop_at(head, head.logit(policy.norm(x[:, -n])), i, ended, logps, greedy)
            if ended.all():
                break
        tail = greedy or (greedy_after is not None and i >= greedy_after)  # the whole block is argmax
        tok, logp = policy.sampling.pick(support, index, tail, None if tail else uniforms[:, i : i + n])  # [B, n]
        if not tail and greedy_after is not None and i + n > greedy_after:  # a block across the boundary
            late = torch.arange(i, i + n, device=device) >= greedy_after  # [n]
            best, best_logp = policy.sampling.pick(support, index, True)
            tok, logp = torch.where(late, best, tok), torch.where(late, best_logp, logp)
        if go is not None:
            logp[:, 0] += go
            go = None
        if not ragged:  # fixed length: no sequence ends early
            ids[:, i : i + n], logps[:, i : i + n] = tok, logp
        else:
            ids[:, i : i + n] = torch.where(ended[:, None], PAD, tok)
            logps[:, i : i + n] = torch.where(ended[:, None], logps[:, i : i + n], logp)
            if policy.eos is not None:  # b = 1
                ended = ended | (tok[:, 0] == policy.eos)
                if ended.all():
                    break
            if after_draw and i + n < k:  # decide on what was drawn, before the next block's pass
                rows = stop(i + n, ids[:, : i + n], support)
                if rows is not None:
                    ended = ended | rows
                    if ended.all():
                        break
            if head_drawn and i + n in policy.stop_lengths and i + n < k:  # the last id drawn and its state decide
                row = policy.embed.weight[policy.rows(tok[:, -1:], i + n - 1)[:, 0]]  # [B, d]
                ended, go = _stop_at(head, head.logit(policy.norm(x[:, -1]), row), i + n, ended, logps, greedy)
                if ended.all():
                    break
        if use_cache and i + n < k:  # the next block's inputs: this block's ids
            m = min(b, k - i - n)
            x = policy.embed(policy.rows(tok[:, :m], i)) + policy.pos[i + n : i + n + m]  # [B, m, d]
    if policy.eos is not None:
        ids = ids.masked_fill(ids == policy.eos, PAD)  # the tokenizer's own end marker
    return ids, logps
