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

from dataclasses import asdict, dataclass

import torch
from torchrl.data.vla import UniformActionTokenizer

from torchrl_oat.config import make_config
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers.base import ChunkTokenizer


@dataclass(frozen=True)
class BinConfig:
    """Bin's one hyper-parameter."""

    num_bins: int = 256
    """Uniform bins per action dimension over the normalised [-1, 1]."""

    def __post_init__(self):
        if self.num_bins < 2:
            raise ValueError(f"num_bins must be >= 2, got {self.num_bins}")


class BinTokenizer(ChunkTokenizer):
    """Uniform per-dimension binning (``kind="bin"``).

    Args:
        normalizer: the action normaliser.
        horizon: ``H``.
        config: a :class:`BinConfig`; **fields: its fields to override (``num_bins=256``).
    """

    kind = "bin"

    def __init__(self, normalizer: ActionNormalizer, horizon: int = 32, config: BinConfig | None = None, **fields):
        cfg = make_config(BinConfig, config, fields, "BinTokenizer")
        super().__init__(normalizer, horizon, asdict(cfg))
        self.bins = UniformActionTokenizer(cfg.num_bins, low=-1.0, high=1.0, action_dim=normalizer.action_dim)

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
