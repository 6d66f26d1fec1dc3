"""Scripted demonstrations as a TorchRL replay buffer on disk, in TorchRL's flat episode format.

A demo directory holds ``buffer/`` (a ``TensorDictReplayBuffer`` written with ``dumps``) and ``meta.json``.
Each row is one transition: ``observation``, ``task``, ``task_id``, ``reset_seed``, ``success``, ``action``,
``episode``, ``step`` and ``next`` (``observation``, ``reward``, ``done``, ``terminated``, ``truncated``,
``success``...). Episodes lie contiguously, in task order.

Writing is atomic and resumable: the run works in ``DIR.partial/`` (one finished shard per task, each written
atomically), and only a complete run is renamed to ``DIR``; a killed run picks up its finished tasks again.
:func:`ensure_demos` is what runs that share a demo directory call: the first generates it under a lock file
(``DIR.lock``), the others wait and load it.

Examples:
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "demos"
    >>> demos = generate_demos("metaworld", ["coffee-pull"], episodes=2, out=out, progress=False)
    >>> demos.meta["episodes_kept"], len(demos) == demos.meta["num_transitions"]
    ({'coffee-pull-v3': 2}, True)
    >>> load_demos(out).data["action"].shape[-1]
    4
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import torch
from filelock import FileLock
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from tqdm.auto import tqdm

from torchrl_oat import keys
from torchrl_oat.checkpoint import write_atomic
from torchrl_oat.envs import DEFAULT_MAX_STEPS, episode_seed, make_env, observation_size, resolve_tasks
from torchrl_oat.experts import check_experts, make_expert
from torchrl_oat.experts.styles import StyledExpert, chunk_spread

FORMAT_VERSION = 1
PACKAGES = ("torch", "torchrl", "tensordict", "gymnasium", "mujoco", "metaworld", "robosuite", "numpy")


@dataclass
class Demos:
    """A loaded demo directory: the flat transitions and their metadata."""

    data: TensorDict
    """All transitions ``[N]`` (see the module docstring for the keys)."""
    meta: dict
    """The contents of ``meta.json``."""

    def __len__(self) -> int:
        return self.data.shape[0]

    @property
    def tasks(self) -> list[str]:
        return list(self.meta["tasks"])

    @property
    def num_episodes(self) -> int:
        return int(self.data[keys.EPISODE].max()) + 1


def package_versions() -> dict[str, str]:
    """Installed versions of the packages that shape the data (``"missing"`` when not installed)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def check_finite(td: TensorDict, what: str) -> None:
    """Raise ``ValueError`` naming ``what`` and the key if any floating entry of ``td`` is NaN/inf."""
    for key, value in td.items(include_nested=True, leaves_only=True):
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise ValueError(f"{what}: entry {key!r} contains NaN/inf")


def episode_style(reset_seed: int, styles: int) -> int:
    """The strategy an episode's expert follows, drawn from its reset seed (so a resumed run draws the same)."""
    return int(torch.randint(styles, (), generator=torch.Generator().manual_seed(reset_seed))) if styles > 1 else 0


def _rollout_task(suite, task, task_index, tasks, *, episodes, seed, max_steps, success_hold, styles, progress):
    """Roll the expert out until ``episodes`` successes (at most ``2 * episodes + 10`` attempts)."""
    env = make_env(suite, task, seed=seed, tasks=tasks, max_steps=max_steps, success_hold=success_hold)
    expert = make_expert(env)
    if styles > 1:
        expert = StyledExpert(expert, styles)
    kept, attempts, steps = [], 0, 0
    tried, won = [0] * styles, [0] * styles
    max_attempts = 2 * episodes + 10
    bar = tqdm(total=episodes, desc=f"demos {task}", disable=not progress, leave=False)
    while len(kept) < episodes and attempts < max_attempts:
        reset_seed = episode_seed(seed, task_index, attempts)
        attempts += 1
        td = env.reset(TensorDict({keys.RESET_SEED: torch.tensor(reset_seed)}))
        style = episode_style(reset_seed, styles)
        expert.reset(style) if styles > 1 else expert.reset()
        traj = env.rollout(max_steps, policy=expert, tensordict=td, auto_reset=False, break_when_any_done=True)
        steps += traj.shape[0]
        tried[style] += 1
        check_finite(traj, f"{task} demo attempt {attempts - 1} (reset seed {reset_seed})")
        if bool(traj["next", "terminated"][-1]):  # success held for success_hold steps
            traj["step"] = torch.arange(traj.shape[0])
            traj[keys.STYLE] = torch.full((traj.shape[0],), style)
            kept.append(traj)
            won[style] += 1
            bar.update(1)
    bar.close()
    env.close()
    if not kept:
        raise ValueError(f"the {task} expert kept no episode in {attempts} attempts: no demos for this task")
    if len(kept) < episodes:
        warnings.warn(f"{task}: only {len(kept)} of {episodes} episodes succeeded in {attempts} attempts",
                      stacklevel=2)
    by_style = {str(s): won[s] / tried[s] for s in range(styles) if tried[s]}
    return torch.cat(kept), {"kept": len(kept), "attempts": attempts, "env_steps": steps, "by_style": by_style}


