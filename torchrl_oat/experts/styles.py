"""Multimodal demonstrations: an expert that follows one of several distinct strategies per episode.

MetaWorld's scripted experts are deterministic functions of the state, so their demos are unimodal — the
case where regressing the mean chunk is optimal. :class:`StyledExpert` makes them multimodal: style 0 is the
plain expert; style ``s >= 1`` first carries the hand to a via-point beside its start (``radius`` away in the
x-y plane at angle ``2π (s - 1) / (N - 1)``, ``lift`` higher), holding the expert's gripper command, and then
hands over to the expert, which is closed-loop and recovers from there. From the same initial state the styles'
first chunks go in different directions (a mean over them goes in none), and each still solves the task.

:func:`chunk_spread` measures how multimodal a demo set is: for each episode, the squared distance between its
first action chunk and that of the episode whose initial observation is nearest (same task), averaged.

Examples:
    >>> from torchrl_oat.envs import make_env
    >>> from torchrl_oat.experts import make_expert
    >>> env = make_env("metaworld", "coffee-pull", seed=0, max_steps=10)
    >>> expert = StyledExpert(make_expert(env), styles=3)
    >>> expert.reset(style=1)
    >>> env.rollout(10, policy=expert)["action"].shape
    torch.Size([10, 4])
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_oat import keys

HAND = slice(0, 3)
"""Where MetaWorld's observation holds the hand position (metres)."""


class StyledExpert(TensorDictModuleBase):
    """Wraps a MetaWorld expert: ``reset(style)`` picks the episode's strategy (0: the expert itself).

    Args:
        expert: the scripted expert (reads ``"observation"``, writes ``"action"``).
        styles: number of strategies ``N`` (>= 1).
        radius: via-point distance from the start in the x-y plane (m).
        lift: via-point height above the start (m).
        gain: proportional gain of the detour (action units per metre; MetaWorld moves 1 cm per unit).
        tolerance: the detour ends within this distance of the via-point (m) ...
        max_detour: ... or after this many steps.
    """

    in_keys = [keys.OBS]
    out_keys = [keys.ACTION]

    def __init__(self, expert: TensorDictModuleBase, styles: int, *, radius: float = 0.08, lift: float = 0.04,
                 gain: float = 25.0, tolerance: float = 0.01, max_detour: int = 30):
        super().__init__()
        if styles < 1:
            raise ValueError(f"styles must be >= 1, got {styles}")
        self.expert, self.styles = expert, styles
        self.radius, self.lift, self.gain, self.tolerance, self.max_detour = radius, lift, gain, tolerance, max_detour
        self.style, self._via, self._steps = 0, None, 0

    def offset(self, style: int) -> torch.Tensor:
        """The via-point's offset from the start hand position ``[3]`` (zeros for style 0)."""
        if not 0 <= style < self.styles:
            raise ValueError(f"style must lie in [0, {self.styles}), got {style}")
        if style == 0:
            return torch.zeros(3)
        angle = 2.0 * math.pi * (style - 1) / max(1, self.styles - 1)
        return torch.tensor([self.radius * math.cos(angle), self.radius * math.sin(angle), self.lift])

    def reset(self, style: int = 0) -> None:
        """Start an episode with strategy ``style``."""
        self.offset(style)  # validates
        self.expert.reset()
        self.style, self._via, self._steps = style, None, 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.expert(tensordict)
        if self.style == 0 or self._steps is None:
            return tensordict
        obs = tensordict.get(keys.OBS)
        if obs.dim() != 1:
            raise ValueError(f"StyledExpert drives one env: observation {list(obs.shape)}, expected [O]")
        hand = obs[HAND].float()
        if self._via is None:  # the first step of the episode: fix the via-point beside the start
            self._via = hand + self.offset(self.style)
        error = self._via - hand
        if error.norm() < self.tolerance or self._steps >= self.max_detour:
            self._steps = None  # the expert drives from here on
            return tensordict
        self._steps += 1
        action = tensordict.get(keys.ACTION).clone()
        action[:3] = (self.gain * error).clamp(-1.0, 1.0)
        tensordict.set(keys.ACTION, action)
        return tensordict


def chunk_spread(actions: torch.Tensor, first_obs: torch.Tensor, starts: torch.Tensor, task_ids: torch.Tensor,
                 horizon: int = 16) -> float:
    """Mean squared distance between each episode's first ``horizon`` actions and those of the episode with the
    nearest initial observation in the same task (0 for identical behaviour from nearby states).

    Args:
        actions: all transitions' actions ``[N, D]``; episodes lie contiguously.
        first_obs: each episode's initial observation ``[E, O]``.
        starts: each episode's first row in ``actions`` ``[E]``.
        task_ids: each episode's task ``[E]``.
        horizon: the chunk length compared (an episode shorter than this is padded with its last action).
    """
    E = starts.shape[0]
    ends = torch.cat([starts[1:], torch.tensor([actions.shape[0]])])
    idx = (starts[:, None] + torch.arange(horizon)).minimum(ends[:, None] - 1)  # [E, horizon]
    chunks = actions[idx].flatten(1)  # [E, horizon * D]
    dist = torch.cdist(first_obs.double(), first_obs.double())
    dist[task_ids[:, None] != task_ids[None, :]] = math.inf
    dist.fill_diagonal_(math.inf)
    nearest = dist.argmin(1)
    valid = torch.isfinite(dist.min(1).values)  # an episode alone in its task has no neighbour
    if not valid.any():
        raise ValueError(f"chunk_spread needs two episodes of one task, got {E} episodes")
    diff = (chunks[valid] - chunks[nearest[valid]]).square().sum(1) / horizon
    return float(diff.mean())


__all__ = ["HAND", "StyledExpert", "chunk_spread"]
