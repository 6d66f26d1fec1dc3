"""Scripted experts that generate demonstrations: MetaWorld's shipped policies, robosuite waypoint experts,
dm_control LQR controllers.

``make_expert(env)`` returns a ``TensorDictModuleBase`` that reads the env's tensordict and writes
``"action"``; call ``expert.reset()`` at the start of every episode (the robosuite experts are stateful).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModuleBase

from torchrl_oat.envs.task_env import TaskEnv


def expert_tasks(suite: str) -> tuple[str, ...]:
    """The tasks of ``suite`` that have a scripted expert (canonical names)."""
    from torchrl_oat.envs import valid_tasks

    if suite == "metaworld":
        return valid_tasks("metaworld")
    if suite == "robosuite":
        from torchrl_oat.experts.robosuite import PLANS

        return tuple(PLANS)
    valid_tasks(suite)  # an unknown suite raises by name
    from torchrl_oat.experts.dmc import EXPERTS

    return tuple(EXPERTS)


def check_experts(suite: str, tasks: Sequence[str]) -> None:
    """Raise ``ValueError`` naming the tasks (canonical names) that have no scripted expert, and those that do.

    Examples:
        >>> check_experts("dm_control", ["reacher-easy", "cheetah-run"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: no scripted expert for dm_control task cheetah-run; experts exist for point_mass-easy, ...
    """
    have = expert_tasks(suite)
    missing = [t for t in tasks if t not in have]
    if not missing:
        return
    which = f"task{'s' if len(missing) > 1 else ''} {', '.join(missing)}"
    where = f"experts exist for {', '.join(have)}"
    raise ValueError(f"no scripted expert for {suite} {which}; {where}")


def make_expert(env: TaskEnv) -> TensorDictModuleBase:
    """The scripted expert for ``env``'s task."""
    from torchrl_oat.envs.dmc import DMControlBackend
    from torchrl_oat.envs.metaworld import MetaWorldBackend
    from torchrl_oat.envs.robosuite import RobosuiteBackend

    backend = getattr(env, "backend", None)
    if isinstance(backend, MetaWorldBackend):
        from torchrl_oat.experts.metaworld import MetaWorldExpert

        return MetaWorldExpert(env.task)
    if isinstance(backend, RobosuiteBackend):
        from torchrl_oat.experts.robosuite import make_robosuite_expert

        return make_robosuite_expert(env)
    if isinstance(backend, DMControlBackend):
        from torchrl_oat.experts.dmc import make_dmc_expert

        return make_dmc_expert(env)
    raise ValueError(f"no scripted expert for {type(backend or env).__name__} (task {getattr(env, 'task', '?')!r}): "
                     "experts drive the envs of torchrl_oat.envs.make_env")


__all__ = ["check_experts", "expert_tasks", "make_expert"]
