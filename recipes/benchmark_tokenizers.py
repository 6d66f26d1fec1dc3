"""Measure saved tokenizers on the validation episodes of a demo set; print a table, write JSON and plots.

    python recipes/benchmark_tokenizers.py --demos runs/demos/mt4 --tokenizers runs/tok/*.pt --out runs/tok/results.json

Per tokenizer: tokens per chunk, normalised MSE by prefix length (1, 2, 4, 8 where prefix-decodable, else the
full sequence), raw MSE, VRR (σ = 0.1 by default), the decodable rate over 10,000 random id sequences,
vocabulary usage, the most frequent token's share, normalised entropy, encode/decode chunks/s at batch 1 and
1024, and (learned tokenizers) training chunks/s in fp32 and bf16 measured in the same run. Plots: MSE versus
prefix length, and one validation chunk reconstructed from 1, 2, 4 and 8 tokens ("prefix lab").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
import tyro

from torchrl_oat import keys, metrics, report
from torchrl_oat.demos import load_demos
from torchrl_oat.tokenizers import load_tokenizer
from torchrl_oat.windows import DemoWindows


@dataclass
class Args:
    demos: str
    """Demo directory whose validation episodes are measured (the same split as training)."""
    tokenizers: list[str] = field(default_factory=list)
    """Tokenizer files to measure."""
    out: str = "results.json"
    """The JSON results file; the plots are written beside it."""
    sigma: float = 0.1
    """VRR threshold on the per-step L1 error (normalised units)."""
    samples: int = 10_000
    """Random id sequences for the decodable rate."""
    seed: int = 0
    """The split seed used in training."""
    speed_seconds: float = 1.0
    """Seconds per encode/decode throughput measurement."""
    train_steps: int = 5
    """Timed training steps per precision for the training throughput."""


def measure(tok, val_x, val_raw, pad, args: Args) -> dict:
    result = {"kind": tok.kind, "num_tokens": tok.num_tokens, "vocab_size": tok.vocab_size,
              "mse_by_prefix": metrics.mse_by_prefix(tok, val_x), "raw_mse": metrics.raw_mse(tok, val_raw),
              "vrr": metrics.vrr(tok, val_x, pad, sigma=args.sigma),
              "decodable_rate": metrics.decodable_rate(tok, args.samples, seed=args.seed)}
    result |= metrics.token_stats(tok, val_x)
    for batch in (1, 1024):
        result |= metrics.codec_speed(tok, val_x, batch, seconds=args.speed_seconds)
    if tok.learned:
        for bf16 in (False, True):
            result[f"train_chunks_per_s_{'bf16' if bf16 else 'fp32'}"] = metrics.train_throughput(
                tok, val_x, bf16=bf16, steps=args.train_steps)
    return result


def table(results: dict) -> str:
    rows = ["| tokenizer | tokens | MSE k=1 | k=2 | k=4 | k=8 / full | raw MSE | VRR | decodable | vocab use "
            "| max freq | entropy | train fp32→bf16 (chunks/s) |", "|" + "---|" * 13]
    for name, r in results.items():
        mse = r["mse_by_prefix"]
        cells = [mse.get(k) for k in ("1", "2", "4")] + [mse.get("8", mse.get("full"))]
        train = (f"{r['train_chunks_per_s_fp32']:.0f} → {r['train_chunks_per_s_bf16']:.0f} "
                 f"({r['train_chunks_per_s_bf16'] / r['train_chunks_per_s_fp32']:.2f}×)"
                 if "train_chunks_per_s_bf16" in r else "–")
        tokens = f"{r['tokens_per_chunk']:.1f}" + (f" (max {r['tokens_per_chunk_max']:.0f})" if r["kind"] == "fast"
                                                  else "")
        rows.append(f"| {name} | {tokens} | " + " | ".join("–" if c is None else f"{c:.4f}" for c in cells)
                    + f" | {r['raw_mse']:.5f} | {r['vrr']:.3f} | {r['decodable_rate']:.4f} | {r['vocab_usage']:.3f}"
                    f" | {r['max_token_freq']:.3f} | {r['entropy_norm']:.3f} | {train} |")
    return "\n".join(rows)


def plot(results: dict, toks: dict, val_x: torch.Tensor, out: Path) -> None:
    fig, ax = report.subplots(figsize=(5, 3.5))
    for name, r in results.items():
        mse = r["mse_by_prefix"]
        if "full" in mse:
            ax.scatter([r["tokens_per_chunk"]], [mse["full"]], label=name, marker="x")
        else:
            ax.plot([int(k) for k in mse], list(mse.values()), marker="o", label=name)
    ax.set(xscale="log", yscale="log", xlabel="tokens decoded (k)", ylabel="validation MSE (normalised)")
    ax.legend(fontsize=7)
    report.save_figure(fig, out.with_name(out.stem + "_mse_by_prefix.png"))
    prefix = [(n, t) for n, t in toks.items() if len(t.prefix_lengths) > 1]
    if not prefix:
        return
    name, tok = prefix[0]
    x = val_x[len(val_x) // 3]
    ids = tok.encode_normalized(x[None])
    fig, axes = report.subplots(1, tok.action_dim, figsize=(3 * tok.action_dim, 2.6), squeeze=False)
    for d, ax in enumerate(axes[0]):
        ax.plot(x[:, d], "k", lw=2, label="ground truth")
        for k in metrics.prefix_lengths_for(tok):
            ax.plot(tok.decode_normalized(ids[:, :k])[0, :, d], lw=1, label=f"{k} tokens")
        ax.set_title(f"dim {d}", fontsize=8)
    axes[0][0].legend(fontsize=6)
    fig.suptitle(f"prefix lab: {name}", fontsize=9)
    report.save_figure(fig, out.with_name(out.stem + "_prefix_lab.png"))


def main(args: Args) -> None:
    if not args.tokenizers:
        raise SystemExit("give at least one tokenizer file with --tokenizers")
    toks = {Path(p).stem: load_tokenizer(p) for p in args.tokenizers}
    horizons = {t.horizon for t in toks.values()}
    if len(horizons) != 1:
        raise SystemExit(f"the tokenizers disagree on the chunk length: {sorted(horizons)}")
    windows = DemoWindows(load_demos(args.demos), horizon=horizons.pop(), seed=args.seed)
    val_raw, pad = windows.val[keys.ACTION_CHUNK_KEY], windows.val[keys.ACTION_IS_PAD_KEY]
    results = {}
    for name, tok in toks.items():
        val_x = tok.normalizer.normalize(val_raw)
        results[name] = measure(tok, val_x, val_raw, pad, args)
    print(table(results))
    out = Path(args.out)
    report.write_json(out, results)
    first = next(iter(toks.values()))
    plot(results, toks, first.normalizer.normalize(val_raw), out)
    print(f"results -> {out}")


if __name__ == "__main__":
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