def generate_demos(
    suite: str,
    tasks: str | Sequence[str],
    *,
    episodes: int,
    out: str | os.PathLike,
    seed: int = 0,
    max_steps: int | None = None,
    success_hold: int = 5,
    styles: int = 1,
    overwrite: bool = False,
    progress: bool = True,
) -> Demos:
    """Roll the scripted experts out and write the successful episodes to ``out``.

    Args:
        suite: ``"metaworld"``, ``"robosuite"`` or ``"dm_control"``.
        tasks: a task set name (``"mt4"``), a comma-separated list or a sequence of task names.
        episodes: successful episodes to keep per task.
        out: the demo directory to create.
        seed: the run's seed; episode ``j`` of task ``i`` starts from ``episode_seed(seed, i, j)``.
        max_steps: the episode cap (an episode that has not succeeded by then is dropped); default
            ``DEFAULT_MAX_STEPS[suite]`` (200 for MetaWorld, as the OAT authors' generator).
        success_hold: an episode counts as a success once success held this many consecutive steps; it
            ends there.
        styles: strategies per task (1: the plain expert; ``N > 1``: multimodal demos, each episode's expert
            follows one of ``N`` strategies drawn from its reset seed, see
            :class:`~torchrl_oat.experts.styles.StyledExpert`; MetaWorld only).
        overwrite: replace an existing ``out``.
        progress: show progress bars.

    Returns:
        The :class:`Demos` just written (as :func:`load_demos` would read them back).
    """
    out = Path(out)
    task_list = resolve_tasks(suite, tasks)
    check_experts(suite, task_list)
    max_steps = DEFAULT_MAX_STEPS[suite] if max_steps is None else max_steps
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if styles < 1:
        raise ValueError(f"styles must be >= 1, got {styles}")
    if styles > 1 and suite != "metaworld":
        raise ValueError(f"styles > 1 (multimodal demos) is built for metaworld's experts, not {suite!r}")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    config = {"suite": suite, "tasks": task_list, "episodes": episodes, "seed": seed, "max_steps": max_steps,
              "success_hold": success_hold, "styles": styles, "format_version": FORMAT_VERSION}
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        try:
            same = json.loads((partial / "config.json").read_text()) == config
        except (OSError, json.JSONDecodeError):
            same = False
        if not same:
            warnings.warn(f"discarding {partial}: it was started with other settings", stacklevel=2)
            shutil.rmtree(partial)
    (partial / "shards").mkdir(parents=True, exist_ok=True)
    (partial / "config.json").write_text(json.dumps(config))

    start = time.perf_counter()
    trajs, stats = [], {}
    for index, task in enumerate(tqdm(task_list, desc="tasks", disable=not progress)):
        shard = partial / "shards" / f"{index:03d}_{task}.pt"
        if shard.exists():  # finished by an earlier, interrupted run
            traj, stats[task] = torch.load(shard, weights_only=False)  # a TensorDict: not a weights-only payload
        else:
            traj, stats[task] = _rollout_task(suite, task, index, task_list, episodes=episodes, seed=seed,
                                              max_steps=max_steps, success_hold=success_hold,
                                              styles=styles, progress=progress)
            stats[task]["seconds"] = time.perf_counter() - start
            write_atomic((traj, stats[task]), shard)
        trajs.append(traj)

    data = torch.cat(trajs)
    starts = data["step"] == 0
    data[keys.EPISODE] = torch.cumsum(starts.long(), 0) - 1
    env_steps = sum(s["env_steps"] for s in stats.values())
    elapsed = time.perf_counter() - start
    meta = {
        **config,
        "episodes_kept": {t: s["kept"] for t, s in stats.items()},
        "expert_success": {t: s["kept"] / s["attempts"] for t, s in stats.items()},
        "attempts": {t: s["attempts"] for t, s in stats.items()},
        "episode_seeds": {t: data[keys.RESET_SEED][starts & (data[keys.TASK_ID] == i)].tolist()
                          for i, t in enumerate(task_list)},
        "expert_success_by_style": {t: s["by_style"] for t, s in stats.items()},
        # multimodality: first-chunk distance to the episode with the nearest initial observation (same task)
        "chunk_spread": chunk_spread(data[keys.ACTION], data[keys.OBS][starts], starts.nonzero().squeeze(1),
                                     data[keys.TASK_ID][starts]) if len(task_list) < int(starts.sum()) else None,
        "env_steps": env_steps,
        "num_transitions": data.shape[0],
        "num_episodes": int(starts.sum()),
        "env_steps_per_s": env_steps / max(elapsed, 1e-9),
        "versions": package_versions(),
    }
    shutil.rmtree(partial / "shards")
    (partial / "config.json").unlink()
    return write_demos(data, meta, out, work_dir=partial)


