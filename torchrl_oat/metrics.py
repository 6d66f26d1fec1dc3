"""Tokenizer metrics: reconstruction by prefix length, VRR, total decodability, token statistics, speed.

All reconstruction figures are on validation chunks; MSE and VRR are in normalised action units unless
named ``raw``. VRR follows FASTER: the share of (non-padding) action steps whose L1 error summed over the
``D`` dims is below ``sigma``.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(2), torch.ones(2)), horizon=4)
    >>> x = torch.rand(10, 4, 2) * 2 - 1
    >>> mse_by_prefix(tok, x)["full"] < 1e-5, vrr(tok, x), decodable_rate(tok, samples=100)
    (True, 1.0, 1.0)
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import torch
from torch.utils.benchmark import Timer

from torchrl_oat.device import autocast, module_device, synchronize
from torchrl_oat.keys import PAD
from torchrl_oat.tokenizers.base import ChunkTokenizer

PREFIXES = (1, 2, 4, 8)


def _batched(fn, x: torch.Tensor, batch: int = 2048) -> torch.Tensor:
    return torch.cat([fn(x[i : i + batch]) for i in range(0, x.shape[0], batch)])


def prefix_lengths_for(tok: ChunkTokenizer, prefixes: Sequence[int] = PREFIXES) -> list[int]:
    """The prefix lengths to report: those of ``prefixes`` the tokenizer decodes, when it decodes more than one
    length (OAT: 1, 2, 4, 8; FASTER: its whole levels, whatever ``prefixes`` says), else none."""
    if len(tok.prefix_lengths) == 1:
        return []
    return [k for k in prefixes if k in tok.prefix_lengths] if tok.prefix_decodable else list(tok.prefix_lengths)


def mse_by_prefix(tok: ChunkTokenizer, x: torch.Tensor, prefixes: Sequence[int] = PREFIXES,
                  steps: int | None = None) -> dict[str, float]:
    """Normalised MSE of ``x [N, H, D]`` reconstructed from the first ``k`` ids, per ``k`` (``"full"`` if the
    tokenizer is not prefix-decodable); ``steps`` scores only the first so many actions of each chunk (the part
    a policy executes)."""
    if steps is not None and not 1 <= steps <= x.shape[1]:
        raise ValueError(f"steps must be in [1, H={x.shape[1]}], got {steps}")
    ids = _batched(tok.encode_normalized, x)

    def mse(recon: torch.Tensor) -> float:
        return ((recon - x)[:, :steps] ** 2).mean().item()

    if not prefix_lengths_for(tok, prefixes):
        return {"full": mse(_batched(tok.decode_normalized, ids))}
    return {str(k): mse(_batched(tok.decode_normalized, ids[:, :k])) for k in prefix_lengths_for(tok, prefixes)}


def format_by_prefix(values: dict[str, float]) -> str:
    """``{"1": 0.1, "8": 0.01}`` → ``"k=1: 0.1000, k=8: 0.0100"`` (what the recipes print of :func:`mse_by_prefix`)."""
    return ", ".join(f"k={k}: {v:.4f}" for k, v in values.items())


def position_entropy(tok: ChunkTokenizer, x: torch.Tensor) -> list[float]:
    """Normalised entropy of the ids at each position ``[K]`` over chunks ``x [N, H, D]`` (fixed-length
    tokenizers): a position whose entropy sits near 0 carries almost nothing (a collapsed register)."""
    ids = _batched(tok.encode_normalized, x)
    return [entropy_norm(torch.bincount(column, minlength=tok.vocab_size)) for column in ids.T]


def entropy_norm(counts: torch.Tensor) -> float:
    """Entropy of the distribution given by ``counts [V]``, divided by ``log V`` (1: uniform over all ids)."""
    p = counts.double() / counts.sum()
    p = p[p > 0]
    return (-(p * p.log()).sum() / math.log(counts.numel())).item()


def raw_mse(tok: ChunkTokenizer, chunk: torch.Tensor) -> float:
    """MSE in raw action units of the full-length reconstruction of raw chunks ``[N, H, D]``."""
    return ((_batched(lambda c: tok.decode(tok.encode(c)), chunk) - chunk) ** 2).mean().item()


def vrr(tok: ChunkTokenizer, x: torch.Tensor, pad: torch.Tensor | None = None, sigma: float = 0.1) -> float:
    """Share of action steps (``pad [N, H]`` excluded) whose summed L1 error is below ``sigma``."""
    recon = _batched(lambda c: tok.decode_normalized(tok.encode_normalized(c)), x)
    ok = (recon - x).abs().sum(-1) < sigma  # [N, H]
    keep = torch.ones_like(ok) if pad is None else ~pad
    return (ok & keep).sum().item() / max(1, keep.sum().item())


def random_sequences(tok: ChunkTokenizer, samples: int, seed: int = 0) -> list[torch.Tensor]:
    """``samples`` random id sequences, their lengths spread over every decodable length."""
    g = torch.Generator().manual_seed(seed)
    lengths = list(range(1, tok.num_tokens + 1) if tok.variable_length else tok.prefix_lengths)
    out = []
    for i in range(samples):
        k = lengths[i % len(lengths)]
        out.append(torch.randint(tok.vocab_size, (k,), generator=g))
    return out


def decodable_rate(tok: ChunkTokenizer, samples: int = 10_000, seed: int = 0) -> float:
    """Share of random id sequences (every length 1..K) that decode to a finite chunk without failure."""
    ok = 0
    by_length: dict[int, list[torch.Tensor]] = {}
    for seq in random_sequences(tok, samples, seed):
        by_length.setdefault(seq.shape[0], []).append(seq)
    for seqs in by_length.values():
        ids = torch.stack(seqs)
        chunk = tok.decode_normalized(ids)
        good = torch.isfinite(chunk).flatten(1).all(-1)
        if tok.variable_length:  # such a tokenizer reports the sequences it could not decode
            good &= ~tok.last_failed
        ok += int(good.sum())
    return ok / samples


def token_stats(tok: ChunkTokenizer, x: torch.Tensor) -> dict[str, float]:
    """Vocabulary usage, the most frequent token's share, normalised entropy and tokens per chunk."""
    ids = _batched(tok.encode_normalized, x)
    real = ids[ids != PAD] if tok.variable_length else ids.flatten()
    counts = torch.bincount(real, minlength=tok.vocab_size).double()
    p = counts / counts.sum()
    lengths = (ids != PAD).sum(-1).double() if tok.variable_length else \
        torch.full((ids.shape[0],), float(tok.num_tokens), dtype=torch.float64)
    return {
        "vocab_usage": (counts > 0).double().mean().item(),
        "max_token_freq": p.max().item(),
        "entropy_norm": entropy_norm(counts),
        "tokens_per_chunk": lengths.mean().item(),
        "tokens_per_chunk_max": lengths.max().item(),
    }


