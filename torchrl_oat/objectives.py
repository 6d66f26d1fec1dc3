"""Token-space objectives: :class:`TokenBCLoss`, cross-entropy on the ids of demonstration chunks.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_oat.policy import TokenPolicy
    >>> policy = TokenPolicy(obs_dim=5, num_tasks=2, vocab_size=16, num_tokens=4, width=32, depth=1)
    >>> batch = TensorDict({"observation_history": torch.randn(8, 2, 5), "task": torch.eye(2)[[0, 1] * 4],
    ...                     ("vla_action", "tokens"): torch.randint(0, 16, (8, 4))}, [8])
    >>> loss = TokenBCLoss(policy)
    >>> out = loss(batch)
    >>> sorted(out.keys()), bool(out["loss_token_ce"] > 0)
    (['loss_token_ce', 'token_accuracy'], True)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_oat import keys
from torchrl_oat.policy import PAD, TokenPolicy, after_end

IGNORE = -100
"""Target id that ``F.cross_entropy`` skips (positions after a variable-length sequence's end)."""


def token_targets(ids: torch.Tensor, eos: int | None) -> torch.Tensor:
    """Stored ids ``[*B, k]`` → CE targets: the first ``PAD`` becomes ``EOS``, later ones are ignored.

    Examples:
        >>> token_targets(torch.tensor([[3, 4, -1, -1]]), eos=9)
        tensor([[   3,    4,    9, -100]])
    """
    pad = ids == PAD
    if not pad.any():
        return ids
    if eos is None:
        raise ValueError("ids hold PAD (-1) but the policy has no EOS: build it with variable_length=True")
    return torch.where(after_end(pad), IGNORE, torch.where(pad, eos, ids))


class TokenBCLoss(LossModule):
    """Behaviour cloning in token space: teacher-forced cross-entropy ``[BOS, t1 .. t_{K-1}] → t1 .. tK``.

    Args:
        actor_network: the :class:`~torchrl_oat.policy.TokenPolicy` to train.
        label_smoothing: passed to ``F.cross_entropy``.

    Returns (``forward``): ``loss_token_ce`` (mean over the non-ignored positions) and ``token_accuracy``
    (share of positions whose argmax is the target, detached).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``loss.set_keys(tokens=...)``).

        Attributes:
            tokens: the demonstration ids ``[*B, K]`` (``OATTokenize``'s output).
        """

        tokens: NestedKey = keys.ACTION_TOKENS_KEY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_token_ce", "token_accuracy"]

    def __init__(self, actor_network: TokenPolicy, *, label_smoothing: float = 0.0):
        super().__init__()
        self.actor_network = actor_network
        self.label_smoothing = label_smoothing

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.tokens, *self.actor_network.in_keys]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        ids = tensordict.get(self.tensor_keys.tokens)
        targets = token_targets(ids, self.actor_network.eos).reshape(-1)
        logits = self.actor_network.teacher_forced(tensordict, ids)
        logits = logits.reshape(-1, logits.shape[-1]).float()
        loss = F.cross_entropy(logits, targets, ignore_index=IGNORE, label_smoothing=self.label_smoothing)
        valid = targets != IGNORE
        accuracy = (logits.argmax(-1) == targets)[valid].float().mean()
        return TensorDict({"loss_token_ce": loss, "token_accuracy": accuracy.detach()}, [])
