"""Token-space objectives: :class:`TokenBCLoss` (cross-entropy on the ids of demonstration chunks) and
:class:`TokenPPOLoss` (TorchRL's ``ClipPPOLoss`` on per-token log-probabilities, with an optional KL
penalty to a frozen reference policy) for GRPO and PPO in token space.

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
from torchrl.objectives import ClipPPOLoss, LossModule

from torchrl_oat import keys
from torchrl_oat.keys import PAD, TOKEN_LOG_PROB_KEY
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.token_dist import TokenDist, after_end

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


def code_kernel(codes: torch.Tensor, sigma: float) -> torch.Tensor:
    """Soft targets over a code lattice: row ``y`` of the result ``[V, V]`` is ``∝ exp(-|c_v - c_y|² / 2σ²)``
    over the ids ``v`` whose codes are ``codes [V, C]`` (each row sums to 1; the id itself weighs most).

    Examples:
        >>> k = code_kernel(torch.tensor([[0.0], [0.5], [1.0]]), sigma=0.5)
        >>> k.sum(1), k[0].argmax().item(), bool(k[0, 1] > k[0, 2])
        (tensor([1., 1., 1.]), 0, True)
    """
    if sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    dist2 = torch.cdist(codes.float(), codes.float()) ** 2
    return (-dist2 / (2 * sigma * sigma)).softmax(-1)


class TokenBCLoss(LossModule):
    """Behaviour cloning in token space: teacher-forced cross-entropy ``[BOS, t1 .. t_{K-1}] → t1 .. tK``.

    Args:
        actor_network: the :class:`~torchrl_oat.policy.TokenPolicy` to train.
        label_smoothing: passed to ``F.cross_entropy``.
        code_smoothing: ``(ε, kernel)``: the target of id ``y`` becomes ``(1 - ε) onehot(y) + ε kernel[y]`` —
            with ``kernel`` from :func:`code_kernel` over the tokenizer's codes, the mass goes to the ids whose
            codes (and so decoded chunks) lie near ``y``'s, so the policy learns which wrong ids are nearly
            right. ``None``: plain cross-entropy.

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

    def __init__(self, actor_network: TokenPolicy, *, label_smoothing: float = 0.0,
                 code_smoothing: tuple[float, torch.Tensor] | None = None):
        super().__init__()
        self.actor_network = actor_network
        self.label_smoothing = label_smoothing
        self.code_epsilon, kernel = code_smoothing if code_smoothing is not None else (0.0, None)
        if kernel is not None:
            vocab = actor_network.config["vocab_size"]
            if not 0.0 < self.code_epsilon <= 1.0:
                raise ValueError(f"code smoothing's epsilon must lie in (0, 1], got {self.code_epsilon}")
            if kernel.shape != (vocab, vocab):
                raise ValueError(f"the code kernel must be [V, V] = [{vocab}, {vocab}] (the tokenizer's ids), got "
                                 f"{list(kernel.shape)}")
            if actor_network.eos is not None:
                raise ValueError("code smoothing needs fixed-length ids (this policy ends sequences with an EOS)")
        self.register_buffer("code_kernel", kernel, persistent=False)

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
        if self.code_kernel is not None:  # the kernel's share of the target: E_{v ~ kernel[y]} [-log p(v)]
            logp = logits[valid].log_softmax(-1)
            soft = -(self.code_kernel[targets[valid]] * logp).sum(-1).mean()
            loss = (1 - self.code_epsilon) * loss + self.code_epsilon * soft
        accuracy = (logits.argmax(-1) == targets)[valid].float().mean()
        return TensorDict({"loss_token_ce": loss, "token_accuracy": accuracy.detach()}, [])


def token_kl(logits: torch.Tensor, ref_logits: torch.Tensor) -> torch.Tensor:
    """``KL(p || p_ref)`` per position, exact over the vocabulary: logits ``[*B, k, V]`` → ``[*B, k]``.

    Examples:
        >>> x = torch.randn(2, 3, 5)
        >>> token_kl(x, x).abs().max().item() < 1e-6, bool((token_kl(x, torch.zeros(2, 3, 5)) > 0).all())
        (True, True)
    """
    logp, ref = logits.log_softmax(-1), ref_logits.log_softmax(-1)
    return (logp.exp() * (logp - ref)).sum(-1)


