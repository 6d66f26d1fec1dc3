"""Scripted experts that generate demonstrations: MetaWorld's shipped policies, robosuite waypoint experts.

``make_expert(env)`` returns a ``TensorDictModuleBase`` that reads the env's tensordict and writes
``"action"``; call ``expert.reset()`` at the start of every episode (the robosuite experts are stateful).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModuleBase

from torchrl_oat.envs.task_env import TaskEnv


def expert_tasks(suite: str) -> tuple[str, ...]:
    """The tasks of ``suite`` that have a scripted expert (canonical names; none for dm_control yet)."""
    from torchrl_oat.envs import valid_tasks

    if suite == "metaworld":
        return valid_tasks("metaworld")
    if suite == "robosuite":
        from torchrl_oat.experts.robosuite import PLANS

        return tuple(PLANS)
    valid_tasks(suite)  # an unknown suite raises by name
    return ()


def check_experts(suite: str, tasks: Sequence[str]) -> None:
    """Raise ``ValueError`` naming the tasks (canonical names) that have no scripted expert, and those that do.

    Examples:
        >>> check_experts("robosuite", ["lift", "stack"])
        Traceback (most recent call last):
        ...
        ValueError: no scripted expert for robosuite task stack; experts exist for lift, can, square
    """
    have = expert_tasks(suite)
    missing = [t for t in tasks if t not in have]
    if not missing:
        return
    which = f"task{'s' if len(missing) > 1 else ''} {', '.join(missing)}"
    where = (f"experts exist for {', '.join(have)}" if have
             else f"{suite} has no scripted experts (suites with experts: metaworld, robosuite)")
    raise ValueError(f"no scripted expert for {suite} {which}; {where}")


def make_expert(env: TaskEnv) -> TensorDictModuleBase:
    """The scripted expert for ``env``'s task (MetaWorld or robosuite)."""
    from torchrl_oat.envs.metaworld import MetaWorldBackend
    from torchrl_oat.envs.robosuite import RobosuiteBackend

    backend = getattr(env, "backend", None)  # a dm_control env is no TaskEnv: it has none
    if isinstance(backend, MetaWorldBackend):
        from torchrl_oat.experts.metaworld import MetaWorldExpert

        return MetaWorldExpert(env.task)
    if isinstance(backend, RobosuiteBackend):
        from torchrl_oat.experts.robosuite import make_robosuite_expert

        return make_robosuite_expert(env)
    raise ValueError(f"no scripted expert for {type(backend or env).__name__} (task {getattr(env, 'task', '?')!r}); "
                     "experts exist for metaworld and robosuite (lift, can, square)")


__all__ = ["check_experts", "expert_tasks", "make_expert"]
