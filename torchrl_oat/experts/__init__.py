"""Scripted experts that generate demonstrations: MetaWorld's shipped policies, robosuite waypoint experts.

``make_expert(env)`` returns a ``TensorDictModuleBase`` that reads the env's tensordict and writes
``"action"``; call ``expert.reset()`` at the start of every episode (the robosuite experts are stateful).
"""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase

from torchrl_oat.envs.task_env import TaskEnv


def make_expert(env: TaskEnv) -> TensorDictModuleBase:
    """The scripted expert for ``env``'s task (MetaWorld or robosuite)."""
    from torchrl_oat.envs.metaworld import MetaWorldBackend
    from torchrl_oat.envs.robosuite import RobosuiteBackend

    if isinstance(env.backend, MetaWorldBackend):
        from torchrl_oat.experts.metaworld import MetaWorldExpert

        return MetaWorldExpert(env.task)
    if isinstance(env.backend, RobosuiteBackend):
        from torchrl_oat.experts.robosuite import make_robosuite_expert

        return make_robosuite_expert(env)
    raise ValueError(f"no scripted expert for {type(env.backend).__name__} (task {env.task!r})")


__all__ = ["make_expert"]
