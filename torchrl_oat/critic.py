"""``ValueNet``: the critic of token-space PPO, a state-value network over the policy's observation.

It reads what the policy reads (``observation_history [*B, To, O]`` and ``task [*B, T]``), normalises the
observations with its own copy of the policy's statistics, and predicts the value of the decision state.
:func:`make_critic` wraps it as a TorchRL ``ValueOperator`` writing ``state_value [*B, 1]``, what
``ClipPPOLoss`` and ``GAE`` expect.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_oat.policy import TokenPolicy
    >>> policy = TokenPolicy(obs_dim=5, num_tasks=2, vocab_size=16, num_tokens=4, width=32, depth=1)
    >>> critic = make_critic(policy, width=32)
    >>> td = TensorDict({"observation_history": torch.randn(3, 2, 5), "task": torch.eye(2)[[0, 1, 1]]}, [3])
    >>> critic(td)["state_value"].shape
    torch.Size([3, 1])
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torchrl.modules import ValueOperator

from torchrl_oat import keys
from torchrl_oat.obs_encoder import ObsEncoder
from torchrl_oat.policy import TokenPolicy


class ValueNet(nn.Module):
    """Observation history + task → ``V(s)``: the policy's observation encoder shape, then an MLP head.

    Shape:
        - obs: ``[*B, To, O]``, task: ``[*B, T]`` → value ``[*B, 1]``.
    """

    def __init__(self, encoder: ObsEncoder, obs_horizon: int, width: int):
        super().__init__()
        self.encoder = encoder
        self.head = nn.Sequential(nn.GELU(), nn.Linear(obs_horizon * width, width), nn.GELU(), nn.Linear(width, 1))

    def forward(self, obs: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        batch = obs.shape[:-2]
        memory = self.encoder(obs.reshape(-1, *obs.shape[-2:]), task.reshape(-1, task.shape[-1]))  # [B, To, d]
        return self.head(memory.flatten(1)).reshape(*batch, 1)


def make_critic(policy: TokenPolicy, *, width: int = 128) -> ValueOperator:
    """A fresh critic for ``policy``'s observations (its own copy of the policy's observation statistics)."""
    cfg = policy.config
    encoder = ObsEncoder(copy.deepcopy(policy.encoder.normalizer), cfg["num_tasks"], cfg["obs_horizon"], width)
    return ValueOperator(ValueNet(encoder, cfg["obs_horizon"], width), in_keys=[keys.OBS_HISTORY, keys.TASK])
