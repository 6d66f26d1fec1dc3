"""Bring your own demonstrations: convert a robomimic HDF5 file into a demo directory.

    python recipes/import_demos.py --in lift/low_dim.hdf5 --out demos/lift-robomimic
    python recipes/import_demos.py --in my.hdf5 --out demos/mine --obs-keys robot0_eef_pos,object --task lift
    python recipes/bc_oat.py --suite robosuite --tasks lift --demos-dir demos/lift-robomimic

The demo directory is what ``generate_demos.py`` writes: ``train_tokenizer.py --demos`` and ``bc_oat.py
--demos-dir`` take it. Malformed files (a missing key, ragged lengths, NaN) are refused, naming the demo and key.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated

import tyro

from torchrl_oat.robomimic import import_robomimic


@dataclass
class Args:
    input: Annotated[str, tyro.conf.arg(name="in")]
    """The robomimic HDF5 file (``data/demo_i/{obs/..., actions, rewards, dones}``)."""
    out: str
    """The demo directory to write."""
    format: str = "robomimic"
    """The file's format (robomimic)."""
    obs_keys: str = ""
    """Comma-separated ``obs`` keys concatenated into the observation (default: ``observation`` when the file
    has it, else robomimic's low-dim set robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, object)."""
    suite: str = ""
    """The suite the demos are for (default: read from the file; robosuite files name their env)."""
    task: str = ""
    """The task every demo is for (default: read from the file)."""
    overwrite: bool = False
    """Replace an existing output directory."""


def main(args: Args) -> None:
    if args.format != "robomimic":
        raise SystemExit(f"--format must be robomimic, got {args.format!r}")
    try:
        demos = import_robomimic(args.input, args.out, obs_keys=[k for k in args.obs_keys.split(",") if k] or None,
                                 suite=args.suite or None, task=args.task or None, overwrite=args.overwrite)
    except (ValueError, OSError) as err:  # a malformed file; an existing output; a missing or unreadable file
        raise SystemExit(f"import_demos: {err}") from None
    meta = demos.meta
    print(f"{meta['num_transitions']} transitions in {meta['num_episodes']} episodes of {meta['suite']} "
          f"{', '.join(meta['tasks'])} (observation {demos.data['observation'].shape[-1]}-d from "
          f"{', '.join(meta['source']['obs_keys'])}; action {demos.data['action'].shape[-1]}-d) -> {args.out}")


if __name__ == "__main__":
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
