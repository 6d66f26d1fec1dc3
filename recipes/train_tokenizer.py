"""Train one action tokenizer on demo windows and save it as a single file.

    python recipes/train_tokenizer.py --tokenizer oat --demos runs/demos/mt4 --out runs/tok/oat.pt
    python recipes/train_tokenizer.py --tokenizer fast --demos runs/demos/mt4 --out runs/tok/fast.pt

Learned tokenizers (oat, oatx, quest, faster) train with the package's fit loop: bf16 autocast where the
hardware computes bf16, EMA weights, a CSV log next to the output, and an atomic checkpoint that ``--resume``
continues from. At the end it prints the validation MSE by prefix length and writes it, with the training
time and the machine, to a JSON file beside the tokenizer (``oat.pt`` -> ``oat.json``). Started by
``torchrun --nproc-per-node N recipes/train_tokenizer.py ...`` the same command trains data-parallel (the
batch is split over the ranks; rank 0 writes the checkpoint, the log and the tokenizer).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from torchrl.record.loggers import CSVLogger

from torchrl_oat import distributed, keys, metrics, report
from torchrl_oat.config import parse_fields
from torchrl_oat.demos import load_demos
from torchrl_oat.device import module_device
from torchrl_oat.tokenizer_training import default_batch, train_config, train_tokenizer
from torchrl_oat.tokenizers.factory import KINDS
from torchrl_oat.training import checkpoint_seconds
from torchrl_oat.windows import HORIZON, DemoWindows


@dataclass
class Args:
    demos: str
    """Demo directory (from recipes/generate_demos.py)."""
    out: str
    """The tokenizer file to write."""
    tokenizer: str = "oat"
    """One of oat, oatx, quest, faster, bin, fast."""
    fields: str = ""
    """Tokenizer config overrides, ``field=value,...`` (e.g. ``patch_steps=8,levels=3``)."""
    steps: int | None = None
    """Training steps (default: the kind's CPU-sized default)."""
    batch_size: int | None = None
    """Chunks per training step (default: the kind's; 64, FASTER 256)."""
    train_fields: str = ""
    """Training overrides, ``field=value,...`` of :class:`~torchrl_oat.training.TrainConfig` (e.g.
    ``lr=1e-3,warmup=100``); the kind's defaults otherwise."""
    horizon: int = HORIZON
    """Chunk length H."""
    num_exec: int = 16
    """Actions a policy executes per chunk: the validation MSE is also reported over these first ones."""
    seed: int = 0
    """Seeds the split, the initialisation and the batches."""
    balance_tasks: bool | None = None
    """Batches weigh every task the same (default: when the tasks' window counts differ by over 2x)."""
    bf16: bool | None = None
    """bf16 autocast (default: where the CPU or GPU computes bf16 natively, fp32 elsewhere)."""
    device: str = "cpu"
    """Where the tokenizer trains: cpu or cuda[:N] (under torchrun, cuda is each rank's local GPU)."""
    resume: bool = False
    """Continue a killed run from its checkpoint."""
    quick: bool = False
    """A few steps of a tiny model (smoke tests); the result is not meaningful."""


def main(args: Args) -> None:
    if args.tokenizer not in KINDS:
        raise SystemExit(f"--tokenizer must be one of {', '.join(KINDS)}, got {args.tokenizer!r}")
    if args.batch_size is not None and args.batch_size < 1:
        raise SystemExit(f"--batch-size must be >= 1, got {args.batch_size}")
    if not 1 <= args.num_exec <= args.horizon:
        raise SystemExit(f"--num-exec must lie in [1, --horizon {args.horizon}], got {args.num_exec}")
    try:
        device = distributed.init(args.device)
    except ValueError as err:
        raise SystemExit(f"--device: {err}") from None
    try:
        overrides = {"bf16": args.bf16} | parse_fields(args.train_fields) | (
            {"steps": args.steps} if args.steps else {}) | ({"steps": 20, "warmup": 5} if args.quick else {})
        cfg = train_config(args.tokenizer, **overrides)
    except (TypeError, ValueError) as err:
        raise SystemExit(f"--train-fields: {err}") from None
    torch.manual_seed(args.seed)
    out = Path(args.out)
    windows = DemoWindows(load_demos(args.demos), horizon=args.horizon, seed=args.seed,
                          balance_tasks=args.balance_tasks)
    model = {"width": 32, "encoder_depth": 1, "decoder_depth": 1} if args.quick and args.tokenizer in (
        "oat", "oatx", "quest", "faster") else {}
    try:
        model |= parse_fields(args.fields)
    except ValueError as err:
        raise SystemExit(f"--fields: {err}") from None
    logger = CSVLogger(exp_name=out.stem, log_dir=str(out.parent / "logs")) if distributed.is_main() else None
    checkpoint = out.with_name(out.name + ".ckpt")
    tick = time.perf_counter() - (checkpoint_seconds(checkpoint) if args.resume else 0.0)
    batch_size = args.batch_size or default_batch(args.tokenizer)
    tok = train_tokenizer(args.tokenizer, windows, cfg=cfg, batch_size=batch_size,
                          checkpoint=checkpoint, resume=args.resume, logger=logger, device=device, **model)
    seconds = time.perf_counter() - tick
    if distributed.is_main():
        tok.save(out)
        print(f"{args.tokenizer}: K={tok.num_tokens} V={tok.vocab_size} -> {out}"
              + (f" ({distributed.world_size()} ranks)" if distributed.active() else ""))
        val = tok.normalizer.normalize(windows.val[keys.ACTION_CHUNK_KEY].to(module_device(tok)))
        mse = metrics.mse_by_prefix(tok, val)
        executed = metrics.mse_by_prefix(tok, val, steps=args.num_exec)
        print("validation MSE by prefix: " + metrics.format_by_prefix(mse))
        print(f"  on the first {args.num_exec} actions: " + metrics.format_by_prefix(executed))
        report.write_json(out.with_suffix(".json"), {
            "kind": tok.kind, "num_tokens": tok.num_tokens, "vocab_size": tok.vocab_size, "seed": args.seed,
            "demos": args.demos, "fields": model, "overrides": overrides,
            "batch_size": batch_size if tok.learned else None, "train_seconds": seconds,
            "val_windows": int(val.shape[0]), "val_mse_by_prefix": mse,
            "num_exec": args.num_exec, "val_executed_mse_by_prefix": executed, "machine": report.machine()})
    distributed.shutdown()


if __name__ == "__main__":
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
