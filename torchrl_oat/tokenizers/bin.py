"""Bin (RT-2 / OpenVLA): one token per action dimension per time step, uniform bins over [-1, 1].

Wraps TorchRL's element-wise ``torchrl.data.vla.UniformActionTokenizer`` and flattens the chunk
time-major: ``K = H * D`` (128 for 32 × 4, 224 for 32 × 7).

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(2), torch.ones(2)), horizon=3)
    >>> ids = tok.encode(torch.zeros(1, 3, 2))
    >>> ids.shape, tok.vocab_size
    (torch.Size([1, 6]), 256)
    >>> float((tok.decode(ids) - 0).abs().max()) <= 1 / 256
    True
"""

from __future__ import annotations

import torch
from torchrl.data.vla import UniformActionTokenizer

from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer


class BinTokenizer(ChunkTokenizer):
    """Uniform per-dimension binning (``kind="bin"``).

    Args:
        normalizer: the action normaliser.
        horizon: ``H``.
        num_bins: bins per dimension (256).
    """

    kind = "bin"

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, *, num_bins: int = 256):
        super().__init__(normalizer, horizon, {"num_bins": num_bins})
        self.bins = UniformActionTokenizer(num_bins, low=-1.0, high=1.0, action_dim=normalizer.action_dim)

    @property
    def num_tokens(self) -> int:
        return self.horizon * self.action_dim

    @property
    def vocab_size(self) -> int:
        return self.bins.num_bins

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.bins.encode(x).reshape(x.shape[0], -1).long()  # [B, H * D], time-major

    def _decode(self, ids: torch.Tensor) -> torch.Tensor:
        return self.bins.decode(ids.reshape(ids.shape[0], self.horizon, self.action_dim)).float()
