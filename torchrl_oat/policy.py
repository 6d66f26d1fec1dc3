"""``TokenPolicy``: an autoregressive actor that writes action-token ids for any :class:`ChunkTokenizer`.

An observation encoder (an MLP over each step of the history ``[To, O]`` together with the task one-hot)
gives ``To`` memory vectors; a GPT-style decoder over ``[BOS, t1 .. tK]`` (pre-LayerNorm, causal self-attention,
cross-attention to the memory, GELU feed-forward, an output head tied to the token embedding) predicts the
next id. At inference the ids are sampled one by one with a KV cache: the memory's keys and values are
projected once per decision and each new token only attends to the cached ones.

Block-wise autoregressive decoding (BAR, ``block_size = b > 1``, fixed-length tokenizers): the ids are
predicted ``b`` at a time. The input at position ``i`` is the id ``t_{i-b}`` (``BOS`` for the first block) and
the mask is block-causal, so the ``b`` positions of a block see every id of the earlier blocks and their own
position embeddings, and are sampled together in one forward pass; ``b = 1`` is the usual next-id model.

Vocabulary: the tokenizer's ``V`` ids, plus an end-of-sequence id ``EOS = V`` for variable-length
tokenizers (FAST), plus ``BOS``, which is an input only — the head never scores it, so it is never emitted.
A variable-length sequence ends at ``EOS``; the ids after it are written as the tokenizer's ``PAD`` (-1).
With ``position_vocab`` (fixed-length ids) each position has its own table of ``V`` rows, read as input and
scored by the tied head, and ``BOS`` is the last row after them.

Learned adaptive depth (``stop_lengths``): a :class:`~torchrl_oat.stop_head.StopHead` decides, at each allowed
prefix length, whether to stop there (a stopped row's later ids are ``PAD``); its log-probability is part of the
recorded per-token log-probabilities and of :meth:`TokenPolicy.get_dist`, so token-space RL trains when to stop
with the ids. :meth:`TokenPolicy.with_stop_head` adds one to a trained policy.

Under TorchRL's ``DETERMINISTIC`` / ``MODE`` exploration the policy takes the argmax; otherwise (``RANDOM``,
or nothing set) it samples from ``softmax(logits / temperature)`` restricted to the ``top_k`` best ids, as
the paper does (:class:`~torchrl_oat.top_k.TopKSampling`), each id by the inverse CDF of one uniform; a decision
draws its ``[k, B]`` uniforms first, so ``sample(..., compiled=True)`` (the decision as one compiled program,
:mod:`torchrl_oat.compiled`) writes the same ids as the eager loop for the same generator state.
:meth:`TokenPolicy.get_dist` gives the teacher-forced distribution over stored ids with the same temperature and
top-k, so its log-prob of sampled ids equals the one recorded at sampling.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
    >>> policy = TokenPolicy(obs_dim=5, num_tasks=2, vocab_size=1000, num_tokens=8, width=32, depth=1)
    >>> td = TensorDict({"observation_history": torch.randn(3, 2, 5), "task": torch.eye(2)[[0, 1, 1]]}, [3])
    >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
    ...     out = policy(td, num_tokens=2)
    >>> out["vla_action", "tokens"].shape, out["action_log_prob"].shape
    (torch.Size([3, 2]), torch.Size([3]))
    >>> torch.allclose(policy.get_dist(out).log_prob(out["vla_action", "tokens"]).sum(-1), out["action_log_prob"])
    True
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_oat import keys
from torchrl_oat.checkpoint import load_module, save_module
from torchrl_oat.compiled import Compiled
from torchrl_oat.config import make_config
from torchrl_oat.decoding import StopRule, decide_ids
from torchrl_oat.keys import DEPTH_KEY, LOG_PROB_KEY, PAD, TOKEN_LOG_PROB_KEY
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.obs_encoder import ObsEncoder
from torchrl_oat.policy_config import TokenPolicyConfig
from torchrl_oat.stop_head import StopHead
from torchrl_oat.token_dist import TokenDist
from torchrl_oat.top_k import TopKSampling
from torchrl_oat.transformer import Block, additive, block_causal_mask, ff_width, step_linear
from torchrl_oat.wrapper import Wrapper

FILE_FORMAT = "torchrl_oat.policy/2"
"""Version 2: the decoder is the package's :class:`~torchrl_oat.transformer.Block` (version 1 files do not load)."""


