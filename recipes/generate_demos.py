"""Generate scripted-expert demonstrations as a TorchRL replay buffer on disk.

    python recipes/generate_demos.py --suite metaworld --tasks mt4 --episodes 50 --out demos/mt4
    python recipes/generate_demos.py --tasks mt4 --episodes 50 --styles 3 --out demos/mt4-styles3  # multimodal
    python recipes/generate_demos.py --suite robosuite --tasks lift,can,square --episodes 50 --out demos/rs
    python recipes/generate_demos.py --suite dm_control --tasks scripted --episodes 50 --out demos/dmc
    python recipes/generate_demos.py --suite robosuite --tasks lift --out demos/lift --export robomimic  # + .hdf5

Prints the expert success per task and the generation throughput (env steps/s). A killed run resumes
where it stopped when the same command is run again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import tyro

from torchrl_oat.demos import generate_demos
from torchrl_oat.robomimic import export_robomimic


@dataclass
class Args:
    out: str
    """The demo directory to write."""
    suite: str = "metaworld"
    """metaworld, robosuite or dm_control."""
    tasks: str = "mt4"
    """A task set (mt4; robomimic, all; scripted) or a comma-separated list of tasks."""
    episodes: int = 50
    """Successful episodes to keep per task."""
    seed: int = 0
    """Seeds every episode's initial state."""
    max_steps: int | None = None
    """Episode cap: an episode that has not succeeded by then is dropped (default: 200 MetaWorld, 400 robosuite)."""
    success_hold: int = 5
    """An episode succeeds once success held this many consecutive steps."""
    styles: int = 1
    """Strategies per task: N > 1 gives multimodal demos (each episode's expert follows one of N; metaworld)."""
    overwrite: bool = False
    """Replace an existing output directory."""
    export: str = ""
    """Also write the demos in this format beside the directory: robomimic (``OUT.hdf5``)."""


def main(args: Args) -> None:
    if args.export not in ("", "robomimic"):
        raise SystemExit(f"--export must be robomimic, got {args.export!r}")
    demos = generate_demos(args.suite, args.tasks, episodes=args.episodes, out=args.out, seed=args.seed,
                           max_steps=args.max_steps, success_hold=args.success_hold, styles=args.styles,
                           overwrite=args.overwrite)
    meta = demos.meta
    lines = ["| task | expert success | kept | attempts |", "|---|---|---|---|"]
    lines += [f"| {t} | {meta['expert_success'][t]:.3f} | {meta['episodes_kept'][t]} | {meta['attempts'][t]} |"
              for t in meta["tasks"]]
    mean = sum(meta["expert_success"].values()) / len(meta["tasks"])
    lines.append(f"| **mean** | **{mean:.3f}** | {sum(meta['episodes_kept'].values())} | |")
    print("\n".join(lines))
    if args.styles > 1:
        by_style = meta["expert_success_by_style"]
        print("expert success by style: " + "; ".join(
            f"{t} " + ", ".join(f"{s} {v:.2f}" for s, v in by.items()) for t, by in by_style.items()))
    print(f"multimodality (first-chunk distance to the nearest start's episode): {meta['chunk_spread']}")
    print(f"{meta['num_transitions']} transitions in {meta['num_episodes']} episodes -> {args.out}; "
          f"{meta['env_steps']} env steps at {meta['env_steps_per_s']:.0f} steps/s")
    if args.export:
        print(f"robomimic file -> {export_robomimic(demos, args.out.rstrip('/') + '.hdf5')}")


if __name__ == "__main__":
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
