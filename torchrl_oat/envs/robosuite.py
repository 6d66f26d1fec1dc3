"""robosuite 1.5 tasks (Panda, OSC_POSE, 20 Hz, low-dim state) as :class:`~torchrl_oat.envs.task_env.TaskEnv`
backends.

The observation is robomimic's low-dim set: the end effector's position and quaternion, the gripper's joint
positions and the task's ``object-state`` (:data:`OBS_KEYS`; Lift 19-d, Can and Square 23-d, Stack 32-d), the
observation of robomimic's low-dim datasets, so that their demos (``recipes/import_demos.py``) and this env
agree; the action is 7-d (OSC_POSE delta pose + gripper) in [-1, 1]. ``hard_reset=False`` keeps resets
at milliseconds instead of rebuilding the model. robosuite draws object placements from the env's own
``np.random.Generator``; the backend reseeds that generator in place before each reset, so the same reset
seed gives the same initial state.
"""

from __future__ import annotations

import logging

import numpy as np

TASKS = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare", "stack": "Stack"}
"""Short names → robosuite environment names."""
OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object-state")
"""The observation, in order: robomimic's low-dim keys (its ``object`` is robosuite's ``object-state``). The joint
positions, velocities and accelerations of ``robot0_proprio-state`` are left out: with them (60–73 dims) the
regressor succeeded less on the mean, on Lift by 0.26 (docs/simulators.md)."""
OBS_DIMS = {"lift": 19, "can": 23, "square": 23, "stack": 32}
"""Flattened observation sizes (checked against the simulator when a backend is built)."""
ROBOMIMIC = ("lift", "can", "square")
"""The paper's RoboMimic task set."""


def canonical_task(name: str) -> str:
    """``"Lift"``, ``"lift"`` or ``"PickPlaceCan"`` → the short name (``"lift"``, ``"can"``, ...)."""
    by_env_name = {v.lower(): k for k, v in TASKS.items()}
    return by_env_name.get(name.lower(), name.lower())


class RobosuiteBackend:
    """One robosuite task (see :class:`~torchrl_oat.envs.task_env.Backend`)."""

    action_dim = 7

    def __init__(self, task: str):
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        logging.getLogger("robosuite_logs").setLevel(logging.ERROR)  # its import resets the level to INFO

        self.task = task
        self.env = robosuite.make(
            TASKS[task],
            robots="Panda",
            controller_configs=load_composite_controller_config(controller="BASIC", robot="Panda"),
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            control_freq=20,
            hard_reset=False,
            ignore_done=True,
            reward_shaping=True,
        )
        self.obs_dim = int(self._flatten(self.env.reset()).shape[0])
        if self.obs_dim != OBS_DIMS[task]:
            raise RuntimeError(f"robosuite {task}: observation has {self.obs_dim} dims, expected {OBS_DIMS[task]}")

    @staticmethod
    def _flatten(obs: dict) -> np.ndarray:
        return np.concatenate([obs[key] for key in OBS_KEYS])

    def reset(self, seed: int) -> np.ndarray:
        # placement samplers hold a reference to env.rng: reseed it in place
        self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        return self._flatten(self.env.reset())

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        obs, reward, _, _ = self.env.step(action)
        return self._flatten(obs), float(reward), bool(self.env._check_success())
