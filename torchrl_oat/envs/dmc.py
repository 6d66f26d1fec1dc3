"""dm_control suite tasks as :class:`~torchrl_oat.envs.task_env.TaskEnv` backends, with a success criterion.

The observation is the task's observation dict flattened in its own order (``point_mass-easy`` 4-d,
``reacher-easy`` 6-d, ``cartpole-balance`` 5-d); actions in [-1, 1] are mapped affinely onto the task's
action bounds (the identity for every task whose bounds are [-1, 1], which is almost all). dm_control draws
initial states from the task's ``np.random.RandomState``; the backend reseeds it in place before each reset,
so the same reset seed gives the same initial state. Its own time limit is switched off: ``TaskEnv`` truncates.

dm_control has rewards in [0, 1] and no success flag. Success here is **the reward at or above a threshold for
a number of consecutive steps** (:class:`RewardHold`), per task in :data:`SUCCESS` and
:data:`DEFAULT_SUCCESS` otherwise: the flag a step reports is true once the run of steps at or above the
threshold that ends there is long enough, so "the episode succeeded" means "some step's flag was true", as for
MetaWorld and robosuite.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cache

import numpy as np


@dataclass(frozen=True)
class RewardHold:
    """Success = reward ≥ ``threshold`` for ``hold`` consecutive steps.

    Examples:
        >>> RewardHold(0.9, 3).flags([0.95, 0.95, 0.5, 0.9, 1.0, 0.99, 0.2])
        [False, False, False, False, False, True, False]
    """

    threshold: float
    hold: int

    def __post_init__(self):
        if self.hold < 1:
            raise ValueError(f"RewardHold: hold must be >= 1, got {self.hold}")

    def update(self, run: int, reward: float) -> tuple[int, bool]:
        """One step: the length of the run of steps at or above the threshold ending here, and the flag."""
        run = run + 1 if reward >= self.threshold else 0
        return run, run >= self.hold

    def flags(self, rewards) -> list[bool]:
        """The success flag of every step of a reward sequence (what the backend reports step by step)."""
        out, run = [], 0
        for r in rewards:
            run, flag = self.update(run, r)
            out.append(flag)
        return out


SCRIPTED = ("point_mass-easy", "reacher-easy", "cartpole-balance")
"""The task set ``"scripted"`` (``cartpole-swingup`` has an expert too, but its 1,000-step episodes would
outweigh the others' windows: train on it by name)."""
SUCCESS = {
    # inside the 1.5 cm target with small control (the reward is near_target x (4 + small_control) / 5)
    "point_mass-easy": RewardHold(0.9, 10),
    # the finger inside the target (a binary reward) for 10 steps (0.2 s)
    "reacher-easy": RewardHold(0.9, 10),
    # upright, centred and still (the reward's four factors) for 5 s of the 10 s episode
    "cartpole-balance": RewardHold(0.8, 500),
    # swung up from hanging down, then upright, centred and still for 5 s of the 10 s episode
    "cartpole-swingup": RewardHold(0.8, 500),
}
"""The success criterion of each task with a scripted expert."""
DEFAULT_SUCCESS = RewardHold(0.9, 10)
"""The criterion of every other dm_control task."""


def all_tasks() -> tuple[str, ...]:
    """Every dm_control suite task, as ``"domain-task"``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from dm_control import suite

    return tuple(f"{d}-{t}" for d, t in suite.ALL_TASKS)


def canonical_task(name: str) -> str:
    """``"point_mass/easy"`` or ``"point_mass-easy"`` → ``"point_mass-easy"``."""
    return name.replace("/", "-", 1)


@cache
def dims(task: str) -> tuple[int, int]:
    """``(observation size, action size)`` of a task (builds it once per process)."""
    backend = DMControlBackend(task)
    return backend.obs_dim, backend.action_dim


class DMControlBackend:
    """One dm_control suite task (see :class:`~torchrl_oat.envs.task_env.Backend`).

    Attributes:
        env: the dm_control ``Environment`` (its ``physics`` is what the scripted experts read).
        success: the task's :class:`RewardHold`.
    """

    def __init__(self, task: str):
        os.environ.setdefault("MUJOCO_GL", "egl")
        from dm_control import suite

        domain, name = task.split("-", 1)
        self.task = task
        self.env = suite.load(domain, name, task_kwargs={"random": 0, "time_limit": float("inf")})
        spec = self.env.action_spec()
        self._low, self._high = np.asarray(spec.minimum, np.float64), np.asarray(spec.maximum, np.float64)
        self.action_dim = int(spec.shape[0])
        self.obs_dim = int(sum(int(np.prod(s.shape)) for s in self.env.observation_spec().values()))
        self.success = SUCCESS.get(task, DEFAULT_SUCCESS)
        self._run = 0

    @staticmethod
    def _flatten(obs: dict) -> np.ndarray:
        return np.concatenate([np.asarray(v, np.float64).ravel() for v in obs.values()])

    def reset(self, seed: int) -> np.ndarray:
        self.env.task.random.seed(seed)
        self._run = 0
        return self._flatten(self.env.reset().observation)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        ts = self.env.step(scaled)
        reward = float(ts.reward)
        self._run, success = self.success.update(self._run, reward)
        return self._flatten(ts.observation), reward, success
