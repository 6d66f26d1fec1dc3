"""Tokenized replay: execute demos' own action chunks open-loop through ``OATTokenize`` → ``OATDetokenize``.

The policy-free check that a tokenizer is good enough to control with: reset the env to a demo's initial
state (its reset seed), cut the demo's actions into consecutive chunks of ``H`` (the last one padded by
repeating the final action), tokenize each chunk, keep the first ``k`` ids, and let ``OATDetokenize``
decode and execute all ``H`` actions. Raw replay (``tokenizer=None``) executes the demo's actions as they
are. An episode succeeds if any executed step succeeded.

Examples:
    >>> import tempfile, pathlib, torch
    >>> from torchrl_oat.demos import generate_demos
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> demos = generate_demos("metaworld", "coffee-pull", episodes=1, progress=False,
    ...                        out=pathlib.Path(tempfile.mkdtemp()) / "d")
    >>> replay_success(demos, [0])  # raw actions: the simulator is deterministic from the reset seed
    1.0
    >>> tok = BinTokenizer(ActionNormalizer.fit(demos.data["action"]), horizon=32)
    >>> replay_success(demos, [0], tok)
    1.0
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

from torchrl_oat import keys
from torchrl_oat.demos import Demos
from torchrl_oat.envs import make_env
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.transforms import OATDetokenize, OATTokenize


def demo_chunks(actions: torch.Tensor, horizon: int) -> torch.Tensor:
    """Actions ``[T, D]`` → consecutive chunks ``[ceil(T / H), H, D]``, the last padded with the final action."""
    n = -(-actions.shape[0] // horizon)
    pad = actions[-1:].expand(n * horizon - actions.shape[0], -1)
    return torch.cat([actions, pad]).reshape(n, horizon, -1)


def _succeeds(env, td: TensorDict, key, values: torch.Tensor) -> bool:
    """Step ``env`` with each of ``values`` at ``key`` until a success (True) or the episode's end (False)."""
    for value in values:
        td = env.step(td.set(key, value))
        if td["next", keys.SUCCESS].any():
            return True
        if td["next", "done"].any():
            return False
        td = td["next"]
    return False


def replay_episode(demos: Demos, episode: int, tokenizer: ChunkTokenizer | None = None,
                   num_tokens: int | None = None) -> bool:
    """Replay one demo episode (raw, or through the tokenizer keeping ``num_tokens`` ids); did it succeed?"""
    rows = demos.data[demos.data[keys.EPISODE] == episode]
    if rows.shape[0] == 0:
        raise ValueError(f"no episode {episode} in the demos (they hold 0..{demos.num_episodes - 1})")
    meta = demos.meta
    task = meta["tasks"][int(rows[keys.TASK_ID][0])]
    env = make_env(meta["suite"], task, tasks=meta["tasks"], max_steps=meta["max_steps"], success_hold=1)
    reset = TensorDict({keys.RESET_SEED: rows[keys.RESET_SEED][0]})
    if tokenizer is None:
        return _succeeds(env, env.reset(reset), keys.ACTION, rows[keys.ACTION])
    env = env.append_transform(OATDetokenize(tokenizer, num_exec=tokenizer.horizon))
    chunks = demo_chunks(rows[keys.ACTION], tokenizer.horizon)
    tokens = OATTokenize(tokenizer)(TensorDict({keys.ACTION_CHUNK_KEY: chunks}, chunks.shape[:1]))
    ids = tokens[keys.ACTION_TOKENS_KEY][:, :num_tokens]  # [n_chunks, k]
    return _succeeds(env, env.reset(reset), keys.ACTION_TOKENS_KEY, ids)


def replay_success(demos: Demos, episodes: Sequence[int], tokenizer: ChunkTokenizer | None = None,
                   num_tokens: int | None = None) -> float:
    """Share of ``episodes`` whose replay succeeds (see :func:`replay_episode`)."""
    wins = [replay_episode(demos, e, tokenizer, num_tokens) for e in episodes]
    return sum(wins) / max(1, len(wins))
