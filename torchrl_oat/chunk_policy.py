"""``ChunkPolicy``: the continuous baseline — the token policy's observation encoder, regressing the chunk.

``bc_oat.py --tokenizer none`` trains it with TorchRL's ``BCLoss`` (MSE on the normalised chunk) under the same
budget as the token policies, and drives the env through :class:`~torchrl_oat.transforms.ExecuteChunk`.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> policy = ChunkPolicy(obs_dim=5, num_tasks=2, action_normalizer=ActionNormalizer(-torch.ones(3), torch.ones(3)),
    ...                      horizon=8, width=32)
    >>> td = policy(TensorDict({"observation_history": torch.randn(4, 2, 5), "task": torch.eye(2)[[0, 1, 0, 1]]}, [4]))
    >>> td["vla_action", "chunk"].shape, bool(td["vla_action", "chunk"].abs().max() <= 1)
    (torch.Size([4, 8, 3]), True)
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_oat import keys
from torchrl_oat.checkpoint import load_module, save_module
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.obs_encoder import ObsEncoder

FILE_FORMAT = "torchrl_oat.chunk_policy/1"


class ChunkPolicy(TensorDictModuleBase):
    """Observation history → a whole action chunk, regressed (no tokens).

    Args:
        obs_dim: ``O``.
        num_tasks: ``T``.
        action_normalizer: the demos' action statistics (the output is unnormalised with them).
        horizon: ``H``.
        obs_horizon: ``To``.
        obs_normalizer: the demos' observation statistics (default: identity on [-1, 1]).
        width: ``d`` of the encoder; the head's hidden layers are ``4 d`` wide.

    Shape:
        - in: ``observation_history [*B, To, O]``, ``task [*B, T]``.
        - out: ``("vla_action", "chunk_normalized") [*B, H, D]`` and ``("vla_action", "chunk") [*B, H, D]``
          (raw units, inside the demos' range).
    """

    def __init__(self, obs_dim: int, num_tasks: int, action_normalizer: ActionNormalizer | None = None, *,
                 horizon: int = 32, action_dim: int | None = None, obs_horizon: int = 2,
                 obs_normalizer: ActionNormalizer | None = None, width: int = 128):
        super().__init__()
        if action_normalizer is None and action_dim is None:
            raise ValueError("pass the action_normalizer (or, to restore a saved policy, the action_dim)")
        action_normalizer = action_normalizer or ActionNormalizer(-torch.ones(action_dim), torch.ones(action_dim))
        action_dim = action_normalizer.action_dim
        self.config = {"obs_dim": obs_dim, "num_tasks": num_tasks, "horizon": horizon, "action_dim": action_dim,
                       "obs_horizon": obs_horizon, "width": width}
        self.in_keys = [keys.OBS_HISTORY, keys.TASK]
        self.out_keys = [keys.NORMALIZED_CHUNK_KEY, keys.ACTION_CHUNK_KEY]
        self.horizon, self.action_dim = horizon, action_dim
        self.action_normalizer = action_normalizer
        normalizer = obs_normalizer or ActionNormalizer(-torch.ones(obs_dim), torch.ones(obs_dim))
        self.encoder = ObsEncoder(normalizer, num_tasks, obs_horizon, width)
        self.head = nn.Sequential(nn.Linear(obs_horizon * width, 4 * width), nn.GELU(), nn.Linear(4 * width, 4 * width),
                                  nn.GELU(), nn.Linear(4 * width, horizon * action_dim))  # [B, To * d] → [B, H * D]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, task = tensordict.get(keys.OBS_HISTORY), tensordict.get(keys.TASK)
        batch = tensordict.batch_size
        memory = self.encoder(obs.reshape(-1, *obs.shape[-2:]), task.reshape(-1, task.shape[-1]))  # [B, To, d]
        x = self.head(memory.flatten(1)).view(*batch, self.horizon, self.action_dim)  # [*B, H, D]
        tensordict.set(keys.NORMALIZED_CHUNK_KEY, x)
        tensordict.set(keys.ACTION_CHUNK_KEY, self.action_normalizer.unnormalize(x.detach().clamp(-1.0, 1.0)))
        return tensordict

    def save(self, path: str | os.PathLike) -> None:
        """Write config + weights (with both normalisers' statistics) to one file, atomically."""
        save_module(self, path, FILE_FORMAT)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ChunkPolicy:
        """Restore a policy written by :meth:`save`."""
        return load_module(cls, path, FILE_FORMAT)
