"""Closed-loop evaluation: success rate per task for a prefix length ``k``, and decision latency.

An evaluation env is ``make_env(...)`` + ``CatFrames`` (the policy's observation history, built per simulator
step) + ``OATDetokenize`` (or ``ExecuteChunk`` for continuous chunk policies), batched with TorchRL's
``ParallelEnv``. Episodes are fixed in advance: episode ``j`` of task ``i`` starts from
``episode_seed(EVAL_SEED + seed, i, j)`` — never a demo's initial state, and the same episodes for every
``k`` and every policy. They run in waves (``env.reset`` with the waves' reset seeds, then
``env.rollout(..., break_when_all_done=True)``, whose partial steps leave finished envs alone) rather than
through a collector, because a collector that returns the first N finished episodes favours short (successful)
ones and gives each ``k`` other episodes. An episode succeeds if any executed step succeeded
(``success_hold=1``: it ends there). FAST sequences that fail to decode are counted (the robot holds still).

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.policy import TokenPolicy
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8)
    >>> policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
    ...                      width=32, depth=1)
    >>> result = evaluate_policy(policy, "metaworld", ["coffee-pull"], tokenizer=tok, episodes_per_task=2,
    ...                          num_envs=2, num_exec=8, max_steps=16, parallel=False, progress=False)
    >>> result["episodes"], 0.0 <= result["success"] <= 1.0
    (2, True)
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from functools import partial

import torch
from tensordict import TensorDict
from torchrl.envs import CatFrames, EnvBase, ParallelEnv, SerialEnv, StepCounter, UnsqueezeTransform
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_oat import keys
from torchrl_oat.device import OnDevice, module_device, synchronize
from torchrl_oat.envs import DEFAULT_MAX_STEPS, episode_seed, make_env, resolve_tasks
from torchrl_oat.tokenizers.base import ChunkTokenizer
from torchrl_oat.transforms import ExecuteChunk, OATDetokenize

EVAL_SEED = 1_000_003
"""Offset of the evaluation seed streams (demos use the run seed itself)."""


def make_eval_env(suite: str, task: str, *, tasks: Sequence[str], tokenizer: ChunkTokenizer | None,
                  horizon: int, action_dim: int, num_exec: int = 16, obs_horizon: int = 2,
                  num_tokens: int | None = None, max_steps: int | None = None, seed: int = 0,
                  reward: str = "sum") -> EnvBase:
    """One task as the policy sees it: observation history in, ids (or a raw chunk) out, one decision a step
    (its reward: the executed rewards summed, or ``reward="success"``: 1.0 if it succeeded)."""
    env = make_env(suite, task, tasks=tasks, seed=seed, max_steps=max_steps, success_hold=1)
    env = env.append_transform(StepCounter())  # counts simulator steps (inside the chunks too)
    env = env.append_transform(UnsqueezeTransform(-2, in_keys=[keys.OBS], out_keys=[keys.OBS_HISTORY]))
    env = env.append_transform(CatFrames(N=obs_horizon, dim=-2, in_keys=[keys.OBS_HISTORY], padding="same"))
    if tokenizer is None:
        return env.append_transform(ExecuteChunk(horizon, action_dim, num_exec=num_exec, reward=reward))
    return env.append_transform(OATDetokenize(tokenizer, num_exec=num_exec, num_tokens=num_tokens, reward=reward))


def evaluate_policy(
    policy,
    suite: str,
    tasks: str | Sequence[str],
    *,
    tokenizer: ChunkTokenizer | None,
    episodes_per_task: int = 50,
    num_tokens: int | None = None,
    num_envs: int = 8,
    num_exec: int = 16,
    max_steps: int | None = None,
    seed: int = 0,
    exploration: ExplorationType = ExplorationType.RANDOM,
    parallel: bool = True,
    progress: bool = True,
    task_set: Sequence[str] | None = None,
) -> dict:
    """Success rate of ``policy`` over ``episodes_per_task`` fixed episodes of each task.

    Args:
        policy: a ``TokenPolicy`` (uses ``num_tokens``) or a ``ChunkPolicy`` (``tokenizer=None``), on any
            device (the envs and the tokenizer's decoding run on the CPU).
        suite, tasks: the simulator and the task set (the policy's task one-hot ranges over it).
        tokenizer: decodes the policy's ids in the env (``None``: the policy writes raw chunks).
        episodes_per_task: episodes per task (the same seeds for every call with the same ``seed``).
        num_tokens: ``k``, the prefix the policy writes (default: all ``K``).
        num_envs: envs stepped together (rounded up to a multiple of the number of tasks).
        num_exec: ``n``, executed actions per decision.
        max_steps: simulator steps per episode (default: the suite's).
        seed: selects the evaluation episodes.
        exploration: TorchRL exploration type (``RANDOM``: sample, as the paper; ``DETERMINISTIC``: argmax).
        parallel: ``ParallelEnv`` (one process per env) or ``SerialEnv``.
        progress: show a tqdm bar.
        task_set: the task set the policy's task one-hot ranges over (default: ``tasks``), for evaluating a
            multi-task policy on some of its tasks (each task keeps its episodes: seeds follow its index here).

    Returns:
        ``{"success": float, "success_by_task": {task: float}, "episodes": int, "env_steps": int,
        "decisions": int, "decode_failures": int, "seconds": float}``.
    """
    task_list = resolve_tasks(suite, tasks)
    task_set = task_list if task_set is None else resolve_tasks(suite, task_set)
    if tokenizer is not None and module_device(tokenizer).type != "cpu":
        tokenizer = copy.deepcopy(tokenizer).cpu()  # decodes inside the envs' transforms
    if not set(task_list) <= set(task_set):
        raise ValueError(f"tasks {task_list} are not all in the policy's task set {task_set}")
    per_wave = max(1, -(-num_envs // len(task_list)))  # envs per task in a wave
    horizon = tokenizer.horizon if tokenizer is not None else policy.horizon
    action_dim = tokenizer.action_dim if tokenizer is not None else policy.action_dim
    factories = [partial(make_eval_env, suite, task, tasks=task_set, tokenizer=tokenizer, horizon=horizon,
                         action_dim=action_dim, num_exec=num_exec, obs_horizon=policy.config["obs_horizon"],
                         num_tokens=num_tokens, max_steps=max_steps)
                 for task in task_list for _ in range(per_wave)]
    env = (ParallelEnv(len(factories), factories, mp_start_method="fork") if parallel
           else SerialEnv(len(factories), factories))
    max_decisions = -(-(max_steps or DEFAULT_MAX_STEPS[suite]) // num_exec)
    if hasattr(policy, "with_prefix"):  # a token policy: decide with k ids, without changing the policy
        policy = policy.with_prefix(num_tokens)
    if module_device(policy).type != "cpu":
        policy = OnDevice(policy)  # observations go to the policy's device, its outputs come back
    wins = {task: [] for task in task_list}
    env_steps = decisions = failures = 0
    start = time.perf_counter()
    bar = tqdm(total=episodes_per_task * len(task_list), desc=f"eval k={num_tokens or '-'}", disable=not progress,
               leave=False)
    try:
        for first in range(0, episodes_per_task, per_wave):
            count = min(per_wave, episodes_per_task - first)  # the last wave may repeat its last episode
            seeds = [episode_seed(EVAL_SEED + seed, task_set.index(task), first + min(j, count - 1))
                     for task in task_list for j in range(per_wave)]
            td = env.reset(TensorDict({keys.RESET_SEED: torch.tensor(seeds)}, [len(seeds)]))
            with set_exploration_type(exploration), torch.inference_mode():
                roll = env.rollout(max_decisions, policy, tensordict=td, auto_reset=False,
                                   break_when_any_done=False, break_when_all_done=True)
            done = roll["next", "done"].reshape(len(seeds), -1)  # [n, T]
            valid = (done.cumsum(1) - done.long()) == 0  # decisions up to each env's first done
            counted = (torch.arange(len(seeds)) % per_wave < count)[:, None]  # [n, 1]: not a repeated episode
            valid = valid & counted
            success = (roll["next", keys.SUCCESS].reshape(len(seeds), -1) & valid).any(1)
            for i, task in enumerate(task_list):
                wins[task] += success[i * per_wave : i * per_wave + count].tolist()
            decisions += int(valid.sum())
            env_steps += int((roll["next", "step_count"].reshape(len(seeds), -1) * valid).max(1).values.sum())
            if tokenizer is not None and tokenizer.variable_length:
                tokenizer.decode(roll[keys.ACTION_TOKENS_KEY][valid])
                failures += int(tokenizer.last_failed.sum())
            bar.update(count * len(task_list))
    finally:
        bar.close()
        if not env.is_closed:
            env.close()
    by_task = {task: sum(w) / len(w) for task, w in wins.items()}
    return {"success": sum(by_task.values()) / len(by_task), "success_by_task": by_task,
            "episodes": sum(len(w) for w in wins.values()), "env_steps": env_steps, "decisions": decisions,
            "decode_failures": failures, "seconds": time.perf_counter() - start}


def decision_latency(policy, tokenizer: ChunkTokenizer | None, observation: TensorDict, *,
                     num_tokens: int | None = None, repeats: int = 50, warmup: int = 5) -> float:
    """Median wall time (ms) of one decision at the batch of ``observation``: sample ``k`` ids and decode the
    chunk (for a ``ChunkPolicy``: one forward pass), on the policy's device (the ids move to the tokenizer's).

    Examples:
        >>> import torch
        >>> from torchrl_oat.normalize import ActionNormalizer
        >>> from torchrl_oat.policy import TokenPolicy
        >>> from torchrl_oat.tokenizers import BinTokenizer
        >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(2), torch.ones(2)), horizon=4)
        >>> policy = TokenPolicy(obs_dim=3, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=8, width=16, depth=1)
        >>> obs = TensorDict({"observation_history": torch.zeros(1, 2, 3), "task": torch.ones(1, 1)}, [1])
        >>> decision_latency(policy, tok, obs, repeats=3) > 0
        True
    """
    times = []
    device = module_device(policy)
    observation = observation.to(device)
    with set_exploration_type(ExplorationType.RANDOM), torch.inference_mode():
        for i in range(warmup + repeats):
            td = observation.clone()
            tick = time.perf_counter()
            if tokenizer is None:
                policy(td)
            else:
                ids = policy(td, num_tokens)[keys.ACTION_TOKENS_KEY]
                tokenizer.decode(ids.to(module_device(tokenizer)))
            synchronize(device)
            if i >= warmup:
                times.append(time.perf_counter() - tick)
    return 1000.0 * float(torch.tensor(times).median())


def latency_by_prefix(configs: dict, observation: TensorDict, *, rounds: int = 5,
                      repeats: int = 20) -> dict[str, float]:
    """Median decision latency (ms) of several ``name: (policy, tokenizer, k)`` configurations, measured
    round-robin (``rounds`` times ``repeats`` decisions each) so that load drifts on a shared machine affect
    them alike; the median is taken over all decisions of a configuration."""
    samples = {name: [] for name in configs}
    for _ in range(rounds):
        for name, (policy, tokenizer, k) in configs.items():
            samples[name].append(decision_latency(policy, tokenizer, observation, num_tokens=k, repeats=repeats,
                                                  warmup=2))
    return {name: float(torch.tensor(v).median()) for name, v in samples.items()}