class TokenPPOLoss(ClipPPOLoss):
    """TorchRL's ``ClipPPOLoss`` over a :class:`~torchrl_oat.policy.TokenPolicy`'s id sequences.

    Each decision's action is its id sequence ``("vla_action", "tokens") [*B, k]``; the ratio is taken per
    token against the per-token log-probabilities recorded while acting (``("vla_action", "token_log_prob")``)
    and the decision's advantage ``[*B, 1]`` is broadcast over its tokens. ``critic_network=None`` gives GRPO
    (advantages from :class:`~torchrl.objectives.llm.MCAdvantage`); with a critic it is PPO (advantages from
    ``loss.value_estimator``, e.g. GAE over decisions). The modules are used as they are (``functional=False``):
    the collector's policy is the one being trained.

    Args:
        actor_network: the policy.
        critic_network: a value operator writing ``state_value`` (``None``: critic-free).
        reference: a frozen policy (e.g. the BC policy) for the KL penalty; kept outside the module tree, so
            its weights are neither trained nor saved with the loss.
        kl_coef: weight of ``loss_kl = kl_coef * KL(policy || reference)``, the exact per-token KL of the
            temperature-scaled distributions before top-k truncation, averaged over tokens.
        **kwargs: ``ClipPPOLoss`` arguments (``clip_epsilon`` — a ``(low, high)`` pair clips asymmetrically —,
            ``entropy_bonus``, ``entropy_coeff``, ``critic_coeff``, ``normalize_advantage``...).

    Returns (``forward``): ``ClipPPOLoss``'s entries (``loss_objective``, ``clip_fraction``, ``mean_ratio``...;
    ``kl_approx`` over the tokens still inside the current top k), ``outside_top_k`` (the share of stored ids
    that left it: their ratio is 0 and they get no gradient) and, with a reference, ``loss_kl`` and ``kl_ref``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_oat.policy import TokenPolicy
        >>> policy = TokenPolicy(obs_dim=5, num_tasks=1, vocab_size=16, num_tokens=4, width=32, depth=1)
        >>> td = policy(TensorDict({"observation_history": torch.randn(6, 2, 5), "task": torch.ones(6, 1)}, [6]))
        >>> td["advantage"] = torch.randn(6, 1)
        >>> loss = TokenPPOLoss(policy, reference=policy, kl_coef=0.1)
        >>> out = loss(td)
        >>> round(out["mean_ratio"].item(), 4), abs(round(out["kl_ref"].item(), 4))  # before any update
        (1.0, 0.0)
    """

    def __init__(self, actor_network: TokenPolicy, critic_network=None, *, reference: TokenPolicy | None = None,
                 kl_coef: float = 0.0, **kwargs):
        kwargs.setdefault("entropy_bonus", False)
        super().__init__(actor_network, critic_network, functional=False, **kwargs)
        self.set_keys(action=keys.ACTION_TOKENS_KEY, sample_log_prob=TOKEN_LOG_PROB_KEY)
        if kl_coef < 0:
            raise ValueError(f"kl_coef must be >= 0, got {kl_coef}")
        if kl_coef > 0 and reference is None:
            raise ValueError("kl_coef > 0 needs a reference policy")
        self.kl_coef = kl_coef
        self._reference = (reference,)  # a tuple: not a submodule
        self._dist: TokenDist | None = None

    def _log_weight(self, tensordict, adv_shape):
        out = super()._log_weight(tensordict, adv_shape)
        self._dist = out[1]  # the current distribution, reused by the KL penalty
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = super().forward(tensordict)
        ids = tensordict.get(keys.ACTION_TOKENS_KEY)
        with torch.no_grad():  # a token that left the current top k has log-prob -inf (ratio 0, no gradient)
            log_prob = self._dist.log_prob(ids)
            inside = log_prob.isfinite()
            out.set("outside_top_k", 1.0 - inside.float().mean())
            prev = tensordict.get(self.tensor_keys.sample_log_prob)
            out.set("kl_approx", (prev - log_prob)[inside].mean())  # TorchRL's diagnostic, over finite tokens
        reference = self._reference[0]
        if reference is not None:
            with torch.no_grad():
                ref_logits = reference.teacher_forced(tensordict).float() / reference.temperature
            kl = token_kl(self._dist.raw_logits, ref_logits)  # [*B, k]
            valid = ~after_end(ids == PAD)  # positions up to the sequence's end
            kl = (kl * valid).sum() / valid.sum()
            out.set("loss_kl", self.kl_coef * kl)
            out.set("kl_ref", kl.detach())
        self._dist = None
        return out
