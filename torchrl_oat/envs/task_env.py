"""``TaskEnv``: one simulator task as a TorchRL env with seeded resets, a success flag and a task one-hot.

MetaWorld and robosuite differ in how they are built, seeded and stepped; those differences live in small
*backends* (:mod:`torchrl_oat.envs.metaworld`, :mod:`torchrl_oat.envs.robosuite`). Everything TorchRL sees —
specs, the time limit, success-based termination, per-episode reset seeds — is written once, here.

Per-episode reset seeds make every initial state restorable: ``env.reset()`` draws the next seed from the
env's own generator (seeded by ``env.set_seed``) and writes it at ``"reset_seed"``;
``env.reset(TensorDict({"reset_seed": s}))`` restores the initial state of the episode that used ``s``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_oat import keys

MAX_SEED = 2**31 - 1


class Backend(Protocol):
    """What a simulator adapter provides to :class:`TaskEnv` (numpy in, numpy out)."""

    obs_dim: int
    action_dim: int

    def reset(self, seed: int) -> np.ndarray:
        """Reset to the initial state drawn from ``seed``; returns the observation ``[O]``."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Apply ``action [D]`` (already inside [-1, 1]); returns (observation ``[O]``, reward, success)."""


class TaskEnv(EnvBase):
    """A single-task TorchRL env over a simulator backend.

    Args:
        backend: the simulator adapter (see :class:`Backend`).
        task: the task's name (kept for logging and for the experts).
        task_index: index of this task in ``num_tasks`` (the one-hot position).
        num_tasks: size of the task set the one-hot ranges over.
        max_steps: episodes are truncated after this many steps.
        success_hold: if set, the episode terminates once success has held for this many consecutive
            steps (1 = stop at the first success). ``None`` never terminates on success.
        obs_dim: pad the observation with zeros to this size (for task sets of unequal observation sizes).
        action_dim: the action's size (default the backend's); a larger one lets a task set of unequal action
            sizes share one action space: the backend reads the first ``backend.action_dim`` entries.
        seed: seed of the reset-seed generator.

    Shape:
        - ``observation``: ``[O]`` float32; ``task``: ``[T]`` float32 one-hot; ``task_id``, ``reset_seed``:
          ``[]`` int64; ``success``: ``[1]`` bool; ``action``: ``[D]`` float32 in [-1, 1].
    """

    def __init__(
        self,
        backend: Backend,
        *,
        task: str,
        task_index: int = 0,
        num_tasks: int = 1,
        max_steps: int = 200,
        success_hold: int | None = None,
        obs_dim: int | None = None,
        action_dim: int | None = None,
        seed: int = 0,
    ):
        super().__init__(batch_size=torch.Size([]))
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if success_hold is not None and success_hold < 1:
            raise ValueError(f"success_hold must be None or >= 1, got {success_hold}")
        obs_dim = backend.obs_dim if obs_dim is None else obs_dim
        if obs_dim < backend.obs_dim:
            raise ValueError(f"obs_dim={obs_dim} is smaller than task {task!r}'s observation ({backend.obs_dim})")
        action_dim = backend.action_dim if action_dim is None else action_dim
        if action_dim < backend.action_dim:
            raise ValueError(f"action_dim={action_dim} is smaller than task {task!r}'s action ({backend.action_dim})")
        self.backend, self.task, self.task_index, self.num_tasks = backend, task, task_index, num_tasks
        self.max_steps, self.success_hold, self.obs_dim = max_steps, success_hold, obs_dim
        self._task_onehot = torch.zeros(num_tasks)
        self._task_onehot[task_index] = 1.0
        self._steps = self._held = 0
        self._reset_seed = 0

        self.observation_spec = Composite(
            {
                keys.OBS: Unbounded((obs_dim,), dtype=torch.float32),
                keys.TASK: Bounded(0.0, 1.0, (num_tasks,), dtype=torch.float32),
                keys.TASK_ID: Unbounded((), dtype=torch.int64),
                keys.RESET_SEED: Unbounded((), dtype=torch.int64),
                keys.SUCCESS: Binary(n=1, shape=(1,), dtype=torch.bool),
            }
        )
        # the reset seed is also state, which reset reads: TransformedEnv and batched envs forward state keys
        self.state_spec = Composite({keys.RESET_SEED: Unbounded((), dtype=torch.int64)})
        self.action_spec = Bounded(-1.0, 1.0, (action_dim,), dtype=torch.float32)
        self.reward_spec = Unbounded((1,), dtype=torch.float32)
        self.done_spec = Composite(
            {k: Categorical(2, (1,), dtype=torch.bool) for k in ("done", "terminated", "truncated")}
        )
        self._set_seed(seed)

    # -- TorchRL hooks -------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._seed_rng = np.random.default_rng(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        given = None if tensordict is None else tensordict.get(keys.RESET_SEED, None)
        seed = int(self._seed_rng.integers(MAX_SEED)) if given is None else int(given)
        self._reset_seed = seed
        self._steps = self._held = 0
        obs = self.backend.reset(seed)
        return self._observation(obs, success=False).update(
            {"done": torch.zeros(1, dtype=torch.bool), "terminated": torch.zeros(1, dtype=torch.bool),
             "truncated": torch.zeros(1, dtype=torch.bool)}
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if not torch.isfinite(action).all():
            raise ValueError(f"TaskEnv({self.task}): action has NaN/inf entries: {action}")
        action = action.detach().clamp(-1.0, 1.0).cpu().numpy().astype(np.float64)
        obs, reward, success = self.backend.step(action[: self.backend.action_dim])
        self._steps += 1
        self._held = self._held + 1 if success else 0
        terminated = self.success_hold is not None and self._held >= self.success_hold
        truncated = self._steps >= self.max_steps and not terminated
        out = self._observation(obs, success=success)
        out.update(
            {
                "reward": torch.tensor([reward], dtype=torch.float32),
                "done": torch.tensor([terminated or truncated]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([truncated]),
            }
        )
        return out

    # -- helpers -------------------------------------------------------------------------------------
    def _observation(self, obs: np.ndarray, *, success: bool) -> TensorDict:
        flat = torch.zeros(self.obs_dim, dtype=torch.float32)
        flat[: obs.shape[0]] = torch.as_tensor(obs, dtype=torch.float32)
        return TensorDict(
            {
                keys.OBS: flat,
                keys.TASK: self._task_onehot.clone(),
                keys.TASK_ID: torch.tensor(self.task_index),
                keys.RESET_SEED: torch.tensor(self._reset_seed),
                keys.SUCCESS: torch.tensor([bool(success)]),
            },
            batch_size=[],
        )

    @property
    def step_count(self) -> int:
        """Steps taken in the current episode."""
        return self._steps
