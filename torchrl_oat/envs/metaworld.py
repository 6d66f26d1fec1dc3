"""MetaWorld v3 tasks as :class:`~torchrl_oat.envs.task_env.TaskEnv` backends (state observations, 39-d).

Every reset draws a fresh layout (``goal_observable`` env with ``_freeze_rand_vec = False``; ``Meta-World/MT1``
would cycle through only 50 fixed layouts). MetaWorld draws layouts from the global ``np.random`` state, so
the backend seeds it right before each reset: the same reset seed gives the same initial state.

Building an env compiles its task's MJCF file (0.1–0.2 s, most of the build): a process compiles each file once
and gives every later env of it a copy of that model (a copy is the same model, ~10× faster to make), so the
many envs an evaluation or a collector builds cost little more than one.
"""

from __future__ import annotations

import contextlib
import copy
import os
import threading

import numpy as np

MT4 = ("box-close-v3", "coffee-pull-v3", "disassemble-v3", "stick-pull-v3")
"""The OAT paper's MetaWorld task set."""
MAX_PATH_LENGTH = 500  # MetaWorld raises when stepped past this


def all_tasks() -> tuple[str, ...]:
    """The 50 MetaWorld v3 task names that ship a scripted expert."""
    from metaworld.policies import ENV_POLICY_MAP

    return tuple(sorted(ENV_POLICY_MAP))


def canonical_task(name: str) -> str:
    """``"box-close"`` or ``"box-close-v3"`` → ``"box-close-v3"``."""
    return name if name.endswith("-v3") else f"{name}-v3"


_COMPILED: dict[tuple[str, float], object] = {}  # (MJCF path, its mtime) -> the model compiled from it
_LOCK = threading.RLock()


@contextlib.contextmanager
def compiled_once():
    """Within this block, ``mujoco.MjModel.from_xml_path(path)`` compiles each file once per process and returns
    a copy of that model after (MetaWorld's envs call it on every construction, with no way to pass a model in).
    Forked env processes inherit the compiled models."""
    import mujoco

    original = mujoco.MjModel.__dict__["from_xml_path"]
    compile_file = mujoco.MjModel.from_xml_path

    def from_xml_path(filename, *args, **kwargs):
        if args or kwargs:  # assets given: not a plain file
            return compile_file(filename, *args, **kwargs)
        key = (os.path.realpath(filename), os.path.getmtime(filename))
        if key not in _COMPILED:
            _COMPILED[key] = compile_file(filename)
        return copy.copy(_COMPILED[key])

    with _LOCK:
        mujoco.MjModel.from_xml_path = from_xml_path
        try:
            yield
        finally:
            mujoco.MjModel.from_xml_path = original


class MetaWorldBackend:
    """One MetaWorld v3 task (see :class:`~torchrl_oat.envs.task_env.Backend`)."""

    obs_dim = 39
    action_dim = 4

    def __init__(self, task: str):
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* gymnasium ids)

        self.task = task
        with compiled_once():
            self.env = gym.make("Meta-World/goal_observable", env_name=task, seed=0, disable_env_checker=True)
        self.env.unwrapped._freeze_rand_vec = False

    def reset(self, seed: int) -> np.ndarray:
        np.random.seed(seed)  # noqa: NPY002 - MetaWorld samples layouts from the global numpy state
        obs, _ = self.env.reset(seed=seed)
        return obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        obs, reward, _, _, info = self.env.step(action)
        return obs, float(reward), bool(info["success"])
