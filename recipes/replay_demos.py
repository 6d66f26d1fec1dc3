"""Tokenized replay: do a tokenizer's reconstructions of the demos still solve the task?

    python recipes/replay_demos.py --demos runs/demos/mt4 --tokenizer runs/tok/oat.pt runs/tok/bin.pt

For each validation demo: reset to its initial state (reset seed), execute its own action chunks open-loop
through OATTokenize → OATDetokenize (all H actions of each chunk), for each prefix length k of
prefix-decodable tokenizers; report the replay success beside that of the raw actions.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import tyro
from tqdm.auto import tqdm

from torchrl_oat import report
from torchrl_oat.demos import load_demos
from torchrl_oat.metrics import prefix_lengths_for
from torchrl_oat.replay import replay_success
from torchrl_oat.tokenizers import load_tokenizer
from torchrl_oat.windows import split_episodes


@dataclass
class Args:
    demos: str
    """Demo directory."""
    tokenizer: list[str] = field(default_factory=list)
    """Tokenizer files to replay through."""
    episodes: int | None = None
    """Replay at most this many validation episodes (default: all)."""
    seed: int = 0
    """The split seed used in training."""
    out: str | None = None
    """Optional JSON output."""


def main(args: Args) -> None:
    demos = load_demos(args.demos)
    _, val = split_episodes(demos.data, seed=args.seed)
    episodes = val[: args.episodes] if args.episodes else val
    rows = {"raw actions": replay_success(demos, episodes)}
    for path in tqdm(args.tokenizer, desc="tokenizers"):
        tok = load_tokenizer(path)
        name = Path(path).stem
        for k in prefix_lengths_for(tok) or [None]:
            rows[name if k is None else f"{name} k={k}"] = replay_success(demos, episodes, tok, k)
    print(f"| replay ({len(episodes)} validation episodes) | success |\n|---|---|")
    for name, success in rows.items():
        print(f"| {name} | {success:.3f} |")
    if args.out:
        report.write_json(args.out, {"episodes": episodes, "success": rows})


if __name__ == "__main__":
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
