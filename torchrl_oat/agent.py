"""A trained agent as one thing: its policy, its tokenizer (if any), and what an env needs to serve it.

:class:`TokenAgent` holds a tokenizer and the :class:`~torchrl_oat.policy.TokenPolicy` that writes its ids;
:class:`ChunkAgent` holds the continuous baseline (a :class:`~torchrl_oat.chunk_policy.ChunkPolicy` writing
raw chunks). Both carry the suite and task set they were trained for, the actions executed per decision and
the observation history, and behind one protocol:

- ``actor(prefix=k)``: a TensorDict module that decides with ``k`` ids (changes nothing in the agent);
  ``actor(depth=rule)`` decides how many per decision (:mod:`torchrl_oat.depth`); ``actor(k, greedy_after=m)``
  draws the first ``m`` ids and takes the argmax after them (coarse-to-fine decoding); ``actor(k, compiled=True)``
  runs each decision as one compiled program (:mod:`torchrl_oat.compiled`; the same ids);
- ``env_transform(...)``: the transform to append to an env (ids → chunk → executed actions);
- ``make_env(task, ...)``: a ready env for one task (observation history, the transform);
- ``chunk(decision, compiled=False)``: the chunk a decision stands for (ids decoded, or the raw chunk);
- ``bc_loss()``, ``horizon``, ``action_dim``, ``obs_horizon``, ``suite``, ``tasks``, ``num_exec``;
- ``save(path)`` / :func:`load_agent`: one file.

Two lengths are named apart: ``num_tokens`` (``K``, the tokenizer's capacity) and ``prefix`` (``k``, what a
decision uses; ``None`` means all ``K``).

Examples:
    >>> import tempfile, pathlib, torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.policy import TokenPolicy
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=32)
    >>> policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
    ...                      width=16, depth=1)
    >>> agent = TokenAgent(tok, policy, suite="metaworld", tasks=["coffee-pull-v3"], num_exec=8)
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "agent.pt"
    >>> agent.save(path)
    >>> env = load_agent(path).make_env("coffee-pull", seed=0)
    >>> env.rollout(2, agent.actor())["next", "reward"].shape
    torch.Size([2, 1])
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import partial
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, Transform

from torchrl_oat import keys
from torchrl_oat.checkpoint import module_from_payload, module_payload, read_payload, write_atomic
from torchrl_oat.chunk_policy import FILE_FORMAT as CHUNK_POLICY_FORMAT
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.device import module_device
from torchrl_oat.policy import FILE_FORMAT as TOKEN_POLICY_FORMAT
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers.base import ChunkTokenizer

FILE_FORMAT = "torchrl_oat.agent/1"
OLD_FILES = ("tokenizer.pt", "policy.pt")


class Agent:
    """What :class:`TokenAgent` and :class:`ChunkAgent` share: the env contract and the file."""

    tokenizer: ChunkTokenizer | None = None

    def __init__(self, policy: TokenPolicy | ChunkPolicy, *, suite: str, tasks: Sequence[str], num_exec: int,
                 meta: dict[str, Any] | None = None):
        from torchrl_oat.envs import resolve_tasks

        self.policy, self.suite, self.tasks = policy, suite, resolve_tasks(suite, list(tasks))
        self.meta = dict(meta or {})
        """Provenance saved with the agent (bc_oat writes its run config: seed, demos, budgets)."""
        if not 1 <= num_exec <= self.horizon:
            raise ValueError(f"num_exec must lie in [1, {self.horizon}] (the chunk length), got {num_exec}")
        self.num_exec = num_exec
        if policy.config["num_tasks"] != len(self.tasks):
            raise ValueError(f"the policy's task one-hot has {policy.config['num_tasks']} entries, but the agent "
                             f"has {len(self.tasks)} tasks {self.tasks}")

    @property
    def obs_horizon(self) -> int:
        """``To``: observations the policy reads per decision."""
        return self.policy.config["obs_horizon"]

    def bc_loss(self):
        """The policy's behaviour-cloning objective (a TorchRL ``LossModule``)."""
        from torchrl_oat.bc import bc_loss

        return bc_loss(self.policy)

    def make_env(self, task: str, *, seed: int = 0, prefix: int | None = None, num_exec: int | None = None,
                 reward: str = "sum", max_steps: int | None = None) -> EnvBase:
        """An env for ``task`` (one of the agent's) that this agent drives: ``env.rollout(n, agent.actor(prefix))``."""
        from torchrl_oat.envs import canonical_task, observation_size
        from torchrl_oat.evaluation import make_eval_env

        if canonical_task(self.suite, task) not in self.tasks:
            raise ValueError(f"task {task!r} is not one of the agent's tasks {self.tasks}")
        if (have := self.policy.config["obs_dim"]) != (want := observation_size(self.suite, self.tasks)):
            raise ValueError(f"the agent reads {have}-d observations, but the {self.suite} envs of {self.tasks} write "
                             f"{want} (an agent of an earlier release, or trained on demos imported with other "
                             "observation keys)")
        self.check_prefix(prefix)
        transform = partial(self.env_transform, prefix=prefix, num_exec=num_exec, reward=reward)
        return make_eval_env(self.suite, task, tasks=self.tasks, transform=transform, obs_horizon=self.obs_horizon,
                             max_steps=max_steps, seed=seed)

    def check_prefix(self, prefix: int | None) -> None:
        """Raise unless ``prefix`` is a length this agent can decide with."""

    def save(self, path: str | os.PathLike) -> None:
        """Write the policy, the tokenizer and the env contract to one file, atomically."""
        write_atomic({"format": FILE_FORMAT, "agent": type(self).__name__, **self._payload(), "meta": self.meta,
                      "env": {"suite": self.suite, "tasks": self.tasks, "num_exec": self.num_exec}}, path)

    def _payload(self) -> dict[str, Any]:
        raise NotImplementedError


