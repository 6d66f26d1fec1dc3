"""The main job: demos → OAT tokenizer → token policy → evaluation, on MetaWorld MT4 by default.

    python recipes/bc_oat.py                 # the default run
    python recipes/bc_oat.py --quick         # a tiny smoke run (its numbers are not meaningful)

Stages whose output exists are skipped and training resumes from its checkpoint, so a killed run picks up
where it stopped. This version runs the demo and tokenizer stages and measures the tokenizer on the
validation episodes; the policy and evaluation stages land with their issues.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import tyro
from torchrl.record.loggers import CSVLogger

from torchrl_oat import keys, metrics
from torchrl_oat.demos import generate_demos, load_demos
from torchrl_oat.tokenizers import load_tokenizer
from torchrl_oat.tokenizers.factory import KINDS, train_config, train_tokenizer
from torchrl_oat.windows import DemoWindows


@dataclass
class Args:
    suite: str = "metaworld"
    """metaworld or robosuite."""
    tasks: str = "mt4"
    """A task set (mt4, robomimic) or a comma-separated list of tasks."""
    demos_per_task: int = 50
    """Successful expert demonstrations per task (the paper's setting: 50)."""
    tokenizer: str = "oat"
    """One of oat, oatx, quest, bin, fast."""
    tokenizer_steps: int | None = None
    """Tokenizer training steps (default: the kind's CPU-sized default)."""
    bf16: bool = True
    """bf16 autocast for training (faster on this CPU)."""
    seed: int = 0
    """Seeds demos, training and evaluation."""
    out: str | None = None
    """Run directory (default runs/<suite>-<tasks>-<tokenizer>-seed<seed>)."""
    demos_dir: str | None = None
    """Where the demos live (default runs/demos/<suite>-<tasks>-<n>-seed<seed>, shared between runs)."""
    quick: bool = False
    """A tiny smoke run (2 demos per task, 20 tokenizer steps); its numbers are not meaningful."""


def main(args: Args) -> None:
    start = time.perf_counter()
    if args.tokenizer not in KINDS:
        raise SystemExit(f"--tokenizer must be one of {', '.join(KINDS)}, got {args.tokenizer!r}")
    if args.quick:
        args.demos_per_task, args.tokenizer_steps = 2, 20
    tasks_name = args.tasks.replace(",", "+")
    out = Path(args.out or f"runs/{args.suite}-{tasks_name}-{args.tokenizer}-seed{args.seed}"
                           + ("-quick" if args.quick else ""))
    demos_dir = Path(args.demos_dir or f"runs/demos/{args.suite}-{tasks_name}-{args.demos_per_task}-seed{args.seed}")
    out.mkdir(parents=True, exist_ok=True)
    logger = CSVLogger(exp_name="bc_oat", log_dir=str(out / "logs"))
    torch.manual_seed(args.seed)

    # 1. demos
    if (demos_dir / "meta.json").exists():
        demos = load_demos(demos_dir)
    else:
        demos = generate_demos(args.suite, args.tasks, episodes=args.demos_per_task, out=demos_dir, seed=args.seed)
    meta = demos.meta
    print(f"demos: {meta['num_episodes']} episodes, {meta['num_transitions']} transitions in {demos_dir}")

    # 2. tokenizer
    windows = DemoWindows(demos, seed=args.seed)
    tok_path = out / "tokenizer.pt"
    if tok_path.exists():
        tok = load_tokenizer(tok_path)
    else:
        overrides = {"bf16": args.bf16} | ({"steps": args.tokenizer_steps} if args.tokenizer_steps else {})
        tok = train_tokenizer(args.tokenizer, windows, cfg=train_config(args.tokenizer, **overrides),
                              checkpoint=out / "tokenizer.ckpt", resume=True, logger=logger)
        tok.save(tok_path)
    val_x = tok.normalizer.normalize(windows.val[keys.ACTION_CHUNK_KEY])
    mse = metrics.mse_by_prefix(tok, val_x)
    print(f"tokenizer {args.tokenizer}: K={tok.num_tokens}, V={tok.vocab_size}; validation MSE (normalised) by "
          "prefix: " + ", ".join(f"k={k}: {v:.4f}" for k, v in mse.items()))

    # 3-4. policy and evaluation
    logging.warning("the token policy and evaluation stages are coming with the token-policy issue")

    results = {"config": asdict(args), "expert_success": meta["expert_success"], "demos": str(demos_dir),
               "tokenizer": {"kind": tok.kind, "num_tokens": tok.num_tokens, "mse_by_prefix": mse},
               "wall_s": time.perf_counter() - start, "versions": meta["versions"]}
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(out / "results.json")
    print(f"results -> {out / 'results.json'}")


if __name__ == "__main__":
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
