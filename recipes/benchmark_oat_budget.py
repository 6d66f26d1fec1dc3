"""OAT's validation MSE against training time: the default budget and a longer one.

    python recipes/benchmark_oat_budget.py --demos runs/demos/mt4 --budget 4 --out runs/tok/budget.json

Trains OAT with the default CPU config for ``budget`` × its default steps (the cosine schedule spans the whole
run) and evaluates the EMA weights on the validation episodes every ``eval_every`` steps: normalised MSE at
k = 1, 2, 4, 8. Writes the curve as JSON and a PNG of MSE versus training minutes.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from torchrl_oat import keys, metrics, report
from torchrl_oat.demos import load_demos
from torchrl_oat.tokenizer_training import TRAIN_DEFAULTS, train_config, train_tokenizer
from torchrl_oat.windows import DemoWindows


@dataclass
class Args:
    demos: str
    """Demo directory."""
    out: str = "budget.json"
    """The JSON curve; the PNG is written beside it."""
    tokenizer: str = "oat"
    """oat or oatx (or quest)."""
    budget: float = 4.0
    """Multiple of the default number of training steps."""
    eval_every: int = 300
    """Evaluation period in steps."""
    seed: int = 0
    """Seeds the split, the initialisation and the batches."""


def main(args: Args) -> None:
    torch.manual_seed(args.seed)
    windows = DemoWindows(load_demos(args.demos), seed=args.seed)
    steps = int(TRAIN_DEFAULTS[args.tokenizer]["steps"] * args.budget)
    val_raw = windows.val[keys.ACTION_CHUNK_KEY]
    curve = []

    def evaluate(model, step, seconds):
        mse = metrics.mse_by_prefix(model, model.normalizer.normalize(val_raw))
        curve.append({"step": step, "train_seconds": seconds, "mse_by_prefix": mse})
        logging.info("step %d (%.0f s): %s", step, seconds, mse)
        return {f"mse_k{k}": v for k, v in mse.items()}

    train_tokenizer(args.tokenizer, windows, cfg=train_config(args.tokenizer, steps=steps),
                    evaluate=evaluate, eval_every=args.eval_every)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    report.write_json(out, {"tokenizer": args.tokenizer, "steps": steps, "curve": curve})
    fig, ax = report.subplots(figsize=(5, 3.5))
    for k in curve[-1]["mse_by_prefix"]:
        ax.plot([c["train_seconds"] / 60 for c in curve], [c["mse_by_prefix"][k] for c in curve], marker="o",
                label=f"k = {k}")
    ax.axvline(TRAIN_DEFAULTS[args.tokenizer]["steps"] * curve[-1]["train_seconds"] / steps / 60, color="grey",
               ls="--", lw=1, label="default budget")
    ax.set(yscale="log", xlabel="training minutes (this CPU)", ylabel="validation MSE (normalised)",
           title=f"{args.tokenizer}: {steps} steps")
    ax.legend(fontsize=7)
    report.save_figure(fig, out.with_suffix(".png"))
    print(json.dumps(curve[-1]))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s", force=True)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
