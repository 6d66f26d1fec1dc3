"""Per-dimension min/max action normaliser to [-1, 1], an ``nn.Module`` whose statistics travel with the model."""

from __future__ import annotations

import torch
from torch import nn

MIN_RANGE = 1e-4
"""Dimensions whose range over the data is below this are constant: they normalise to 0."""


def _rederive(module: ActionNormalizer, _incompatible) -> None:
    module._derive()


class ActionNormalizer(nn.Module):
    """Maps raw actions ``[..., D]`` to ``[-1, 1]`` per dimension and back.

    The statistics are buffers, so they are saved and restored with any model that holds the normaliser
    (a tokenizer, a policy). Dimensions whose range is below ``MIN_RANGE`` map to 0 and back to their
    midpoint.

    Args:
        low: per-dimension minimum ``[D]``.
        high: per-dimension maximum ``[D]``.

    Examples:
        >>> actions = torch.tensor([[0.0, 2.0, 5.0], [1.0, 4.0, 5.0]])
        >>> norm = ActionNormalizer.fit(actions)
        >>> norm.normalize(actions)
        tensor([[-1., -1.,  0.],
                [ 1.,  1.,  0.]])
        >>> torch.allclose(norm.unnormalize(norm.normalize(actions)), actions)
        True
    """

    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.ndim != 1 or low.shape != high.shape:
            raise ValueError(f"low and high must be vectors of one shape, got {tuple(low.shape)}, {tuple(high.shape)}")
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError("normaliser statistics contain NaN/inf")
        if (high < low).any():
            raise ValueError("normaliser statistics have high < low")
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        # derived constants: not saved, recomputed from low/high (also after load_state_dict)
        self.register_buffer("_active", torch.empty(0, dtype=torch.bool), persistent=False)
        self._derive()
        self.register_load_state_dict_post_hook(_rederive)  # a module-level function: the module pickles

    def _derive(self) -> None:
        self._active = (self.high - self.low) >= MIN_RANGE

    @classmethod
    def fit(cls, actions: torch.Tensor) -> ActionNormalizer:
        """Fit the statistics on ``actions [..., D]``."""
        actions = torch.as_tensor(actions, dtype=torch.float32)
        if actions.ndim < 2 or actions.numel() == 0:
            raise ValueError(f"fit needs a non-empty [..., D] tensor, got shape {tuple(actions.shape)}")
        flat = actions.reshape(-1, actions.shape[-1])
        if not torch.isfinite(flat).all():
            raise ValueError("cannot fit a normaliser on actions with NaN/inf")
        return cls(flat.min(0).values, flat.max(0).values)

    @property
    def action_dim(self) -> int:
        return self.low.shape[0]

    def _check(self, x: torch.Tensor) -> None:
        if x.ndim < 1 or x.shape[-1] != self.action_dim:
            raise ValueError(f"expected actions [..., {self.action_dim}], got shape {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Raw ``[..., D]`` → normalised ``[..., D]`` (in [-1, 1] on the fitted data)."""
        self._check(x)
        scale = torch.where(self._active, self.high - self.low, torch.ones_like(self.low))
        y = 2.0 * (x - self.low) / scale - 1.0
        return torch.where(self._active, y, torch.zeros_like(y))

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """Normalised ``[..., D]`` → raw ``[..., D]``; the exact inverse of :meth:`normalize`."""
        self._check(y)
        x = (y + 1.0) / 2.0 * (self.high - self.low) + self.low
        return torch.where(self._active, x, (self.low + self.high) / 2.0)

    forward = normalize

    def extra_repr(self) -> str:
        return f"action_dim={self.action_dim}"
