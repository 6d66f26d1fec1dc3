"""The main job: demos → OAT tokenizer → token policy → evaluation, on MetaWorld MT4 by default.

    python recipes/bc_oat.py                 # the default run
    python recipes/bc_oat.py --quick         # a tiny smoke run

Stages whose output exists are skipped, so a killed run picks up where it stopped.
This version runs the demo stage; the tokenizer, policy and evaluation stages land with their issues.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import tyro

from torchrl_oat.demos import generate_demos, load_demos


@dataclass
class Args:
    suite: str = "metaworld"
    """metaworld or robosuite."""
    tasks: str = "mt4"
    """A task set (mt4, robomimic) or a comma-separated list of tasks."""
    demos_per_task: int = 50
    """Successful expert demonstrations per task (the paper's setting: 50)."""
    seed: int = 0
    """Seeds demos, training and evaluation."""
    out: str | None = None
    """Run directory (default runs/<suite>-<tasks>-seed<seed>)."""
    demos_dir: str | None = None
    """Where the demos live (default runs/demos/<suite>-<tasks>-<n>-seed<seed>, shared between runs)."""
    quick: bool = False
    """A tiny smoke run (2 demos per task); its numbers are not meaningful."""


def main(args: Args) -> None:
    start = time.perf_counter()
    if args.quick:
        args.demos_per_task = 2
    name = f"{args.suite}-{args.tasks.replace(',', '+')}-seed{args.seed}" + ("-quick" if args.quick else "")
    out = Path(args.out or f"runs/{name}")
    demos_dir = Path(args.demos_dir or f"runs/demos/{args.suite}-{args.tasks.replace(',', '+')}"
                                        f"-{args.demos_per_task}-seed{args.seed}")
    out.mkdir(parents=True, exist_ok=True)

    if (demos_dir / "meta.json").exists():
        demos = load_demos(demos_dir)
    else:
        demos = generate_demos(args.suite, args.tasks, episodes=args.demos_per_task, out=demos_dir, seed=args.seed)
    meta = demos.meta
    print(f"demos: {meta['num_episodes']} episodes, {meta['num_transitions']} transitions in {demos_dir}")
    print("| task | expert success |\n|---|---|")
    for task in meta["tasks"]:
        print(f"| {task} | {meta['expert_success'][task]:.3f} |")
    logging.warning("the tokenizer, policy and evaluation stages are coming (issues 3-5)")

    results = {"config": asdict(args), "expert_success": meta["expert_success"], "demos": str(demos_dir),
               "wall_s": time.perf_counter() - start, "versions": meta["versions"]}
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(out / "results.json")
    print(f"results -> {out / 'results.json'}")


if __name__ == "__main__":
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