def ensure_demos(suite: str, tasks: str | Sequence[str], *, episodes: int, out: str | os.PathLike,
                 **options) -> Demos:
    """The demos in ``out``, generated first (:func:`generate_demos` with these arguments) if it holds none.

    Runs that share a demo directory (two tokenizers trained side by side on one seed's demos) may call this
    at once: generation happens under an exclusive lock on ``OUT.lock``, so one run generates and the others
    wait, then load what it wrote. Existing demos are loaded as they are (their settings are in ``meta.json``).
    """
    out = Path(out)
    if not (out / "meta.json").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(out.with_name(out.name + ".lock")):
            if not (out / "meta.json").exists():  # no one generated them while this run waited
                return generate_demos(suite, tasks, episodes=episodes, out=out, **options)
    return load_demos(out)


def check_observation_size(demos: Demos, where: str | os.PathLike) -> None:
    """Raise ``ValueError`` unless the demos' observations have the size that their suite's envs write for their
    task set: an agent trained on them could not act in those envs (demos of an earlier release, whose robosuite
    env observed the joints too, or demos imported with other observation keys)."""
    suite, tasks = demos.meta["suite"], demos.meta["tasks"]
    have, want = demos.data[keys.OBS].shape[-1], observation_size(suite, tasks)
    if have != want:
        raise ValueError(f"{where}: the demos' observations have {have} dims, but the {suite} envs of {tasks} write "
                         f"{want}; an agent trained on them could not act there. Regenerate the demos (remove the "
                         "directory, or pass another --demos-dir)")


def write_demos(data: TensorDict, meta: dict, out: str | os.PathLike, *, work_dir: Path | None = None) -> Demos:
    """Write transitions ``data [N]`` and ``meta`` as the demo directory ``out``, atomically.

    The directory is assembled in ``work_dir`` (default ``OUT.partial``) and renamed to ``out`` once complete,
    replacing an existing ``out``. Returns the :class:`Demos` read back from disk.
    """
    out = Path(out)
    work_dir = out.with_name(out.name + ".partial") if work_dir is None else work_dir
    work_dir.mkdir(parents=True, exist_ok=True)
    check_finite(data, f"demos for {out}")
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]))
    buffer.extend(data)
    if (work_dir / "buffer").exists():
        shutil.rmtree(work_dir / "buffer")
    buffer.dumps(work_dir / "buffer")
    (work_dir / "meta.json").write_text(json.dumps({**meta, "format_version": FORMAT_VERSION}, indent=2))
    if out.exists():
        shutil.rmtree(out)
    os.replace(work_dir, out)  # the directory appears complete, or not at all
    return load_demos(out)


def load_demos(path: str | os.PathLike) -> Demos:
    """Load a demo directory written by :func:`generate_demos`; an incomplete or foreign one raises."""
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        hint = " (an interrupted run: rerun the same command to resume)" if path.name.endswith(".partial") else ""
        raise ValueError(f"{path} is not a demo directory: no meta.json{hint}")
    meta = json.loads(meta_path.read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: demo format {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(meta["num_transitions"]))
    buffer.loads(path / "buffer")
    if len(buffer) != meta["num_transitions"]:
        raise ValueError(f"{path}: buffer holds {len(buffer)} transitions, meta.json says {meta['num_transitions']}")
    data = buffer[:].exclude("index")
    check_finite(data, f"demos in {path}")
    return Demos(data=data, meta=meta)