class TokenAgent(Agent):
    """A tokenizer and the token policy that writes its ids."""

    def __init__(self, tokenizer: ChunkTokenizer, policy: TokenPolicy, *, suite: str, tasks: Sequence[str],
                 num_exec: int, meta: dict[str, Any] | None = None):
        self.tokenizer = tokenizer
        super().__init__(policy, suite=suite, tasks=tasks, num_exec=num_exec, meta=meta)
        writes = (policy.config["num_tokens"], policy.config["vocab_size"])
        if writes != (tokenizer.num_tokens, tokenizer.vocab_size):
            raise ValueError(f"the policy writes {writes[0]} ids of {writes[1]}, the tokenizer reads "
                             f"{tokenizer.num_tokens} of {tokenizer.vocab_size}")

    @property
    def horizon(self) -> int:
        return self.tokenizer.horizon

    @property
    def action_dim(self) -> int:
        return self.tokenizer.action_dim

    @property
    def num_tokens(self) -> int:
        """``K``: the tokenizer's capacity (ids per full-length decision)."""
        return self.tokenizer.num_tokens

    def check_prefix(self, prefix: int | None) -> None:
        self.tokenizer.check_prefix(prefix)

    def actor(self, prefix: int | None = None, depth=None, greedy_after: int | None = None,
              compiled: bool = False) -> TensorDictModuleBase:
        """The policy deciding with ``prefix`` ids (default all ``K``), or under the adaptive-depth rule
        ``depth`` (a :class:`~torchrl_oat.depth.DepthRule`: ragged ids ``[*B, K]``, the length used at
        ``("vla_action", "depth")``). ``greedy_after = m``: the ids after the first ``m`` are the argmax
        (:meth:`~torchrl_oat.policy.TokenPolicy.sample`; TorchRL's ``DETERMINISTIC`` takes every id by argmax).
        ``compiled``: each decision runs as one compiled program (fixed prefixes of fixed-length ids; the same ids
        as eager for the same generator state; the first decision of each batch size compiles)."""
        self.check_prefix(prefix)
        if depth is None:
            return self.policy.with_prefix(prefix, greedy_after, compiled)
        from torchrl_oat.depth import AdaptiveActor

        if prefix is not None:
            raise ValueError(f"give a prefix or a depth rule, not both (prefix={prefix}, depth={depth})")
        if greedy_after is not None:
            raise ValueError("greedy_after applies to a fixed prefix, not to a depth rule")
        if compiled:
            raise ValueError("the compiled decision takes a fixed prefix, not a depth rule")
        return AdaptiveActor(self.policy, depth, tokenizer=self.tokenizer, num_exec=self.num_exec)

    def chunk(self, decision: TensorDictBase, compiled: bool = False) -> torch.Tensor:
        """The chunk ``[*B, H, D]`` (raw units) of a decision the actor wrote: its ids decoded (``compiled``: by
        the tokenizer's compiled decoding)."""
        ids = decision.get(keys.ACTION_TOKENS_KEY)
        return self.tokenizer.decode(ids.to(module_device(self.tokenizer)), compiled)

    def env_transform(self, *, prefix: int | None = None, num_exec: int | None = None,
                      reward: str = "sum") -> Transform:
        """``OATDetokenize``: ids → chunk → the first ``num_exec`` actions executed in one env step."""
        from torchrl_oat.transforms import OATDetokenize

        self.check_prefix(prefix)
        return OATDetokenize(self.tokenizer, num_exec=num_exec or self.num_exec, num_tokens=prefix, reward=reward)

    def _payload(self) -> dict[str, Any]:
        return {"tokenizer": self.tokenizer.payload(), "policy": module_payload(self.policy, TOKEN_POLICY_FORMAT)}


