"""``TopKSampling``: temperature and top-k, the distribution a token policy samples its ids from.

The policy's raw logits ``[..., V]`` are divided by the temperature, and only the ``top_k`` best ids keep their
mass (``top_k = 0`` or ``>= V``: the whole vocabulary). Sampling draws from the log-softmax over that support;
the teacher-forced distribution is the same logits with ``-inf`` outside it, so the two give sampled ids the
same log-probability.

Examples:
    >>> import torch
    >>> s = TopKSampling(temperature=1.0, top_k=2, vocab_size=4)
    >>> logits = torch.tensor([[0.0, 3.0, 1.0, 2.0]])
    >>> logp, index = s.support(logits)
    >>> index.tolist(), s.pick(logp, index, greedy=True)[0].tolist()
    ([[1, 3]], [1])
    >>> s.mask(logits).isinf().tolist()
    [[True, False, True, False]]
    >>> torch.allclose(s.mask(logits).log_softmax(-1)[0, [1, 3]], logp[0])
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

SAMPLER = "inverse-cdf"
"""How sampled ids are drawn from their uniforms (recorded with evaluations: draws for the same seed differ between
samplers; earlier releases used ``torch.multinomial``)."""


@dataclass(frozen=True)
class TopKSampling:
    """Temperature-scaled, top-k truncated categorical over ``vocab_size`` ids.

    Args:
        temperature: divides the logits (> 0).
        top_k: ids that keep their mass (0: all).
        vocab_size: ``V``, the ids the logits score.
    """

    temperature: float
    top_k: int
    vocab_size: int

    def scale(self, logits: torch.Tensor) -> torch.Tensor:
        """``logits / temperature`` (the same tensor at temperature 1)."""
        return logits if self.temperature == 1.0 else logits / self.temperature

    def truncate(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The ``top_k`` best logits ``[..., V']`` and their ids (``None``: the whole vocabulary, ``V' = V``)."""
        if 0 < self.top_k < self.vocab_size:
            return logits.topk(self.top_k, dim=-1)
        return logits, None

    def mask(self, logits: torch.Tensor) -> torch.Tensor:
        """Scaled logits ``[..., V]`` with ``-inf`` outside the top k (what the teacher-forced distribution scores)."""
        values, index = self.truncate(logits)
        if index is None:
            return logits
        return torch.full_like(logits, float("-inf")).scatter(-1, index, values)

    def support(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Scaled logits ``[..., V]`` → log-probabilities over the top-k support ``[..., V']`` (fp32) and the
        support's ids (``None``: the whole vocabulary)."""
        values, index = self.truncate(logits.float())
        return values.log_softmax(-1), index

    @staticmethod
    def pick(logp: torch.Tensor, index: torch.Tensor | None, greedy: bool,
             uniform: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probabilities over the support ``[..., V']`` → (ids ``[...]``, their log-probabilities ``[...]``):
        the argmax if ``greedy``, else one draw by the inverse CDF of ``uniform [...]`` (one number in [0, 1) per
        draw; default fresh ``torch.rand``). A decision draws its uniforms at once, so the same generator state
        gives the same ids whether its steps run eagerly or compiled (:mod:`torchrl_oat.compiled`).

        Examples:
            >>> logp = torch.tensor([0.25, 0.5, 0.25]).log()
            >>> TopKSampling.pick(logp, None, False, torch.tensor(0.3))[0].item()  # 0.25 <= 0.3 < 0.75
            1
        """
        if greedy:
            choice = logp.argmax(-1, keepdim=True)
        else:
            if uniform is None:
                uniform = torch.rand(logp.shape[:-1], device=logp.device)
            cdf = logp.exp().cumsum(-1)  # [..., V']; its last entry may round below a uniform: clamp
            choice = (cdf <= uniform[..., None]).sum(-1, keepdim=True).clamp_max(logp.shape[-1] - 1)
        ids = choice if index is None else index.gather(-1, choice)
        return ids.squeeze(-1), logp.gather(-1, choice).squeeze(-1)
