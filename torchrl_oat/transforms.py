"""TorchRL transforms that make a tokenizer a TorchRL citizen.

- :class:`OATTokenize` — data path: appended to a demo replay buffer, it turns each sampled action chunk
  ``("vla_action", "chunk") [*B, H, D]`` into ids ``("vla_action", "tokens") [*B, K]``.
- :class:`OATDetokenize` — env path: ``env.append_transform(OATDetokenize(tokenizer))`` lets a policy that
  writes ids drive a continuous-control env. It decodes the ids to a chunk, clips it to the env's action
  bounds, casts it to the env's dtype and executes its first ``num_exec`` actions in the base env (it *is* a
  :class:`~torchrl.envs.transforms.MultiAction`). One outer step is one decision: its reward is the sum of
  the executed rewards, ``success`` is set if any executed step succeeded, and the episode's ``done`` /
  ``truncated`` if it ended inside the chunk (the rest of the chunk is then not executed).
  With ``reward="success"`` the decision's reward is instead its success (1.0 or 0.0), the sparse reward
  of token-space RL.

Transforms appended *after* these ones do not see a decision whose episode ended inside the chunk (TorchRL's
``MultiAction`` then skips the outer step), so whatever must hold for every decision is done here.

Examples:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from torchrl_oat.envs import make_env
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8)
    >>> env = make_env("metaworld", "box-close", seed=0).append_transform(OATDetokenize(tok, num_exec=4))
    >>> check_env_specs(env)
    >>> td = env.rollout(3)                       # random ids: 3 decisions, 12 simulator steps
    >>> td["vla_action", "tokens"].shape, td["next", "vla_action", "chunk"].shape
    (torch.Size([3, 32]), torch.Size([3, 8, 4]))
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import MultiAction, Transform

from torchrl_oat import keys
from torchrl_oat.tokenizers.base import ChunkTokenizer, load_tokenizer

REWARDS = ("sum", "success")
EXEC_KEY = ("vla_action", "executed")
"""Where the executed part of the decoded chunk ``[*B, n, D]`` is handed to ``MultiAction`` (internal)."""


class OATTokenize(Transform):
    """Encode action chunks to ids on the data path (replay buffers), under ``no_grad``.

    Args:
        tokenizer: a :class:`~torchrl_oat.tokenizers.base.ChunkTokenizer`.
        in_key: the raw chunk ``[*B, H, D]`` (default ``("vla_action", "chunk")``).
        out_key: where the ids ``[*B, K]`` go (default ``("vla_action", "tokens")``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_oat.normalize import ActionNormalizer
        >>> from torchrl_oat.tokenizers import BinTokenizer
        >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(2), torch.ones(2)), horizon=4)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=3, transform=OATTokenize(tok))
        >>> _ = rb.extend(TensorDict({("vla_action", "chunk"): torch.zeros(10, 4, 2)}, [10]))
        >>> rb.sample()["vla_action", "tokens"].shape
        torch.Size([3, 8])
    """

    def __init__(self, tokenizer: ChunkTokenizer, *, in_key=keys.ACTION_CHUNK_KEY, out_key=keys.ACTION_TOKENS_KEY):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.tokenizer = tokenizer

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            tensordict.set(self.out_keys[0], self.tokenizer.encode(tensordict.get(self.in_keys[0])))
        return tensordict

    forward = _call

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """On an env whose observations hold the chunk, declare the ids ``[*B, K]`` (long; ``PAD`` allowed
        after a variable-length sequence's end)."""
        if self.in_keys[0] in observation_spec.keys(True):
            shape = observation_spec[self.in_keys[0]].shape[:-2] + (self.tokenizer.num_tokens,)
            low = keys.PAD if self.tokenizer.variable_length else 0
            observation_spec[self.out_keys[0]] = Bounded(low, self.tokenizer.vocab_size - 1, shape=shape,
                                                         dtype=torch.long, device=observation_spec.device)
        return observation_spec


class ExecuteChunk(MultiAction):
    """Execute the first ``num_exec`` actions of a raw chunk ``[*B, H, D]`` in the base env, as one decision.

    The env path of continuous chunk policies (``--tokenizer none``) and the base of :class:`OATDetokenize`.
    The chunk is clipped to the env's action bounds and cast to its dtype; one outer step is one decision:
    its reward is the sum of the executed rewards, ``success`` is set if any executed step succeeded, and the
    episode's ``done`` / ``truncated`` if it ended inside the chunk (the rest is then not executed).

    Args:
        horizon: ``H``, actions per chunk.
        action_dim: ``D``.
        num_exec: ``n``, the executed actions per decision (1 ≤ n ≤ H; the paper: 16 of 32).
        reward: ``"sum"`` (the executed rewards summed) or ``"success"`` (1.0 if the decision succeeded, else
            0.0: the sparse RL reward; needs an env with ``success``).
        chunk_key: where the policy writes the raw chunk.
        action_key: the base env's action key.

    Append it to a single env; batch with ``SerialEnv`` / ``ParallelEnv`` over such envs.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_oat.envs import make_env
        >>> env = make_env("metaworld", "box-close", seed=0).append_transform(ExecuteChunk(8, 4, num_exec=4))
        >>> check_env_specs(env)
        >>> td = env.rollout(2)                     # 2 decisions of 4 simulator steps each
        >>> td["vla_action", "chunk"].shape, env.base_env.step_count
        (torch.Size([2, 8, 4]), 8)
    """

    def __init__(self, horizon: int, action_dim: int, *, num_exec: int = 16, reward: str = "sum",
                 chunk_key=keys.ACTION_CHUNK_KEY, action_key=keys.ACTION):
        if not 1 <= num_exec <= horizon:
            raise ValueError(f"num_exec must be in [1, H={horizon}], got {num_exec}")
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
        self.reward = reward
        # stack_rewards / stack_observations keep MultiAction's per-step records (self.rewards, self.obs),
        # which _step folds into one decision; the outer specs are left unstacked
        super().__init__(dim=1, stack_rewards=True, stack_observations=True, action_key=action_key,
                         chunk_key=EXEC_KEY)
        self.horizon, self.action_dim, self.num_exec, self.input_key = horizon, action_dim, num_exec, chunk_key
        self.report_key = None
        """Where the executed chunk ``[*B, H, D]`` is reported in ``next`` (``None``: not reported)."""
        self._chunk: torch.Tensor | None = None

    def _policy_action_spec(self):
        """The spec of what the policy writes at ``input_key``."""
        return Unbounded((self.horizon, self.action_dim), dtype=torch.float32)

    def _raw_chunk(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The raw chunk ``[*B, H, D]`` to execute, read from what the policy wrote."""
        chunk = tensordict.get(self.input_key, None)
        if chunk is None:
            raise KeyError(f"{type(self).__name__} expected a chunk at {self.input_key!r} before env.step")
        if chunk.shape[-2:] != (self.horizon, self.action_dim) or not torch.isfinite(chunk).all():
            raise ValueError(f"the chunk at {self.input_key!r} must be finite [*B, {self.horizon}, "
                             f"{self.action_dim}], got {tuple(chunk.shape)}")
        return chunk

    # -- specs ---------------------------------------------------------------------------------------
    def _base_action_spec(self):
        return self.parent.full_action_spec[self.in_keys_inv[0]]

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action = input_spec["full_action_spec"][self.in_keys_inv[0]]
        if action.shape[-1] != self.action_dim:
            raise ValueError(f"the chunk's action dim is {self.action_dim}, the env's action "
                             f"{tuple(action.shape)}: they must match")
        if input_spec.ndim:
            raise ValueError(f"append {type(self).__name__} to a single env, then batch with SerialEnv/ParallelEnv")
        input_spec = super().transform_input_spec(input_spec)
        actions = input_spec["full_action_spec"]
        del actions[EXEC_KEY]
        actions[self.input_key] = self._policy_action_spec()
        return input_spec

    def _transform_reward_spec(self, reward_spec, ndim):
        return reward_spec  # one summed reward per decision

    def _transform_observation_spec(self, observation_spec, ndim):
        if self.report_key is not None:
            dtype = self.parent.full_action_spec[self.in_keys_inv[0]].dtype if self.parent is not None else None
            observation_spec[self.report_key] = Unbounded((self.horizon, self.action_dim),
                                                          dtype=dtype or torch.float32)
        return observation_spec

    # -- env path ------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self.report_key is not None:
            spec = self._base_action_spec()
            tensordict_reset.set(self.report_key, torch.zeros(*tensordict_reset.batch_size, self.horizon,
                                                              self.action_dim, dtype=spec.dtype))
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        spec = self._base_action_spec()
        with torch.no_grad():
            chunk = self._raw_chunk(tensordict)
        low, high = spec.space.low.to(chunk), spec.space.high.to(chunk)
        self._chunk = torch.maximum(torch.minimum(chunk, high), low).to(spec.dtype)
        tensordict.set(EXEC_KEY, self._chunk[..., : self.num_exec, :])
        return super()._inv_call(tensordict)

    def _step(self, tensordict: TensorDictBase | None, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Fold the executed steps into one decision.

        Called once per decision: with the outer step's ``next`` when the chunk ran to its end, or (by
        ``MultiAction``, ``tensordict=None``) with the root state when the episode ended inside the chunk —
        the env then copies that state into ``next``.
        """
        reward_key = self.parent.reward_keys[0]
        done_inside = tensordict is None
        executed = [r.get(reward_key) for r in self.rewards]
        reward = torch.stack(executed).sum(0) if executed else None
        if not done_inside:
            last = next_tensordict.get(reward_key)
            reward = last if reward is None else reward + last
        if reward is not None:
            next_tensordict.set(reward_key, reward)
        if keys.SUCCESS in self.parent.observation_keys:
            success = [o.get(keys.SUCCESS) for o in self.obs]
            if not done_inside:
                success.append(next_tensordict.get(keys.SUCCESS))
            if success:
                next_tensordict.set(keys.SUCCESS, torch.stack(success).any(0))
        if self.reward == "success":
            if keys.SUCCESS not in self.parent.observation_keys:
                raise KeyError(f'reward="success" needs an env that reports {keys.SUCCESS!r}')
            next_tensordict.set(reward_key, next_tensordict.get(keys.SUCCESS).to(torch.float32))
        if self._chunk is not None and self.report_key is not None:
            next_tensordict.set(self.report_key, self._chunk)
        return next_tensordict


class OATDetokenize(ExecuteChunk):
    """Decode ids to a chunk and execute its first ``num_exec`` actions in the base env.

    Args:
        tokenizer: a :class:`~torchrl_oat.tokenizers.base.ChunkTokenizer` whose ``action_dim`` matches the env.
        num_exec: ``n``, the executed actions per decision (1 ≤ n ≤ H; the paper: 16 of 32).
        num_tokens: ``k``, the ids per decision the action spec declares (default ``K``; 1 ≤ k ≤ K for
            prefix-decodable tokenizers). Unbatched envs decode any valid ``k``; batched envs need the spec's.
        reward: ``"sum"`` or ``"success"`` (see :class:`ExecuteChunk`).
        tokens_key: where the policy writes the ids ``[*B, k]``.
        chunk_key: where the decoded chunk ``[*B, H, D]`` (raw units, clipped) is reported, in ``next``.
        action_key: the base env's action key.

    Append it to a single env; batch with ``SerialEnv`` / ``ParallelEnv`` over such envs.
    """

    def __init__(self, tokenizer: ChunkTokenizer, *, num_exec: int = 16, num_tokens: int | None = None,
                 reward: str = "sum", tokens_key=keys.ACTION_TOKENS_KEY, chunk_key=keys.ACTION_CHUNK_KEY,
                 action_key=keys.ACTION):
        super().__init__(tokenizer.horizon, tokenizer.action_dim, num_exec=num_exec, reward=reward,
                         chunk_key=tokens_key, action_key=action_key)
        num_tokens = tokenizer.num_tokens if num_tokens is None else num_tokens
        if num_tokens > tokenizer.num_tokens:
            raise ValueError(f"num_tokens={num_tokens} exceeds the tokenizer's K={tokenizer.num_tokens}")
        if num_tokens not in tokenizer.prefix_lengths:
            raise ValueError(f"num_tokens={num_tokens}: {tokenizer.kind} takes "
                             f"{' or '.join(map(str, tokenizer.prefix_lengths))} ids")
        self.tokenizer, self.tokens_key, self.chunk_key, self.num_tokens = tokenizer, tokens_key, chunk_key, num_tokens
        self.report_key = chunk_key

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, **kwargs) -> OATDetokenize:
        """Build the transform around a tokenizer saved with ``ChunkTokenizer.save``."""
        return cls(load_tokenizer(path), **kwargs)

    @property
    def decode_failures(self) -> int:
        """Sequences that failed to decode (FAST; the robot held still for those chunks). 0 for the others."""
        return getattr(self.tokenizer, "failures", 0)

    def _policy_action_spec(self):
        return Categorical(self.tokenizer.vocab_size, shape=(self.num_tokens,), dtype=torch.long)

    def _raw_chunk(self, tensordict: TensorDictBase) -> torch.Tensor:
        ids = tensordict.get(self.tokens_key, None)
        if ids is None:
            raise KeyError(f"OATDetokenize expected ids at {self.tokens_key!r} before env.step")
        return self.tokenizer.decode(ids)  # [*B, H, D], raw units; ValueError on bad ids

