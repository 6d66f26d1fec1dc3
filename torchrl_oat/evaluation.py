"""Closed-loop evaluation: success rate per task for a prefix length ``k`` (latency: :mod:`~torchrl_oat.latency`).

An evaluation env is ``make_env(...)`` + ``CatFrames`` (the policy's observation history, built per simulator
step) + the agent's env transform (``OATDetokenize``, or ``ExecuteChunk`` for continuous chunk policies),
batched with TorchRL's ``ParallelEnv``. Episodes are fixed in advance: episode ``j`` of task ``i`` starts from
``episode_seed(EVAL_SEED + seed, i, j)`` — never a demo's initial state, and the same episodes for every
``k`` and every policy. They run in waves (``env.reset`` with the waves' reset seeds, then
``env.rollout(..., break_when_all_done=True)``, whose partial steps leave finished envs alone) rather than
through a collector, because a collector that returns the first N finished episodes favours short (successful)
ones and gives each ``k`` other episodes. An episode succeeds if any executed step succeeded
(``success_hold=1``: it ends there). FAST sequences that fail to decode are counted (the robot holds still).

With ``collector="multiproc"`` or ``"ray"`` the same fixed episodes run on TorchRL's multi-process or Ray
collectors (:mod:`torchrl_oat.collectors`): every env resets from its own list of the episodes' seeds
(:class:`SeedSchedule`), and the collection goes on until each of those episodes has completed once — which
episodes count does not depend on which finish first.

Examples:
    >>> import torch
    >>> from torchrl_oat.agent import TokenAgent
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.policy import TokenPolicy
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8)
    >>> policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
    ...                      width=32, depth=1)
    >>> agent = TokenAgent(tok, policy, suite="metaworld", tasks=["coffee-pull"], num_exec=8)
    >>> result = evaluate_agent(agent, episodes_per_task=2, num_envs=2, max_steps=16, parallel=False,
    ...                         progress=False)
    >>> result["episodes"], 0.0 <= result["success"] <= 1.0
    (2, True)
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from functools import partial

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import CatFrames, EnvBase, StepCounter, Transform, UnsqueezeTransform
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_oat import keys
from torchrl_oat.collectors import batched_env, make_collector
from torchrl_oat.device import OnDevice, module_device
from torchrl_oat.envs import DEFAULT_MAX_STEPS, episode_seed, make_env, resolve_tasks
from torchrl_oat.top_k import SAMPLER

EVAL_SEED = 1_000_003
"""Offset of the evaluation seed streams (demos use the run seed itself)."""


def make_eval_env(suite: str, task: str, *, tasks: Sequence[str], transform: Callable[[], Transform],
                  obs_horizon: int = 2, max_steps: int | None = None, seed: int = 0) -> EnvBase:
    """One task as a policy sees it: observation history in, the decision out through ``transform()`` (a fresh
    ``OATDetokenize`` or ``ExecuteChunk``: ids or a raw chunk → the executed actions, one decision a step).
    An agent's :meth:`~torchrl_oat.agent.Agent.make_env` fills it in."""
    env = make_env(suite, task, tasks=tasks, seed=seed, max_steps=max_steps, success_hold=1)
    env = env.append_transform(StepCounter())  # counts simulator steps (inside the chunks too)
    env = env.append_transform(UnsqueezeTransform(-2, in_keys=[keys.OBS], out_keys=[keys.OBS_HISTORY]))
    env = env.append_transform(CatFrames(N=obs_horizon, dim=-2, in_keys=[keys.OBS_HISTORY], padding="same"))
    return env.append_transform(transform())


class SeedSchedule(Transform):
    """Resets an env from ``seeds``, in order (after the last one, from the env's own reset-seed stream): the
    episodes a collector's auto-resets start are then fixed in advance.

    Examples:
        >>> from torchrl_oat.envs import make_env
        >>> env = make_env("metaworld", "coffee-pull").append_transform(SeedSchedule([11, 12]))
        >>> [int(env.reset()["reset_seed"]) for _ in range(2)]
        [11, 12]
    """

    def __init__(self, seeds: Sequence[int]):
        super().__init__()
        self.seeds, self.position = [int(s) for s in seeds], 0

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        if self.position < len(self.seeds):
            tensordict = (TensorDict(batch_size=self.parent.batch_size) if tensordict is None
                          else tensordict.clone(False))
            tensordict.set(keys.RESET_SEED, torch.tensor(self.seeds[self.position]))
            self.position += 1
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def scheduled_env(factory: Callable[[], EnvBase], seeds: Sequence[int]) -> EnvBase:
    """``factory()`` resetting from ``seeds`` (:class:`SeedSchedule`); picklable for collector workers."""
    return factory().append_transform(SeedSchedule(seeds))