class TokenPolicy(TensorDictModuleBase):
    """Observation history → action-token ids, sampled autoregressively with a KV cache.

    Args:
        obs_dim: ``O``.
        num_tasks: ``T``, the size of the task one-hot.
        vocab_size: ``V`` of the tokenizer (ids ``0..V-1``).
        num_tokens: ``K``, the (maximum) ids per chunk.
        variable_length: the tokenizer's sequences end early (FAST): add ``EOS``, write ``PAD`` after it.
        obs_horizon: ``To``.
        obs_normalizer: min/max statistics of the observations (default: identity on [-1, 1]).
        config: a :class:`TokenPolicyConfig` (default: the CPU defaults).
        **fields: its fields to override (``width``, ``depth``, ``heads``, ``dropout``, ``temperature``,
            ``top_k``, ``block_size``).

    Shape:
        - in: ``observation_history [*B, To, O]``, ``task [*B, T]``.
        - out: ``("vla_action", "tokens") [*B, k]`` long, ``("vla_action", "token_log_prob") [*B, k]``,
          ``action_log_prob [*B]``; with a stop head also ``("vla_action", "depth") [*B]``, the ids each
          decision wrote.
    """

    def __init__(self, obs_dim: int, num_tasks: int, vocab_size: int, num_tokens: int, *,
                 variable_length: bool = False, obs_horizon: int = 2, obs_normalizer: ActionNormalizer | None = None,
                 config: TokenPolicyConfig | None = None, **fields):
        super().__init__()
        cfg = make_config(TokenPolicyConfig, config, fields, "TokenPolicy")
        width, depth, heads, dropout = cfg.width, cfg.depth, cfg.heads, cfg.dropout
        self.config = {"obs_dim": obs_dim, "num_tasks": num_tasks, "vocab_size": vocab_size,
                       "num_tokens": num_tokens, "variable_length": variable_length, "obs_horizon": obs_horizon,
                       **asdict(cfg)}
        """The sizes and :class:`TokenPolicyConfig`'s fields (saved with the weights)."""
        self.in_keys = [keys.OBS_HISTORY, keys.TASK]
        self.out_keys = [keys.ACTION_TOKENS_KEY, TOKEN_LOG_PROB_KEY, LOG_PROB_KEY]
        self.num_tokens, self.obs_horizon = num_tokens, obs_horizon
        self.block_size = cfg.block_size
        cfg.check(num_tokens, variable_length)
        self.eos = vocab_size if variable_length else None
        self.num_outputs = vocab_size + int(variable_length)  # ids the head scores
        self.tables = num_tokens if cfg.position_vocab else 1  # id tables: one per position, or one shared
        self.bos = self.tables * self.num_outputs  # input only, the last row
        self.sampling = TopKSampling(cfg.temperature, cfg.top_k, self.num_outputs)
        normalizer = obs_normalizer or ActionNormalizer(-torch.ones(obs_dim), torch.ones(obs_dim))
        self.encoder = ObsEncoder(normalizer, num_tasks, obs_horizon, width)
        self.embed = nn.Embedding(self.tables * self.num_outputs + 1, width)
        self.pos = nn.Parameter(torch.randn(num_tokens, width) * 0.02)  # [K, d]
        # the package's transformer block; the memory's cross keys/values come from memory_kv, and the tanh
        # GELU is cheaper at batch 1
        self.blocks = nn.ModuleList(Block(width, heads, ff_width(width), dropout, cross=True, context_proj=False,
                                          gelu="tanh") for _ in range(depth))
        self.memory_kv = nn.Linear(width, 2 * depth * width)  # every layer's cross keys/values in one matmul
        self.norm = nn.LayerNorm(width)
        nn.init.normal_(self.embed.weight, std=0.02)
        # [K, K] additive: causal, or block-causal for BAR
        self.register_buffer("causal", additive(block_causal_mask(num_tokens, cfg.block_size)), persistent=False)
        self.stop_lengths = cfg.stop_lengths
        self.stop_head = (StopHead(width, num_tokens, self.stop_lengths, cfg.stop_init, cfg.stop_reads)
                          if self.stop_lengths else None)
        if self.stop_head is not None:
            self.out_keys.append(DEPTH_KEY)

    @property
    def temperature(self) -> float:
        """Sampling temperature (of :attr:`sampling`)."""
        return self.sampling.temperature

    @property
    def top_k(self) -> int:
        """Ids sampling draws among (of :attr:`sampling`; 0: all)."""
        return self.sampling.top_k

    # -- pieces --------------------------------------------------------------------------------------
    def _memory(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys and values of every layer: 2 x ``[L, B, h, To, d/h]``."""
        return self.memory_of(*self._observations(td))

    def _observations(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The checked observation history ``[B, To, O]`` and task ``[B, T]`` of ``td``, batch flattened."""
        obs, task = td.get(keys.OBS_HISTORY), td.get(keys.TASK)
        if obs.shape[-2:] != (self.obs_horizon, self.config["obs_dim"]):
            raise ValueError(f"{keys.OBS_HISTORY} must be [*B, To={self.obs_horizon}, O={self.config['obs_dim']}], "
                             f"got {tuple(obs.shape)}")
        return obs.reshape(-1, *obs.shape[-2:]), task.reshape(-1, task.shape[-1])

    def memory_of(self, obs: torch.Tensor, task: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_memory` of ``obs [B, To, O]`` and ``task [B, T]``."""
        memory = self.encoder(obs, task)  # [B, To, d]
        B, M, d = memory.shape
        h = self.blocks[0].heads
        kv = self.memory_kv(memory).view(B, M, 2, len(self.blocks), h, d // h)
        return kv.permute(2, 3, 0, 4, 1, 5).unbind(0)  # 2 x [L, B, h, To, d/h]

    def heads(self) -> torch.Tensor:
        """The output head ``[P, V_out, d]``, tied to the token embedding: one table per position (``P = K``) with
        ``position_vocab``, else ``P = 1`` shared by all."""
        return self.embed.weight[: self.tables * self.num_outputs].view(self.tables, self.num_outputs, -1)

    def output_logits(self, x: torch.Tensor, heads: torch.Tensor | None = None, start: int = 0) -> torch.Tensor:
        """Final hidden states ``[B, n, d]`` at positions ``start .. start + n - 1`` → raw logits ``[B, n, V_out]``
        (``heads``: :meth:`heads`, if gathered already)."""
        heads = self.heads() if heads is None else heads
        x = self.norm(x)
        if heads.shape[0] == 1 or x.shape[-2] == 1:
            return step_linear(x, heads[min(start, heads.shape[0] - 1)])
        return torch.einsum("...nd,nvd->...nv", x, heads[start : start + x.shape[-2]])

    def rows(self, ids: torch.Tensor, start: int = 0) -> torch.Tensor:
        """Ids ``[B, m]`` at positions ``start .. start + m - 1`` → their rows of the token embedding."""
        if self.tables == 1:
            return ids
        return ids + self.num_outputs * torch.arange(start, start + ids.shape[-1], device=ids.device)

    def decoder_inputs(self, ids: torch.Tensor) -> torch.Tensor:
        """Stored ids ``[B, k]`` → the embedding rows of the decoder inputs ``[BOS x b, t1 .. t_{k-b}]`` ``[B, k]``
        (PAD read as EOS)."""
        ids = self.rows(torch.where(ids == PAD, self.eos if self.eos is not None else 0, ids))
        b = min(self.block_size, ids.shape[1])
        return torch.cat([torch.full_like(ids[:, :b], self.bos), ids[:, : ids.shape[1] - b]], dim=1)

    def _hidden(self, td: TensorDictBase, ids: torch.Tensor | None = None) -> torch.Tensor:
        """The decoder's final states ``[*B, k, d]`` (before the output norm), teacher-forced on the stored ids."""
        ids = td.get(keys.ACTION_TOKENS_KEY) if ids is None else ids
        batch, k = ids.shape[:-1], ids.shape[-1]
        if not 1 <= k <= self.num_tokens:
            raise ValueError(f"the policy scores 1 to {self.num_tokens} ids per chunk, got {k}")
        mk, mv = self._memory(td)
        x = self.embed(self.decoder_inputs(ids.reshape(-1, k))) + self.pos[:k]  # [B, k, d]
        for i, block in enumerate(self.blocks):
            x = block(x, mask=self.causal[:k, :k], context_kv=(mk[i], mv[i]))
        return x.reshape(*batch, k, -1)

    def teacher_forced(self, td: TensorDictBase, ids: torch.Tensor | None = None) -> torch.Tensor:
        """Raw logits ``[*B, k, V_out]`` (no temperature, no top-k: what BC trains) for the ids at
        ``("vla_action", "tokens")`` (or ``ids``), each position conditioned on the ids before it."""
        return self.output_logits(self._hidden(td, ids))

    def logits(self, td: TensorDictBase, ids: torch.Tensor | None = None) -> torch.Tensor:
        """Teacher-forced logits as sampling sees them: temperature-scaled, ``-inf`` outside the top k."""
        return self.sampling.mask(self.sampling.scale(self.teacher_forced(td, ids)))

    def get_dist(self, td: TensorDictBase) -> TokenDist:
        """The teacher-forced distribution over the stored ids (one categorical per position, fp32), with the
        untruncated logits of the ids at ``raw_logits``. With a stop head each position's categorical has one
        more category, STOP (index ``V_out``), which a row's first ``PAD`` is scored as."""
        x = self._hidden(td)
        raw = self.sampling.scale(self.output_logits(x).float())
        if self.stop_head is None:
            return TokenDist(self.sampling.mask(raw), self.eos, raw_logits=raw)
        ids = td.get(keys.ACTION_TOKENS_KEY)
        s = self.stop_head.position_logits(self.norm(x), self.embed(self.rows(ids.clamp_min(0))))
        joint = self.stop_head.joint(self.sampling.mask(raw), s)
        return TokenDist(joint, self.num_outputs, raw_logits=raw)

    # -- sampling ------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, td: TensorDictBase, num_tokens: int | None = None, *, greedy: bool | None = None,
               use_cache: bool = True, stop: StopRule | None = None, greedy_after: int | None = None,
               compiled: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample ``k`` ids per observation: (ids ``[B, k]``, per-token log-probs ``[B, k]``), batch flattened.

        Args:
            td: holds ``observation_history`` and ``task``.
            num_tokens: ``k`` (default ``K``).
            greedy: argmax instead of sampling (default: from TorchRL's exploration type).
            use_cache: the KV-cached loop (``False`` recomputes the whole prefix at each step; same ids).
            stop: adaptive depth: called at every block boundary ``0 < i < k`` as ``stop(i, ids[:, :i], logp)``,
                it returns the rows that end at ``i`` ids ``[B]`` (or ``None``: none); ``logp`` is the
                log-probabilities ``[B, n, V']`` over what sampling draws from (temperature, top-k support) of the
                next block (computing them is the next forward pass, spent even where every row stops), or with
                ``stop.reads == "drawn"`` of the block just drawn, ids ``i - n .. i - 1`` (no pass is spent on a
                block no row draws). An ended row's later ids are ``PAD`` with log-prob 0, and the loop ends when
                every row has. Not with a stop head, which decides itself.
            greedy_after: coarse-to-fine decoding: ids ``0 .. m-1`` are drawn, every later one is the argmax
                (``m = greedy_after``; ``None``: all drawn). For an ordered tokenizer the first ids choose the
                chunk's mode and the later ones only refine it, so their sampling noise is pure error.
            compiled: run the decision as one compiled program (:meth:`compiled_decision`; fixed-length ids with
                the cache, no ``stop`` and no stop head — else ``ValueError``). The same ids as eager for the same
                generator state: every draw reads one uniform of a ``[k, B]`` tensor drawn first.
        """
        k = self.num_tokens if num_tokens is None else num_tokens
        if not 1 <= k <= self.num_tokens:
            raise ValueError(f"num_tokens must be in [1, {self.num_tokens}], got {k}")
        if greedy is None:
            greedy = exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE)
        self._check_greedy_after(greedy_after)
        if stop is not None and self.stop_head is not None:
            raise ValueError("this policy has a learned stop head: it decides its own depth, not a depth rule")
        obs, task = self._observations(td)
        # every draw's uniform at once, id by id ([k, B] filled in order, so a shorter prefix reads the same ones):
        # the same generator state gives the same ids eagerly and compiled
        uniforms = None if greedy else torch.rand(k, obs.shape[0], device=obs.device).T
        if compiled:
            self._check_compilable(use_cache, stop)
            return self.compiled_decision(obs, task, uniforms, k, greedy_after)
        return self._decide(obs, task, uniforms, k, greedy_after, use_cache, stop)

    def _check_compilable(self, use_cache: bool, stop: StopRule | None) -> None:
        why = ("use_cache=False" if not use_cache else "a depth rule" if stop is not None
               else "a stop head" if self.stop_head is not None
               else "variable-length ids (EOS)" if self.eos is not None else None)
        if why:
            raise ValueError(f"the compiled decision writes fixed-length ids with the KV cache; not with {why}")

    _decide = decide_ids
    """The decision loop on tensors (:func:`~torchrl_oat.decoding.decide_ids`)."""

    compiled_decision = Compiled(decide_ids, "the token policy's decision")
    """:attr:`_decide` (with the cache, no stop rule) as one program compiled by Inductor at its first call for
    each ``k``, batch size and decoding (:class:`~torchrl_oat.compiled.Compiled`; eager where compiling fails)."""

    def forward(self, tensordict: TensorDictBase, num_tokens: int | None = None,
                greedy_after: int | None = None, compiled: bool = False) -> TensorDictBase:
        """Write ids, per-token log-probs and their sum for the observations in ``tensordict``.

        ``num_tokens``: the prefix ``k`` (default all ``K``); ``greedy_after``, ``compiled``: see :meth:`sample`;
        :meth:`with_prefix` gives a module that always uses them, for an env rollout or a collector.
        """
        batch = tensordict.batch_size
        ids, logps = self.sample(tensordict, num_tokens, greedy_after=greedy_after, compiled=compiled)
        tensordict.set(keys.ACTION_TOKENS_KEY, ids.reshape(*batch, -1))
        tensordict.set(TOKEN_LOG_PROB_KEY, logps.reshape(*batch, -1))
        tensordict.set(LOG_PROB_KEY, logps.sum(-1).reshape(batch))
        if self.stop_head is not None:
            tensordict.set(DEPTH_KEY, (ids != PAD).sum(-1).reshape(batch))
        return tensordict

    def with_stop_head(self, lengths: Sequence[int], init: float = 0.05, reads: str = "drawn") -> TokenPolicy:
        """A copy of this policy with a fresh stop head at ``lengths`` reading ``reads`` (see
        :class:`TokenPolicyConfig`'s ``stop_lengths`` and ``stop_reads``; ``"drawn"`` by default: a decision that
        stops after ``i`` ids then runs ``i`` passes): the same weights, stopping with probability ``init`` at each
        of them until trained (``init = 0``: never, the ids this policy writes)."""
        if self.stop_head is not None:
            raise ValueError(f"this policy has a stop head already (at {list(self.stop_lengths)})")
        policy = type(self)(**{**self.config, "stop_lengths": tuple(lengths), "stop_init": init,
                               "stop_reads": reads})
        missing, unexpected = policy.load_state_dict(self.state_dict(), strict=False)
        if unexpected or set(missing) != {"stop_head.weight", "stop_head.bias"}:
            raise RuntimeError(f"with_stop_head: unexpected state mismatch (missing {missing}, extra {unexpected})")
        return policy.to(self.pos.device).train(self.training)

    def with_prefix(self, prefix: int | None, greedy_after: int | None = None, compiled: bool = False) -> PrefixActor:
        """This policy deciding with ``prefix`` ids (``None``: all ``K``), the ids after the first
        ``greedy_after`` taken by argmax, as one compiled program if ``compiled`` (:meth:`sample`); the policy
        itself is not changed."""
        if prefix is not None and not 1 <= prefix <= self.num_tokens:
            raise ValueError(f"num_tokens must be in [1, {self.num_tokens}], got {prefix}")
        self._check_greedy_after(greedy_after)
        if compiled:
            self._check_compilable(True, None)
        return PrefixActor(self, prefix, greedy_after, compiled)

    def _check_greedy_after(self, greedy_after: int | None) -> None:
        if greedy_after is not None and not 0 <= greedy_after <= self.num_tokens:
            raise ValueError(f"greedy_after must be in [0, {self.num_tokens}] or None, got {greedy_after}")

    # -- persistence ---------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write config + weights (with the observation statistics) to one file, atomically."""
        save_module(self, path, FILE_FORMAT)

    @classmethod
    def load(cls, path: str | os.PathLike) -> TokenPolicy:
        """Restore a policy written by :meth:`save`."""
        return load_module(cls, path, FILE_FORMAT)


class PrefixActor(Wrapper):
    """A :class:`TokenPolicy` deciding with a fixed prefix ``k`` (and, with ``greedy_after``, argmax ids after
    the first so many; with ``compiled``, as one compiled program; shares the policy's weights, changes nothing;
    attributes fall through to the policy)."""

    def __init__(self, policy: TokenPolicy, prefix: int | None, greedy_after: int | None = None,
                 compiled: bool = False):
        super().__init__(policy)
        self.prefix, self.greedy_after, self.compiled = prefix, greedy_after, compiled

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.module(tensordict, num_tokens=self.prefix, greedy_after=self.greedy_after,
                           compiled=self.compiled)
