"""fp32 against bf16 autocast on this machine: what the training default (``bf16=None``) picks, and why.

    python recipes/benchmark_precision.py                 # the default-size learned tokenizers
    python recipes/benchmark_precision.py --quick         # a smoke run (tiny models, few steps)

Prints whether the CPU computes bf16 natively (AMX or AVX512-BF16: then training autocasts to bf16 by
default), the time of one 512 × 512 matmul in each precision, and the training throughput (chunks/s of
``metrics.train_throughput``, batch 64) of fresh default-size tokenizers in each, interleaved over ``--rounds``
rounds so that load drifts hit both alike; writes the medians as JSON with the machine.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import torch
import tyro

from torchrl_oat import metrics, report
from torchrl_oat.device import native_bf16
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizer_training import quick_fields
from torchrl_oat.tokenizers.factory import build_tokenizer


@dataclass
class Args:
    kinds: tuple[str, ...] = ("oat", "oatx", "quest")
    """Learned tokenizer kinds to time (default sizes, MetaWorld's chunk: 32 steps × 4 dims)."""
    rounds: int = 2
    """Interleaved rounds (fp32 then bf16 for each kind, per round)."""
    steps: int = 15
    """Timed training steps per measurement (after one warm-up step)."""
    out: str = "runs/precision.json"
    """Where the JSON goes."""
    quick: bool = False
    """Tiny models and 2 steps: a smoke run whose figures mean nothing."""


def matmul_ms(dtype: torch.dtype, size: int = 512, repeats: int = 5) -> float:
    a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return (time.perf_counter() - start) / repeats * 1e3


def main(args: Args) -> dict:
    if args.quick:
        args.steps, args.rounds = 2, 1
    torch.manual_seed(0)
    x = torch.rand(64, 32, 4) * 2 - 1
    norm = ActionNormalizer.fit(x.reshape(-1, 4))
    toks = {kind: build_tokenizer(kind, norm, 32, **(quick_fields(kind) if args.quick else {}))
            for kind in args.kinds}
    rates = {kind: {"fp32": [], "bf16": []} for kind in toks}
    for _ in range(args.rounds):
        for kind, tok in toks.items():
            for name in ("fp32", "bf16"):
                rates[kind][name].append(metrics.train_throughput(tok, x, bf16=name == "bf16", batch=64,
                                                                  steps=args.steps))
    machine = report.machine()
    result = {"native_bf16": native_bf16(torch.device("cpu")),
              "cpu_capability": torch.backends.cpu.get_cpu_capability(),
              "matmul_ms": {"fp32": matmul_ms(torch.float32), "bf16": matmul_ms(torch.bfloat16)},
              "train_chunks_per_s": {kind: {name: statistics.median(v) for name, v in r.items()}
                                     for kind, r in rates.items()},
              "machine": machine, "rounds": args.rounds, "steps": args.steps, "quick": args.quick}
    print(f"{report.cpu_name(machine)} ({result['cpu_capability']}): native bf16 {result['native_bf16']} -> training "
          f"default {'bf16' if result['native_bf16'] else 'fp32'}")
    print(f"512x512 matmul: fp32 {result['matmul_ms']['fp32']:.2f} ms, bf16 {result['matmul_ms']['bf16']:.2f} ms")
    for kind, r in result["train_chunks_per_s"].items():
        print(f"{kind}: training chunks/s fp32 {r['fp32']:.0f}, bf16 {r['bf16']:.0f} ({r['bf16'] / r['fp32']:.2f}x)")
    report.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
