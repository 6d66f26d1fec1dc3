"""MetaWorld's shipped scripted experts (``metaworld.policies``) as a TensorDict module."""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_oat import keys


class MetaWorldExpert(TensorDictModuleBase):
    """Reads ``"observation" [*B, 39]``, writes the expert's ``"action" [*B, 4]`` clipped to [-1, 1].

    Examples:
        >>> from torchrl_oat.envs import make_env
        >>> env = make_env("metaworld", "coffee-pull", seed=0, max_steps=10)
        >>> expert = MetaWorldExpert("coffee-pull-v3")
        >>> env.rollout(10, policy=expert)["action"].shape
        torch.Size([10, 4])
    """

    in_keys = [keys.OBS]
    out_keys = [keys.ACTION]

    def __init__(self, task: str):
        super().__init__()
        from metaworld.policies import ENV_POLICY_MAP

        self.task = task
        self.policy = ENV_POLICY_MAP[task]()

    def reset(self) -> None:
        """MetaWorld's experts are stateless."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(keys.OBS)
        flat = obs.reshape(-1, obs.shape[-1]).double().cpu().numpy()
        with warnings.catch_warnings():  # "Constant(s) may be too high": we clip, as the env does
            warnings.simplefilter("ignore", UserWarning)
            actions = np.stack([self.policy.get_action(o) for o in flat])
        action = torch.as_tensor(np.clip(actions, -1.0, 1.0), dtype=torch.float32)
        tensordict.set(keys.ACTION, action.reshape(*obs.shape[:-1], -1))
        return tensordict