def on_cpu(agent):
    """``agent``, or a shallow copy whose tokenizer is a CPU copy (it decodes inside the envs' transforms)."""
    tokenizer = agent.tokenizer
    if tokenizer is None or module_device(tokenizer).type == "cpu":
        return agent
    agent = copy.copy(agent)
    agent.tokenizer = copy.deepcopy(tokenizer).cpu()
    return agent


def evaluate_agent(
    agent,
    tasks: str | Sequence[str] | None = None,
    *,
    prefix: int | None = None,
    depth=None,
    episodes_per_task: int = 50,
    num_envs: int = 8,
    num_exec: int | None = None,
    max_steps: int | None = None,
    seed: int = 0,
    exploration: ExplorationType = ExplorationType.RANDOM,
    greedy_after: int | None = None,
    parallel: bool = True,
    collector: str = "local",
    workers: int = 2,
    ray_address: str | None = None,
    progress: bool = True,
) -> dict:
    """Success rate of an agent (:class:`~torchrl_oat.agent.TokenAgent` or ``ChunkAgent``) over
    ``episodes_per_task`` fixed episodes of each task.

    Args:
        agent: the policy (on any device; the envs and the decoding run on the CPU) and its env contract.
        tasks: some of the agent's tasks (default: all); each keeps its episodes (seeds follow its index in
            the agent's task set).
        prefix: ``k``, the ids a decision uses (default: all ``K``; ``None`` for a ``ChunkAgent``).
        depth: instead of a fixed ``k``, an adaptive-depth rule (:class:`~torchrl_oat.depth.DepthRule`) that
            picks the ids of each decision.
        episodes_per_task: episodes per task (the same seeds for every call with the same ``seed``).
        num_envs: envs stepped together (rounded up to a multiple of the number of tasks).
        num_exec: ``n``, executed actions per decision (default: the agent's).
        max_steps: simulator steps per episode (default: the suite's).
        seed: selects the evaluation episodes, and seeds the sampling of the ids (local collection: the
            caller's random state is restored afterwards), so an evaluation does not depend on what ran before it.
        exploration: TorchRL exploration type (``RANDOM``: sample, as the paper; ``DETERMINISTIC``: argmax).
        greedy_after: ``RANDOM`` draws only the first so many ids of each decision, the later ones are the argmax
            (coarse-to-fine decoding, :meth:`~torchrl_oat.policy.TokenPolicy.sample`; ``None``: all drawn).
        parallel: ``ParallelEnv`` (one process per env) or ``SerialEnv`` (``local``).
        collector: ``local`` (waves of a ``ParallelEnv``), ``multiproc`` or ``ray`` (the same episodes on
            TorchRL's multi-process or Ray collectors, :mod:`torchrl_oat.collectors`).
        workers: collection processes / Ray actors (``multiproc``, ``ray``); they share the envs.
        ray_address: the Ray cluster to join (``ray``; default: a local one).
        progress: show a tqdm bar.

    Returns:
        ``{"success": float, "success_by_task": {task: float}, "return_by_task": {task: mean episode return},
        "episodes": int, "env_steps": int,
        "decisions": int, "decode_failures": int, "seconds": float, "sampling_seed": int, "sampler": str,
        "collector": str, "workers": int | None, "mean_tokens": float,
        "tokens_by_task": {task: {k: decisions}}, "tokens_by_decision": {task: [mean k of the i-th decision]}}``
        (token counts for a ``TokenAgent``: ``k``, or what the rule chose; ids sampled from ``sampling_seed``,
        in this process for ``local``, by ``workers`` processes each seeded from it otherwise: the draws differ
        between collectors and worker counts).
    """
    task_set = agent.tasks
    task_list = task_set if tasks is None else resolve_tasks(agent.suite, tasks)
    if not set(task_list) <= set(task_set):
        raise ValueError(f"tasks {task_list} are not all in the agent's task set {task_set}")
    policy = agent.actor(prefix, depth, greedy_after)  # checks k; decides with k ids without changing the agent
    agent = on_cpu(agent)
    num_exec = num_exec or agent.num_exec
    per_wave = max(1, -(-num_envs // len(task_list)))  # envs per task in a wave
    factories = [partial(agent.make_env, task, prefix=prefix, num_exec=num_exec, max_steps=max_steps)
                 for task in task_list for _ in range(per_wave)]
    max_decisions = -(-(max_steps or DEFAULT_MAX_STEPS[agent.suite]) // num_exec)
    if collector != "local":
        if module_device(policy).type != "cpu":
            policy = copy.deepcopy(policy).cpu()  # the workers act on the CPU
        return _evaluate_collected(agent, policy, task_list, factories, per_wave=per_wave,
                                   episodes_per_task=episodes_per_task, seed=seed, prefix=prefix,
                                   max_decisions=max_decisions, exploration=exploration, collector=collector,
                                   workers=workers, ray_address=ray_address, progress=progress)
    return _evaluate_waves(agent, policy, task_list, factories, per_wave=per_wave,
                           episodes_per_task=episodes_per_task, seed=seed, prefix=prefix, max_decisions=max_decisions,
                           exploration=exploration, parallel=parallel, progress=progress)


def _evaluate_waves(agent, policy, task_list, factories, *, per_wave, episodes_per_task, seed, prefix, max_decisions,
                    exploration, parallel, progress) -> dict:
    """:func:`evaluate_agent` on the local collector: waves of ``per_wave`` episodes of each task, stepped by one
    ``ParallelEnv`` (or ``SerialEnv``) with ``policy`` acting in this process, its ids sampled from a generator
    seeded by ``seed`` (the caller's random state is restored afterwards)."""
    task_set = agent.tasks
    env = batched_env(factories, parallel)
    device = module_device(policy)
    if device.type != "cpu":
        policy = OnDevice(policy)  # observations go to the policy's device, its outputs come back
    counts_failures = getattr(agent.tokenizer, "variable_length", False)
    wins = {task: [] for task in task_list}
    used = {task: [] for task in task_list}  # per episode: the ids of each decision [T]
    returns = {task: [] for task in task_list}
    env_steps = decisions = failures = 0
    start = time.perf_counter()
    bar = tqdm(total=episodes_per_task * len(task_list), desc=f"eval k={prefix or '-'}", disable=not progress,
               leave=False)
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else [], device_type=device.type):
        torch.manual_seed(EVAL_SEED + seed)  # the ids sampled depend on the seed, not on what ran before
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
                tokens = tokens_used(roll, agent, prefix).reshape(len(seeds), -1)  # [n, T]
                total = (roll["next", "reward"].reshape(len(seeds), -1) * valid).sum(1)
                for i, task in enumerate(task_list):
                    wins[task] += success[i * per_wave : i * per_wave + count].tolist()
                    returns[task] += total[i * per_wave : i * per_wave + count].tolist()
                    used[task] += [row[v] for row, v in zip(tokens[i * per_wave : i * per_wave + count],
                                                            valid[i * per_wave : i * per_wave + count], strict=True)]
                decisions += int(valid.sum())
                env_steps += int((roll["next", "step_count"].reshape(len(seeds), -1) * valid).max(1).values.sum())
                if counts_failures:
                    agent.tokenizer.decode(roll[keys.ACTION_TOKENS_KEY][valid])
                    failures += int(agent.tokenizer.last_failed.sum())
                bar.update(count * len(task_list))
        finally:
            bar.close()
            if not env.is_closed:
                env.close()
    return _summary(wins, used, returns, env_steps, decisions, failures, time.perf_counter() - start,
                    sampling_seed=EVAL_SEED + seed, collector="local")


def _summary(wins: dict, used: dict, returns: dict, env_steps: int, decisions: int, failures: int,
             seconds: float, *, sampling_seed: int, collector: str, workers: int | None = None) -> dict:
    by_task = {task: sum(w) / len(w) for task, w in wins.items()}
    return {"success": sum(by_task.values()) / len(by_task), "success_by_task": by_task,
            "return_by_task": {task: sum(r) / len(r) for task, r in returns.items()},
            "episodes": sum(len(w) for w in wins.values()), "env_steps": env_steps, "decisions": decisions,
            "decode_failures": failures, "seconds": seconds, "sampling_seed": sampling_seed, "sampler": SAMPLER,
            "collector": collector, "workers": workers, **token_counts(used)}


def _evaluate_collected(agent, policy, task_list, factories, *, per_wave, episodes_per_task, seed, prefix,
                        max_decisions, exploration, collector, workers, ray_address, progress) -> dict:
    """:func:`evaluate_agent` on a multi-process or Ray collector: env ``w`` of a task runs the task's episodes
    ``w, w + per_wave, ...`` from their seeds; trajectories are kept by reset seed, each episode once."""
    task_set, start = agent.tasks, time.perf_counter()
    wanted, lists = {}, []  # reset seed -> (task, episode); each env's seeds
    for task in task_list:
        for w in range(per_wave):
            lists.append([episode_seed(EVAL_SEED + seed, task_set.index(task), j)
                          for j in range(w, episodes_per_task, per_wave)])
            wanted |= {s: (task, j) for s, j in zip(lists[-1], range(w, episodes_per_task, per_wave), strict=True)}
    envs = [partial(scheduled_env, factory, seeds) for factory, seeds in zip(factories, lists, strict=True)]
    runner = make_collector(envs, policy, trajs_per_batch=len(envs), collector=collector, workers=workers,
                            seed=EVAL_SEED + seed, exploration=exploration, max_traj_len=max_decisions,
                            ray_address=ray_address)
    episodes: dict[int, tuple] = {}  # reset seed -> (success, ids per decision, simulator steps, failures)
    counts_failures = getattr(agent.tokenizer, "variable_length", False)
    bar = tqdm(total=len(wanted), desc=f"eval k={prefix or '-'} ({collector})", disable=not progress, leave=False)
    try:
        with torch.inference_mode():
            for batch in runner:
                ends = batch["next", "done"].reshape(-1).nonzero().squeeze(-1).tolist()
                for first, last in zip([0] + [e + 1 for e in ends[:-1]], ends, strict=True):
                    reset = int(batch[keys.RESET_SEED][last])
                    if reset not in wanted or reset in episodes:
                        continue  # an episode after an env's list, or one seen already
                    traj = batch[first : last + 1]
                    failures = 0
                    if counts_failures:
                        agent.tokenizer.decode(traj[keys.ACTION_TOKENS_KEY])
                        failures = int(agent.tokenizer.last_failed.sum())
                    episodes[reset] = (bool(traj["next", keys.SUCCESS].any()), tokens_used(traj, agent, prefix),
                                       int(traj["next", "step_count"][-1]), failures,
                                       float(traj["next", "reward"].sum()))
                    bar.update(1)
                if len(episodes) == len(wanted):
                    break
    finally:
        bar.close()
        runner.shutdown()
    wins, used, returns = ({task: [] for task in task_list} for _ in range(3))
    for reset, (task, _) in sorted(wanted.items(), key=lambda item: item[1][1]):  # episode order
        success, tokens, _, _, total = episodes[reset]
        wins[task].append(success)
        used[task].append(tokens)
        returns[task].append(total)
    return _summary(wins, used, returns, sum(e[2] for e in episodes.values()),
                    sum(len(e[1]) for e in episodes.values()), sum(e[3] for e in episodes.values()),
                    time.perf_counter() - start, sampling_seed=EVAL_SEED + seed, collector=collector, workers=workers)


def tokens_used(roll: TensorDict, agent, prefix: int | None) -> torch.Tensor:
    """The ids each decision of a rollout used ``[*B, T]``: what an adaptive actor recorded, else ``k``
    (0 for a ``ChunkAgent``)."""
    shape = roll.batch_size
    if keys.DEPTH_KEY in roll.keys(True):
        return roll[keys.DEPTH_KEY].reshape(shape)
    return torch.full(shape, (prefix or getattr(agent, "num_tokens", 0)) if agent.tokenizer is not None else 0)


def token_counts(used: dict[str, list[torch.Tensor]]) -> dict:
    """Per-episode ids per decision → mean ids per decision, counts of each ``k`` per task, and the mean ``k`` of
    the i-th decision per task (where the episode's phase asks for more or fewer)."""
    every = torch.cat([t for episodes in used.values() for t in episodes]).float()
    by_task, by_decision = {}, {}
    for task, episodes in used.items():
        flat = torch.cat(episodes) if episodes else torch.zeros(0, dtype=torch.long)
        values, counts = flat.unique(return_counts=True)
        by_task[task] = {str(int(v)): int(c) for v, c in zip(values, counts, strict=True)}
        longest = max((len(t) for t in episodes), default=0)
        sums, n = torch.zeros(longest), torch.zeros(longest)
        for t in episodes:
            sums[: len(t)] += t.float()
            n[: len(t)] += 1
        by_decision[task] = (sums / n.clamp(min=1)).tolist()
    return {"mean_tokens": float(every.mean()) if every.numel() else 0.0, "tokens_by_task": by_task,
            "tokens_by_decision": by_decision}
