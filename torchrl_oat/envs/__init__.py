"""Simulators as TorchRL envs: ``make_env(suite, task, seed=...)`` for MetaWorld, robosuite and dm_control.

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = make_env("metaworld", "box-close", seed=0, max_steps=20)
    >>> check_env_specs(env)
    >>> td = env.rollout(5)
    >>> td["observation"].shape, td["next", "success"].dtype
    (torch.Size([5, 39]), torch.bool)
    >>> resolve_tasks("metaworld", "mt4")
    ['box-close-v3', 'coffee-pull-v3', 'disassemble-v3', 'stick-pull-v3']
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from torchrl.envs import EnvBase

from torchrl_oat.envs import dmc as _dmc
from torchrl_oat.envs import metaworld as _mw
from torchrl_oat.envs import robosuite as _rs
from torchrl_oat.envs.task_env import TaskEnv

SUITES = ("metaworld", "robosuite", "dm_control")
DEFAULT_MAX_STEPS = {"metaworld": 200, "robosuite": 400, "dm_control": 1000}
"""Episode caps when none is given (MetaWorld: the OAT authors' 200; robosuite's experts need up to ~300)."""
QUICK_MAX_STEPS = 48
"""Episode cap of the recipes' ``--quick`` smoke runs (three decisions of 16 actions)."""
TASK_SETS = {
    "metaworld": {"mt4": _mw.MT4},
    "robosuite": {"robomimic": _rs.ROBOMIMIC, "all": tuple(_rs.TASKS)},
    "dm_control": {"scripted": _dmc.SCRIPTED},
}


def _check_suite(suite: str) -> None:
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")


def valid_tasks(suite: str) -> tuple[str, ...]:
    """Every task name ``suite`` accepts (canonical spelling)."""
    _check_suite(suite)
    if suite == "metaworld":
        return _mw.all_tasks()
    if suite == "robosuite":
        return tuple(_rs.TASKS)
    return _dmc.all_tasks()


def canonical_task(suite: str, task: str) -> str:
    """Normalise a task's spelling and check it exists; an unknown name raises with the valid names."""
    _check_suite(suite)
    name = {"metaworld": _mw.canonical_task, "robosuite": _rs.canonical_task,
            "dm_control": _dmc.canonical_task}[suite](task)
    valid = valid_tasks(suite)
    if name not in valid:
        sets = f" or a task set ({', '.join(TASK_SETS[suite])})" if TASK_SETS[suite] else ""
        raise ValueError(f"unknown {suite} task {task!r}; valid tasks: {', '.join(valid)}{sets}")
    return name


def resolve_tasks(suite: str, tasks: str | Sequence[str]) -> list[str]:
    """A task set's name (``"mt4"``), a comma-separated list or a sequence → canonical task names."""
    _check_suite(suite)
    if isinstance(tasks, str):
        if tasks in TASK_SETS[suite]:
            return list(TASK_SETS[suite][tasks])
        tasks = [t.strip() for t in tasks.split(",") if t.strip()]
    names = [canonical_task(suite, t) for t in tasks]
    if not names:
        raise ValueError(f"no {suite} task given")
    if len(set(names)) != len(names):
        raise ValueError(f"a task is listed twice: {names}")
    return names


def episode_seed(seed: int, task_index: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of task ``task_index`` in a run seeded with ``seed``.

    Derived with ``np.random.SeedSequence`` so streams never overlap across seeds, tasks and episodes.
    """
    return int(np.random.SeedSequence([seed, task_index, episode]).generate_state(1)[0] >> 1)


def observation_size(suite: str, tasks: str | Sequence[str]) -> int:
    """The size of the observation every env of the task set ``tasks`` writes (the largest task's: the others are
    zero-padded to it).

    Examples:
        >>> observation_size("metaworld", "mt4"), observation_size("robosuite", "lift,can")
        (39, 23)
    """
    task_set = resolve_tasks(suite, tasks)
    if suite == "metaworld":
        return _mw.MetaWorldBackend.obs_dim
    if suite == "robosuite":
        return max(_rs.OBS_DIMS[t] for t in task_set)
    return max(_dmc.dims(t)[0] for t in task_set)


def make_env(
    suite: str,
    task: str,
    *,
    seed: int = 0,
    tasks: str | Sequence[str] | None = None,
    max_steps: int | None = None,
    success_hold: int | None = None,
) -> EnvBase:
    """Build one task of a suite as a TorchRL env.

    Args:
        suite: ``"metaworld"``, ``"robosuite"`` or ``"dm_control"``.
        task: the task (``"box-close"``, ``"lift"``, ``"cheetah-run"``...).
        seed: seeds the env's reset-seed generator (see :class:`~torchrl_oat.envs.task_env.TaskEnv`).
        tasks: the task set the ``task`` one-hot ranges over (default: ``[task]``). For robosuite and
            dm_control the observation is zero-padded to the largest observation in the set; for dm_control
            the action too (a task reads the first entries it has).
        max_steps: episodes are truncated after this many steps (default ``DEFAULT_MAX_STEPS[suite]``;
            MetaWorld allows at most 500).
        success_hold: terminate once success held this many steps (``None``: never). dm_control's success
            is itself a reward held for some steps (:data:`torchrl_oat.envs.dmc.SUCCESS`).

    Returns:
        A :class:`TaskEnv`.
    """
    task = canonical_task(suite, task)
    max_steps = DEFAULT_MAX_STEPS[suite] if max_steps is None else max_steps
    task_set = [task] if tasks is None else resolve_tasks(suite, tasks)
    if task not in task_set:
        raise ValueError(f"task {task!r} is not in its task set {task_set}")
    if suite == "metaworld":
        if max_steps > _mw.MAX_PATH_LENGTH:
            raise ValueError(f"MetaWorld episodes last at most {_mw.MAX_PATH_LENGTH} steps, got {max_steps}")
        backend = _mw.MetaWorldBackend(task)
        action_dim = backend.action_dim
    elif suite == "robosuite":
        backend = _rs.RobosuiteBackend(task)
        action_dim = backend.action_dim
    else:
        backend = _dmc.DMControlBackend(task)
        action_dim = max(_dmc.dims(t)[1] for t in task_set)
    return TaskEnv(
        backend,
        task=task,
        task_index=task_set.index(task),
        num_tasks=len(task_set),
        max_steps=max_steps,
        success_hold=success_hold,
        obs_dim=observation_size(suite, task_set),
        action_dim=action_dim,
        seed=seed,
    )


__all__ = ["DEFAULT_MAX_STEPS", "QUICK_MAX_STEPS", "SUITES", "TASK_SETS", "TaskEnv", "canonical_task", "episode_seed",
           "make_env", "observation_size", "resolve_tasks", "valid_tasks"]
