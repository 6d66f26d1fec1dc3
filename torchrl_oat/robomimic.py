"""Demonstrations to and from robomimic's HDF5 format, the robosuite community's file for demos.

A robomimic file holds one group per episode, ``data/demo_i``, with ``obs/<key> [T, ...]``, optionally
``next_obs/<key>``, ``actions [T, D]``, ``rewards [T]`` and ``dones [T]``; ``data.attrs["env_args"]`` (JSON)
names the environment (``type`` 1 = robosuite). :func:`import_robomimic` turns such a file into a demo
directory (the package's replay buffer on disk, as :func:`~torchrl_oat.demos.generate_demos` writes), so
``train_tokenizer.py`` and ``bc_oat.py --demos-dir`` work on it; :func:`export_robomimic` writes ours.

What an import fills in: ``observation`` is the chosen ``obs`` keys flattened and concatenated in order;
``next.observation`` comes from ``next_obs`` (or the next step's ``obs``, the last step repeating itself);
``next.success`` is a ``success`` dataset when the file has one, else ``dones``; ``reset_seed`` is -1 (unknown)
unless the demo's attrs carry one. An exported file carries what robomimic has no place for (success flags,
reset seeds, styles, the demo metadata) as extra datasets and attrs, so export → import gives back the same
buffer.

Examples:
    >>> import tempfile, pathlib
    >>> from torchrl_oat.demos import generate_demos
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> demos = generate_demos("dm_control", ["point_mass-easy"], episodes=2, out=root / "d", progress=False)
    >>> export_robomimic(demos, root / "demos.hdf5").name
    'demos.hdf5'
    >>> back = import_robomimic(root / "demos.hdf5", root / "imported")
    >>> bool((back.data == demos.data).all()), back.meta["source"]["obs_keys"]
    (True, ['observation'])
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_oat import keys
from torchrl_oat.demos import Demos, package_versions, write_demos
from torchrl_oat.envs.robosuite import OBS_KEYS

LOW_DIM_KEYS = tuple("object" if key == "object-state" else key for key in OBS_KEYS)
"""robomimic's low-dimensional observation set, the default for files that do not hold ``observation``: the
robosuite env's own observation under robomimic's names (its ``object`` is robosuite's ``object-state``)."""
META_ATTR = "torchrl_oat_meta"
ROBOSUITE_TYPE = 1  # robomimic's EnvType for robosuite


def _demo_names(group) -> list[str]:
    names = [n for n in group if n.startswith("demo_") and n[5:].isdigit()]
    return sorted(names, key=lambda n: int(n[5:]))


def export_robomimic(demos: Demos, path: str | os.PathLike) -> Path:
    """Write ``demos`` as a robomimic HDF5 file at ``path`` (atomically: a temporary file is renamed).

    Observations go to ``obs/observation`` and ``next_obs/observation``; for a single robosuite task,
    ``env_args`` names its robosuite environment.
    """
    import h5py

    from torchrl_oat.envs import robosuite as _rs

    path = Path(path)
    data, meta = demos.data, demos.meta
    tasks = meta["tasks"]
    env_name = _rs.TASKS[tasks[0]] if meta["suite"] == "robosuite" and len(tasks) == 1 else "+".join(tasks)
    env_args = {"env_name": env_name, "type": ROBOSUITE_TYPE if meta["suite"] == "robosuite" else None,
                "env_kwargs": {}}
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        root = f.create_group("data")
        root.attrs["total"] = len(data)
        root.attrs["env_args"] = json.dumps(env_args)
        root.attrs[META_ATTR] = json.dumps(meta)
        for i in range(demos.num_episodes):
            ep = data[data[keys.EPISODE] == i]
            g = root.create_group(f"demo_{i}")
            g.attrs["num_samples"] = ep.shape[0]
            g.attrs["task"] = tasks[int(ep[keys.TASK_ID][0])]
            g.attrs["reset_seed"] = int(ep[keys.RESET_SEED][0])
            g.attrs["style"] = int(ep[keys.STYLE][0]) if keys.STYLE in ep.keys() else 0
            g.create_dataset("obs/observation", data=ep[keys.OBS].numpy())
            g.create_dataset("next_obs/observation", data=ep["next", keys.OBS].numpy())
            g.create_dataset("actions", data=ep[keys.ACTION].numpy())
            g.create_dataset("rewards", data=ep["next", "reward"].squeeze(-1).numpy())
            g.create_dataset("dones", data=ep["next", "done"].squeeze(-1).numpy().astype(np.int64))
            for name in ("success", "terminated", "truncated"):
                g.create_dataset(name, data=ep["next", name].squeeze(-1).numpy())
    os.replace(tmp, path)
    return path


def _read(group, name: str, where: str, length: int | None = None) -> np.ndarray:
    if name not in group:
        raise ValueError(f"{where}: missing key {name!r}")
    value = np.asarray(group[name][()])
    if length is not None and value.shape[0] != length:
        raise ValueError(f"{where}: {name!r} has {value.shape[0]} steps, 'actions' has {length} (ragged lengths)")
    if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
        raise ValueError(f"{where}: {name!r} contains NaN/inf")
    return value


def _observation(demo, group: str, obs_keys: Sequence[str], where: str, length: int) -> np.ndarray:
    parts = [_read(demo[group], k, f"{where}/{group}", length).reshape(length, -1) for k in obs_keys]
    return np.concatenate(parts, axis=1).astype(np.float32)


def _episode(demo, index: int, task_id: int, num_tasks: int, obs_keys: Sequence[str], where: str) -> TensorDict:
    actions = _read(demo, "actions", where)
    if actions.ndim != 2 or actions.shape[0] == 0:
        raise ValueError(f"{where}: 'actions' must be a non-empty [T, D], got shape {actions.shape}")
    n = actions.shape[0]
    if "obs" not in demo:
        raise ValueError(f"{where}: missing key 'obs'")
    obs = _observation(demo, "obs", obs_keys, where, n)
    next_obs = (_observation(demo, "next_obs", obs_keys, where, n) if "next_obs" in demo
                else np.concatenate([obs[1:], obs[-1:]]))
    rewards = _read(demo, "rewards", where, n).astype(np.float32)
    dones = _read(demo, "dones", where, n).astype(bool)
    flag = lambda name, default: torch.as_tensor(  # noqa: E731
        _read(demo, name, where, n).astype(bool) if name in demo else default).reshape(n, 1)
    success = flag("success", dones)
    task = torch.zeros(n, num_tasks)
    task[:, task_id] = 1.0
    reset_seed = torch.full((n,), int(demo.attrs.get("reset_seed", -1)))
    shared = {keys.TASK: task, keys.TASK_ID: torch.full((n,), task_id), keys.RESET_SEED: reset_seed}
    no = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict({
        **shared, keys.OBS: torch.as_tensor(obs), keys.ACTION: torch.as_tensor(actions, dtype=torch.float32),
        keys.SUCCESS: torch.cat([no[:1], success[:-1]]), "done": no, "terminated": no, "truncated": no,
        "step": torch.arange(n), keys.STYLE: torch.full((n,), int(demo.attrs.get("style", 0))),
        keys.EPISODE: torch.full((n,), index),
        "next": {**shared, keys.OBS: torch.as_tensor(next_obs), keys.SUCCESS: success,
                 "reward": torch.as_tensor(rewards).reshape(n, 1), "done": torch.as_tensor(dones).reshape(n, 1),
                 "terminated": flag("terminated", dones), "truncated": flag("truncated", np.zeros(n, bool))},
    }, batch_size=[n])


def import_robomimic(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    obs_keys: Sequence[str] | None = None,
    suite: str | None = None,
    task: str | None = None,
    overwrite: bool = False,
) -> Demos:
    """Convert the robomimic HDF5 file ``path`` into the demo directory ``out``.

    Args:
        path: the HDF5 file.
        out: the demo directory to write (atomically).
        obs_keys: the ``obs`` keys that make the observation, in order (default ``["observation"]`` when the
            file has it, else :data:`LOW_DIM_KEYS`).
        suite, task: the simulator suite and task the demos are for (default: read from the file; robosuite
            files name their env in ``env_args``). A task given here applies to every demo.
        overwrite: replace an existing ``out``.

    Raises:
        ValueError: a malformed file (no ``data`` group or no demos, a missing key, ragged lengths, NaN/inf,
            unequal action or observation sizes), naming the demo and the key.
    """
    import h5py

    from torchrl_oat.envs import canonical_task

    path, out = Path(path), Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: missing key 'data' (not a robomimic file)")
        root = f["data"]
        names = _demo_names(root)
        if not names:
            raise ValueError(f"{path}: 'data' holds no demo_<i> groups")
        saved = json.loads(root.attrs[META_ATTR]) if META_ATTR in root.attrs else {}
        env_args = json.loads(root.attrs["env_args"]) if "env_args" in root.attrs else {}
        suite = suite or saved.get("suite") or ("robosuite" if env_args.get("type") == ROBOSUITE_TYPE else None)
        if suite is None:
            raise ValueError(f"{path}: the file does not say its suite (env_args type {env_args.get('type')!r}); "
                             "pass suite= (--suite)")
        first_obs = root[names[0]].get("obs", {})
        if obs_keys is None:
            obs_keys = ["observation"] if "observation" in first_obs else list(LOW_DIM_KEYS)
        demo_tasks = []
        for name in names:
            given = task or root[name].attrs.get("task") or env_args.get("env_name")
            if given is None:
                raise ValueError(f"{path}/data/{name}: no task in the file; pass task= (--task)")
            demo_tasks.append(canonical_task(suite, str(given)))
        tasks = (list(saved["tasks"]) if saved.get("tasks") and set(demo_tasks) <= set(saved["tasks"])
                 else list(dict.fromkeys(demo_tasks)))
        episodes = [_episode(root[name], i, tasks.index(t), len(tasks), obs_keys, f"{path}/data/{name}")
                    for i, (name, t) in enumerate(zip(names, demo_tasks, strict=True))]
    for key, label in ((keys.ACTION, "action"), (keys.OBS, "observation")):
        sizes = {ep[key].shape[-1] for ep in episodes}
        if len(sizes) > 1:
            raise ValueError(f"{path}: demos have unequal {label} sizes {sorted(sizes)}")
    data = torch.cat(episodes)
    starts = data["step"] == 0
    kept = {t: demo_tasks.count(t) for t in tasks}
    meta = saved or {
        "suite": suite, "tasks": tasks, "episodes": min(kept.values()), "seed": None, "max_steps": None,
        "success_hold": None, "styles": 1, "episodes_kept": kept, "expert_success": {t: None for t in tasks},
        "attempts": None, "episode_seeds": {t: [] for t in tasks}, "expert_success_by_style": None,
        "chunk_spread": None, "env_steps": len(data), "env_steps_per_s": None, "versions": package_versions(),
    }
    meta = {**meta, "num_transitions": len(data), "num_episodes": int(starts.sum()),
            "source": {"format": "robomimic", "file": str(path), "obs_keys": list(obs_keys)}}
    return write_demos(data, meta, out)


__all__ = ["LOW_DIM_KEYS", "export_robomimic", "import_robomimic"]
