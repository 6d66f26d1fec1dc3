"""``ObsEncoder``: the observation history and the task as memory vectors, shared by every policy and the critic.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> enc = ObsEncoder(ActionNormalizer(-torch.ones(5), torch.ones(5)), num_tasks=2, obs_horizon=2, dim=16)
    >>> enc(torch.zeros(3, 2, 5), torch.eye(2)[[0, 1, 1]]).shape
    torch.Size([3, 2, 16])
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_oat.normalize import ActionNormalizer


class ObsEncoder(nn.Module):
    """Observation history + task → ``To`` memory vectors for the decoder's cross-attention.

    Each history step is normalised (min/max statistics of the demos, saved with the policy), concatenated
    with the task one-hot and passed through a two-layer MLP; a learned embedding marks its time step.

    Shape:
        - obs: ``[B, To, O]``, task: ``[B, T]`` → memory ``[B, To, d]``.
    """

    def __init__(self, obs_normalizer: ActionNormalizer, num_tasks: int, obs_horizon: int, dim: int):
        super().__init__()
        self.normalizer = obs_normalizer
        self.mlp = nn.Sequential(nn.Linear(obs_normalizer.action_dim + num_tasks, dim), nn.GELU(),
                                 nn.Linear(dim, dim))
        self.time = nn.Parameter(torch.randn(obs_horizon, dim) * 0.02)  # [To, d]

    def forward(self, obs: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        B, To, _ = obs.shape
        x = torch.cat([self.normalizer.normalize(obs), task[:, None].expand(B, To, -1)], dim=-1)  # [B, To, O + T]
        return self.mlp(x) + self.time


__all__ = ["ObsEncoder"]