class ChunkAgent(Agent):
    """The continuous baseline: a policy that writes the raw chunk (no tokens, no prefix)."""

    @property
    def horizon(self) -> int:
        return self.policy.config["horizon"]

    @property
    def action_dim(self) -> int:
        return self.policy.config["action_dim"]

    def check_prefix(self, prefix: int | None) -> None:
        if prefix is not None:
            raise ValueError(f"a ChunkAgent writes whole chunks: prefix must be None, got {prefix}")

    def actor(self, prefix: int | None = None, depth=None, greedy_after: int | None = None,
              compiled: bool = False) -> TensorDictModuleBase:
        self.check_prefix(prefix)
        if depth is not None:
            raise ValueError("a ChunkAgent writes whole chunks: it has no adaptive depth")
        if greedy_after is not None:
            raise ValueError("a ChunkAgent writes whole chunks: it has no ids to take greedily (greedy_after)")
        if compiled:
            raise ValueError("a ChunkAgent decides in one forward pass: it has no compiled decision loop")
        return self.policy

    def chunk(self, decision: TensorDictBase, compiled: bool = False) -> torch.Tensor:
        """The chunk ``[*B, H, D]`` (raw units) the policy wrote (``compiled``: nothing to decode, no effect)."""
        return decision.get(keys.ACTION_CHUNK_KEY)

    def env_transform(self, *, prefix: int | None = None, num_exec: int | None = None,
                      reward: str = "sum") -> Transform:
        """``ExecuteChunk``: the first ``num_exec`` actions of the written chunk executed in one env step."""
        from torchrl_oat.transforms import ExecuteChunk

        self.check_prefix(prefix)
        return ExecuteChunk(self.horizon, self.action_dim, num_exec=num_exec or self.num_exec, reward=reward)

    def _payload(self) -> dict[str, Any]:
        return {"tokenizer": None, "policy": module_payload(self.policy, CHUNK_POLICY_FORMAT)}


def load_agent(path: str | os.PathLike) -> TokenAgent | ChunkAgent:
    """Load an agent file written by :meth:`Agent.save` (or the ``agent.pt`` in a run directory)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        if not os.path.exists(os.path.join(path, "agent.pt")):
            old = [f for f in OLD_FILES if os.path.exists(os.path.join(path, f))]
            hint = (f": it holds {', '.join(old)}, the format before agent files; rerun bc_oat.py on it to write "
                    "agent.pt" if old else "")
            raise ValueError(f"{path} holds no agent.pt{hint}")
        path = os.path.join(path, "agent.pt")
    payload = read_payload(path, FILE_FORMAT, "torchrl_oat agent file")
    env = {**payload["env"], "meta": payload.get("meta")}
    if payload["tokenizer"] is None:
        policy = module_from_payload(ChunkPolicy, payload["policy"], CHUNK_POLICY_FORMAT, path)
        return ChunkAgent(policy, **env)
    tokenizer = ChunkTokenizer.from_payload(payload["tokenizer"], path)
    policy = module_from_payload(TokenPolicy, payload["policy"], TOKEN_POLICY_FORMAT, path)
    return TokenAgent(tokenizer, policy, **env)


__all__ = ["Agent", "ChunkAgent", "TokenAgent", "load_agent"]
