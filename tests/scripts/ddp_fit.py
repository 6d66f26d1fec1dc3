"""A tiny OAT× fit, run by ``torchrun`` from tests/test_distributed.py (or as one plain process).

    torchrun --nproc-per-node 2 tests/scripts/ddp_fit.py OUT [--steps N] [--die-at STEP] [--resume]

The global batch of step n is a fixed draw of 16 rows of a fixed data set; rank r trains on its half, so a
2-rank run and a 1-process run see the same global batches. Each rank writes ``OUT/rank{r}.pt`` (its weights,
the step it ended at, a digest of its RNG state) and every checkpoint write is recorded in
``OUT/writes-rank{r}``. ``--die-at`` SIGKILLs rank 1 when it asks for the batch of that step.
"""

import argparse
import os
import signal
from pathlib import Path

import torch

import torchrl_oat.training as training
from torchrl_oat import distributed
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers import OATxTokenizer
from torchrl_oat.training import TrainConfig, fit


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--die-at", type=int, default=-1)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--bf16", action="store_true")
    parser.add_argument("--width", type=int, default=32)
    parser.add_argument("--batch", type=int, default=16)
    args = parser.parse_args()
    out = Path(args.out)
    distributed.init("cpu")
    rank, world = distributed.rank(), distributed.world_size()
    torch.set_num_threads(1)

    write_atomic = training.write_atomic

    def recorded_write(payload, path):
        with open(out / f"writes-rank{rank}", "a") as f:
            f.write(f"{payload['step']}\n")
        write_atomic(payload, path)

    training.write_atomic = recorded_write
    data = torch.rand(64, 8, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    ckpt = out / "fit.ckpt"
    step = {"n": torch.load(ckpt, weights_only=True)["step"] if args.resume and ckpt.exists() else 0}

    def batches():
        n = step["n"]
        if n == args.die_at and rank == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        rows = torch.randperm(64, generator=torch.Generator().manual_seed(n))[: args.batch]
        step["n"] += 1
        share = distributed.local_batch(args.batch)
        return data[rows[rank * share:(rank + 1) * share]]

    torch.manual_seed(0)
    tok = OATxTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8, width=args.width, encoder_depth=1,
                        decoder_depth=1)
    cfg = TrainConfig(steps=args.steps, lr=3e-3, warmup=2, bf16=args.bf16, progress=False, checkpoint_every=2)
    fit(tok, batches, cfg, checkpoint=ckpt, resume=args.resume)
    torch.save({"params": {k: v.detach().clone() for k, v in tok.state_dict().items()}, "step": step["n"],
                "mse": float(((tok.decode_normalized(tok.encode_normalized(data)) - data) ** 2).mean()),
                "rng": int(torch.get_rng_state().sum()), "world": world}, out / f"rank{rank}.pt")
    distributed.shutdown()


if __name__ == "__main__":
    main()
