"""``TaskCycle``: one env that runs its episodes on several envs in turn (episode ``n`` on env ``n mod M``).

A multi-task collection with fewer envs than tasks — GRPO's groups of ``G`` envs that share their seed, two
groups of 8 for four tasks — would otherwise never see some tasks. Each env keeps its own reset-seed stream,
so two ``TaskCycle`` built alike draw the same initial states for their ``n``-th episodes: the members of a
GRPO group still start each episode from the same state, of the same task.

The envs must share their specs (a task set's envs do: the observation is padded to the set's, the task one-hot
ranges over the set); each keeps its transforms, so a chunk decoder or frame stack never mixes two tasks.

Examples:
    >>> from functools import partial
    >>> from torchrl_oat.envs import make_env
    >>> tasks = ["box-close", "coffee-pull"]
    >>> env = TaskCycle([partial(make_env, "metaworld", t, tasks=tasks, seed=i, max_steps=4)
    ...                  for i, t in enumerate(tasks)])
    >>> env.rollout(10, break_when_any_done=False)["task_id"].tolist()  # episodes of 4 steps
    [0, 0, 0, 0, 1, 1, 1, 1, 0, 0]
    >>> [int(env.reset()["task_id"]) for _ in range(3)]  # (one more reset: the rollout's third episode)
    [1, 0, 1]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from tensordict import TensorDictBase
from torchrl.envs import EnvBase


class TaskCycle(EnvBase):
    """Episode ``n`` runs on ``factories[n mod M]()`` (``M`` unbatched envs with identical specs; counted from the
    first reset).

    Args:
        factories: one constructor per env, in the order their episodes come.

    Shape:
        as the envs': unbatched, their keys and shapes.
    """

    def __init__(self, factories: Sequence[Callable[[], EnvBase]]):
        if not factories:
            raise ValueError("TaskCycle needs at least one env")
        envs = [make() for make in factories]
        first = envs[0]
        if first.batch_size:
            raise ValueError(f"TaskCycle cycles unbatched envs, got batch size {tuple(first.batch_size)}")
        for i, env in enumerate(envs[1:], 1):
            if env.output_spec != first.output_spec or env.input_spec != first.input_spec:
                raise ValueError(f"TaskCycle: env {i}'s specs differ from env 0's (a task set's envs share them: "
                                 f"build each with the same task set)")
        super().__init__(batch_size=first.batch_size, device=first.device)
        self.envs = envs
        self.full_observation_spec = first.full_observation_spec.clone()
        self.full_reward_spec = first.full_reward_spec.clone()
        self.full_done_spec = first.full_done_spec.clone()
        self.full_action_spec = first.full_action_spec.clone()
        self.full_state_spec = first.full_state_spec.clone()
        self.episodes = 0  # resets so far: the next episode runs on envs[episodes % M]
        self._current = first

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._current = self.envs[self.episodes % len(self.envs)]
        self.episodes += 1
        return self._current.reset(None if tensordict is None else tensordict.copy())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._current.step(tensordict.copy()).get("next")

    def _set_seed(self, seed: int | None) -> None:
        """Seeds env ``j`` with ``seed + j`` (each keeps a stream of its own)."""
        if seed is not None:
            for j, env in enumerate(self.envs):
                env.set_seed(seed + j)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.envs:
            if not env.is_closed:
                env.close()
        super().close(raise_if_closed=raise_if_closed)


def task_cycle(factories: Sequence[Callable[[], EnvBase]]) -> EnvBase:
    """``factories[0]()`` when there is one, else a :class:`TaskCycle` over them; picklable for env workers."""
    return factories[0]() if len(factories) == 1 else TaskCycle(factories)


__all__ = ["TaskCycle", "task_cycle"]