def codec_speed(tok: ChunkTokenizer, x: torch.Tensor, batch: int, seconds: float = 1.0) -> dict[str, float]:
    """Encode and decode throughput (chunks/s) at ``batch`` on normalised chunks ``x``: the median time per call
    of torch's ``Timer.blocked_autorange`` over at least ``seconds``."""
    xb = x[:batch] if x.shape[0] >= batch else x.repeat(math.ceil(batch / x.shape[0]), 1, 1)[:batch]
    ids = tok.encode_normalized(xb)
    out = {}
    for name, stmt in (("encode", "tok.encode_normalized(xb)"), ("decode", "tok.decode_normalized(ids)")):
        timer = Timer(stmt, globals={"tok": tok, "xb": xb, "ids": ids}, num_threads=torch.get_num_threads())
        out[f"{name}_chunks_per_s_b{batch}"] = batch / timer.blocked_autorange(min_run_time=seconds).median
    return out


def train_throughput(tok: ChunkTokenizer, x: torch.Tensor, *, bf16: bool, batch: int = 128, steps: int = 5,
                     clock=time.perf_counter) -> float:
    """Training chunks/s of a learned tokenizer (a copy: ``tok`` is untouched), fp32 or bf16 autocast.
    ``clock``: wall time by default; ``time.process_time`` counts this process's CPU seconds only, which other
    jobs on a shared machine do not inflate."""
    import copy

    model = copy.deepcopy(tok).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    device = module_device(model)
    xb = x[:batch].to(device)

    def step():
        with autocast(device, enabled=bf16):
            loss, _ = model.loss(xb)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    synchronize(device)
    start = clock()
    for _ in range(steps):
        step()
    synchronize(device)
    return steps * xb.shape[0] / (clock() - start)
