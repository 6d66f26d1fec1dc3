"""Token-space RL fine-tuning of a :class:`~torchrl_oat.policy.TokenPolicy`: GRPO and PPO over id sequences.

A decision is one executed chunk and its action is the id sequence ``[k]``, whose log-probability is the
sum over its tokens (``k`` may be a prefix: ``RLConfig.num_tokens``; the config is
:class:`~torchrl_oat.rl_config.RLConfig`, importable from here). One iteration:

1. A TorchRL collector (:func:`~torchrl_oat.collectors.make_collector`: one ``ParallelEnv``, TorchRL's
   multi-process collector, or Ray actors — ``RLConfig.collector``) runs the policy in evaluation envs
   (:func:`~torchrl_oat.evaluation.make_eval_env`: the episode ends at the first success) and yields
   ``trajs_per_iter`` *complete* trajectories (``trajs_per_batch``, flat ``"cat"`` layout); after each update
   the workers receive the new weights (``update_policy_weights_``).
2. Advantages. **GRPO**: envs come in groups of ``group_size`` that share their seed, so the ``n``-th
   episode of every member starts from the same initial state, of the same task (the tasks come in turn over a
   group's episodes: :func:`task_slots`); the group id is that episode's reset seed (:data:`GROUP_KEY`).
   TorchRL's ``MCAdvantage`` holds trajectories until their group is complete and writes
   ``(R - mean_group) / std_group`` to every decision (groups whose successes are all equal carry no signal and
   are dropped). **PPO**: a critic (:func:`~torchrl_oat.critic.make_critic`) and GAE over decisions.
3. ``epochs`` passes of :class:`~torchrl_oat.objectives.TokenPPOLoss` over a replay buffer of the decisions
   (``SamplerWithoutReplacement`` minibatches), Adam, gradient clipping.

The reward is the sparse success (1 at the decision that succeeds; the episode ends there) or the env's dense
reward summed over the chunk (``reward="sum"``). Learned adaptive depth (a policy with a stop head,
:meth:`~torchrl_oat.policy.TokenPolicy.with_stop_head`) trains when to stop with the ids; ``token_cost = λ``
charges each decision ``λ k_t / K`` for the ``k_t`` ids it wrote: PPO subtracts it from the decision's reward,
GRPO from the decision's advantage (``-λ (k_t - k̄) / K``, ``k̄`` the batch mean) — an immediate, known cost,
so it is credited to the decision that paid it, neither revives the groups whose successes are all equal nor is
rescaled by a group's standard deviation (groups that all succeed are kept for it, their ids can still be saved,
unless ``cost_solved_groups=False``: :func:`kept_returns`).
Training episodes are seeded apart from the evaluation ones (``RL_SEED``). :func:`finetune` checkpoints
atomically after every iteration and ``resume=True`` continues.

Examples:
    >>> import torch
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8)
    >>> from torchrl_oat.agent import TokenAgent
    >>> from torchrl_oat.policy import TokenPolicy
    >>> policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
    ...                      width=32, depth=1)
    >>> agent = TokenAgent(tok, policy, suite="metaworld", tasks=["coffee-pull"], num_exec=8)
    >>> cfg = RLConfig(group_size=2, num_envs=2, trajs_per_iter=2, iterations=1, max_steps=16, parallel=False,
    ...                progress=False)
    >>> run = finetune(agent, cfg)   # agent.policy improves in place
    >>> run["iteration"], run["episodes"] >= 2, run["env_steps"] >= 32
    (1, True, True)
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.objectives import ValueEstimators
from torchrl.objectives.llm import MCAdvantage
from tqdm.auto import tqdm

from torchrl_oat import keys
from torchrl_oat.agent import TokenAgent
from torchrl_oat.checkpoint import read_payload, write_atomic
from torchrl_oat.collectors import batched_env, make_collector
from torchrl_oat.critic import make_critic
from torchrl_oat.device import module_device
from torchrl_oat.envs import DEFAULT_MAX_STEPS, episode_seed, resolve_tasks
from torchrl_oat.envs.task_cycle import task_cycle
from torchrl_oat.evaluation import on_cpu
from torchrl_oat.objectives import TokenPPOLoss
from torchrl_oat.policy import PrefixActor
from torchrl_oat.rl_config import RLConfig, run_fields

RL_SEED = 2_000_003
"""Offset of the training-episode seed streams (evaluation uses ``EVAL_SEED``, demos the run seed)."""
GROUP_KEY = keys.RESET_SEED
"""The GRPO group id: members of a group share their env seed, so their ``n``-th episodes share a reset seed."""
CHECKPOINT_FORMAT = "torchrl_oat.rl/1"


def task_slots(groups: int, num_tasks: int) -> list[list[int]]:
    """The episodes' tasks of ``groups`` env groups over ``num_tasks`` tasks: group ``g``'s ``n``-th episode
    runs task ``(g + n N) mod T`` (``N`` groups), so every task gets the same share of the episodes whether or
    not ``N`` is a multiple of ``T``. Per group, its slots ``s = g + j N`` over one round (task ``s mod T``).

    Examples:
        >>> task_slots(2, 4)  # two groups, four tasks: tasks 0, 2 and 1, 3 in turn
        [[0, 2], [1, 3]]
        >>> task_slots(4, 2)  # more groups than tasks: each group keeps one task
        [[0], [1], [2], [3]]
    """
    turns = num_tasks // math.gcd(groups, num_tasks)  # the episodes after which a group's tasks come round again
    return [list(range(g, g + turns * groups, groups)) for g in range(groups)]


def rollout_factories(agent: TokenAgent, tasks: Sequence[str], cfg: RLConfig, *, seed: int = 0,
                      start: int = 0) -> list:
    """The training envs' constructors (the agent's :meth:`~torchrl_oat.agent.Agent.make_env` with the RL reward
    and ``cfg.num_tokens`` ids): ``num_envs / G`` groups of ``G`` envs sharing one seed (GRPO; ``G = 1`` for
    PPO), the tasks in turn over each group's episodes (:func:`task_slots`; a
    :class:`~torchrl_oat.envs.task_cycle.TaskCycle` where a group runs more than one), slot ``s`` of a group
    with seed stream ``s``. ``start`` (the iteration a run (re)starts at) moves the seed streams, so a resumed
    run does not replay the episodes it has seen."""
    agent = on_cpu(agent)  # the envs decode on the CPU
    options = {"prefix": cfg.num_tokens, "num_exec": cfg.num_exec, "reward": cfg.reward, "max_steps": cfg.max_steps}
    size = group_size(cfg)
    slots = task_slots(cfg.num_envs // size, len(tasks))
    return [partial(task_cycle, [partial(agent.make_env, tasks[s % len(tasks)],
                                         seed=episode_seed(RL_SEED + seed, s, start), **options) for s in group])
            for group in slots for _ in range(size)]


def rollout_env(agent: TokenAgent, tasks: Sequence[str], cfg: RLConfig, *, seed: int = 0, start: int = 0) -> EnvBase:
    """The batched training env of :func:`rollout_factories` (``ParallelEnv``, or ``SerialEnv`` if not
    ``cfg.parallel``), as the ``local`` collector steps it."""
    return batched_env(rollout_factories(agent, tasks, cfg, seed=seed, start=start), cfg.parallel)


def group_size(cfg: RLConfig) -> int:
    """Envs that share their seeds: ``G`` for GRPO, 1 for PPO."""
    return cfg.group_size if cfg.algo == "grpo" else 1


def trajectory_stats(batch: TensorDictBase) -> dict[str, float]:
    """Episodes, successes, returns, simulator steps and mean ids per decision of a flat batch of complete
    trajectories."""
    done = batch["next", "done"].reshape(-1)
    episode = done.long().cumsum(0) - done.long()  # [N]: the trajectory of each decision
    count = int(done.sum())
    success = batch["next", keys.SUCCESS].reshape(-1)[done].float()  # episodes end at their first success
    returns = torch.zeros(count).index_add_(0, episode, batch["next", "reward"].reshape(-1))
    return {"episodes": count, "success": float(success.mean()), "return": float(returns.mean()),
            "env_steps": int(batch["next", "step_count"].reshape(-1)[done].sum()), "decisions": int(done.numel()),
            "ids": float(ids_written(batch).mean())}


def finetune(
    agent: TokenAgent,
    cfg: RLConfig,
    tasks: str | Sequence[str] | None = None,
    *,
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    logger=None,
    evaluate: Callable[[PrefixActor], float] | None = None,
    eval_every: int = 0,
) -> dict:
    """Fine-tune ``agent.policy`` in place with GRPO or PPO on ``tasks``; returns the run's record.

    Args:
        agent: the policy to improve (e.g. a BC agent; it acts with ``cfg.num_tokens`` ids per decision), its
            tokenizer and env contract (suite, task set, executed actions).
        cfg: the hyper-parameters.
        tasks: some of the agent's tasks to train on (default: all).
        seed: selects the training episodes.
        checkpoint: where to write the state after every iteration (policy, critic, optimiser, record).
        resume: continue from ``checkpoint`` if it exists.
        logger: a TorchRL logger (``rl/*`` scalars per iteration).
        evaluate: called as ``evaluate(actor) -> success`` (the policy acting with k ids) every ``eval_every``
            iterations (the curve).
        eval_every: evaluation period in iterations (0: never).

    Returns:
        ``{"iteration", "env_steps", "episodes", "seconds", "history": [per-iteration figures],
        "evals": [{"iteration", "env_steps", "success"}]}``.
    """
    policy, tokenizer = agent.policy, agent.tokenizer
    task_list = agent.tasks if tasks is None else resolve_tasks(agent.suite, tasks)
    if not set(task_list) <= set(agent.tasks):
        raise ValueError(f"tasks {task_list} are not all in the agent's task set {agent.tasks}")
    k = cfg.num_tokens or policy.num_tokens
    if not 1 <= k <= policy.num_tokens or k not in tokenizer.prefix_lengths:
        raise ValueError(f"num_tokens={k}: the policy writes 1..{policy.num_tokens} ids and {tokenizer.kind} "
                         f"decodes {'any prefix' if tokenizer.prefix_decodable else list(tokenizer.prefix_lengths)}")
    policy.eval()  # no dropout: the recorded log-probs are the ones get_dist recomputes
    device = module_device(policy)  # the policy acts and learns there; the envs (and decoding) stay on the CPU
    reference = copy.deepcopy(policy).requires_grad_(False) if cfg.kl_coef > 0 else None
    critic = make_critic(policy, width=policy.config["width"]).to(device) if cfg.algo == "ppo" else None
    loss = TokenPPOLoss(policy, critic, reference=reference, kl_coef=cfg.kl_coef,
                        clip_epsilon=(cfg.clip_low, cfg.clip_high), entropy_bonus=cfg.entropy_coef > 0,
                        entropy_coeff=cfg.entropy_coef, normalize_advantage=critic is not None)
    if critic is not None:
        loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.lmbda)
    head = [] if policy.stop_head is None else list(policy.stop_head.parameters())
    params = [{"params": [p for p in policy.parameters() if all(p is not h for h in head)], "lr": cfg.lr}]
    if head:
        params.append({"params": head, "lr": cfg.stop_lr})
    if critic is not None:
        params.append({"params": list(critic.parameters()), "lr": cfg.critic_lr})
    optimizer = torch.optim.Adam(params)
    record = {"iteration": 0, "env_steps": 0, "episodes": 0, "seconds": 0.0, "history": [], "evals": []}
    path = Path(checkpoint) if checkpoint is not None else None
    if resume and path is not None and path.exists():
        state = read_payload(path, CHECKPOINT_FORMAT, "RL checkpoint")
        was, now = run_fields(state["config"]), run_fields(asdict(cfg))
        if was != now:
            diff = ", ".join(f"{k}={was.get(k)!r} (now {now.get(k)!r})" for k in sorted(set(was) | set(now))
                             if was.get(k) != now.get(k))
            raise ValueError(f"{path} was written with another RL config: {diff}; remove it or match the config")
        if set(state["policy"]) != set(policy.state_dict()):
            raise ValueError(f"{path} holds a policy {'with' if 'stop_head.bias' in state['policy'] else 'without'} "
                             f"a stop head and this one is {'with' if policy.stop_head is not None else 'without'}: "
                             "resume it as it was started (--adaptive-depth or not)")
        head = state["policy"].get("stop_head.weight")
        if head is not None and head.shape != policy.stop_head.weight.shape:
            raise ValueError(f"{path} holds a stop head of {head.shape[-1]} inputs and this one reads "
                             f"{policy.stop_head.reads!r} ({policy.stop_head.weight.shape[-1]} inputs): resume it "
                             "as it was started (the same --stop-reads)")
        policy.load_state_dict(state["policy"])
        if critic is not None:
            critic.load_state_dict(state["critic"])
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
        record = state["record"]
    if record["iteration"] >= cfg.iterations or (cfg.max_seconds is not None and record["seconds"] >= cfg.max_seconds):
        return record

    advantage = None
    if cfg.algo == "grpo":
        advantage = MCAdvantage(cfg.group_size, prompt_key=GROUP_KEY, trajectory_return="sum",
                                keep_return_bounds=kept_returns(cfg))
    actor = policy.with_prefix(k)
    # workers of the other engines act with CPU copies, which update_policy_weights_ refreshes after each update
    acting = actor if cfg.collector == "local" or device.type == "cpu" else copy.deepcopy(actor).cpu()
    max_decisions = -(-(cfg.max_steps or DEFAULT_MAX_STEPS[agent.suite]) // (cfg.num_exec or agent.num_exec))
    collector = make_collector(rollout_factories(agent, task_list, cfg, seed=seed, start=record["iteration"]),
                               acting, trajs_per_batch=cfg.trajs_per_iter, collector=cfg.collector,
                               workers=cfg.workers, group=group_size(cfg), device=device, parallel=cfg.parallel,
                               max_traj_len=max_decisions, ray_address=cfg.ray_address,
                               seed=episode_seed(RL_SEED + seed, 0, record["iteration"]))  # the workers' sampling
    bar = tqdm(total=cfg.iterations, initial=record["iteration"], desc=f"rl {cfg.algo} k={k}",
               disable=not cfg.progress)
    tick = time.perf_counter()
    try:
        for batch in collected(collector, cfg, record):
            stats = trajectory_stats(batch)
            batch = batch.to(device)
            data = _advantages(batch, advantage, loss, cfg.token_cost / policy.num_tokens)
            figures = ppo_update(loss, optimizer, data, cfg) if data is not None else {}
            if acting is not actor:
                acting.load_state_dict(actor.state_dict())
            collector.update_policy_weights_()  # the workers act with the updated weights from here on
            record["iteration"] += 1
            record["env_steps"] += stats["env_steps"]
            record["episodes"] += stats["episodes"]
            record["seconds"] += time.perf_counter() - tick
            figures = {**{f"train_{n}": v for n, v in stats.items()}, **figures,
                       "trained_decisions": 0 if data is None else data.numel(), "seconds": record["seconds"]}
            if advantage is not None:  # TorchRL's running counts
                figures |= {"groups_written": advantage.written_groups, "groups_dropped": advantage.dropped_groups}
            record["history"].append({"iteration": record["iteration"], "env_steps": record["env_steps"], **figures})
            if evaluate is not None and eval_every and record["iteration"] % eval_every == 0:
                record["evals"].append({"iteration": record["iteration"], "env_steps": record["env_steps"],
                                        "success": evaluate(policy.with_prefix(k))})
                figures["eval_success"] = record["evals"][-1]["success"]
            if logger is not None:
                for name, value in figures.items():
                    logger.log_scalar(f"rl/{name}", value, step=record["env_steps"])
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                write_atomic({"format": CHECKPOINT_FORMAT, "policy": policy.state_dict(),
                              "critic": None if critic is None else critic.state_dict(),
                              "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state(), "record": record,
                              "config": asdict(cfg)}, path)
            bar.update(1)
            bar.set_postfix(success=f"{stats['success']:.2f}", steps=record["env_steps"])
            done = record["iteration"] >= cfg.iterations
            if done or (cfg.max_seconds is not None and record["seconds"] >= cfg.max_seconds):
                break
            tick = time.perf_counter()
    finally:
        bar.close()
        collector.shutdown()
    return record


def collected(collector, cfg: RLConfig, record: dict):
    """The collector's batches; a failure of the collection (a worker process or Ray actor that died) stops the
    run with an error that says which engine failed and where the checkpoint stands."""
    iterator = iter(collector)
    while True:
        try:
            batch = next(iterator)
        except StopIteration:
            return
        except Exception as err:
            why = f"{type(err).__name__}: {err}"
            dead = [w for w in dead_workers(collector) if w not in why]
            raise RuntimeError(f"the {cfg.collector} collection failed during iteration {record['iteration'] + 1} "
                               f"({'; '.join([*dead, why])}); the checkpoint holds the {record['iteration']} "
                               f"completed iterations: resume the run to continue from there") from err
        yield batch


def dead_workers(collector) -> list[str]:
    """``worker i (exit code c)`` for each of a multi-process collector's workers that has exited with an error
    (the engine's own error may name another cause, e.g. a worker it could not close while shutting down)."""
    dead = []
    for i, proc in enumerate(getattr(collector, "procs", None) or []):
        try:
            code = proc.exitcode
        except ValueError:  # closed by the engine already
            continue
        if code not in (None, 0):
            dead.append(f"worker {i} (exit code {code})")
    return dead


def ids_written(data: TensorDictBase) -> torch.Tensor:
    """The ids each decision wrote ``[*B, 1]`` (float; the ones before a ``PAD`` suffix)."""
    return (data.get(keys.ACTION_TOKENS_KEY) != keys.PAD).sum(-1, keepdim=True).float()


def kept_returns(cfg: RLConfig) -> tuple[float, float] | None:
    """The open interval of mean group returns that GRPO trains on (``MCAdvantage``'s ``keep_return_bounds``):
    under the sparse success, groups that all failed are dropped, and so are those that all succeeded unless
    their ids cost (``token_cost > 0`` with ``cost_solved_groups``); ``None`` (every group) for dense rewards.

    Examples:
        >>> kept_returns(RLConfig()), kept_returns(RLConfig(token_cost=0.3))
        ((0.0, 1.0), (0.0, 1.000001))
        >>> kept_returns(RLConfig(token_cost=0.3, cost_solved_groups=False)), kept_returns(RLConfig(reward="sum"))
        ((0.0, 1.0), None)
    """
    if cfg.reward != "success":
        return None
    return 0.0, 1.0 + 1e-6 if cfg.token_cost > 0 and cfg.cost_solved_groups else 1.0


def _advantages(batch: TensorDictBase, advantage: MCAdvantage | None, loss: TokenPPOLoss,
                cost: float = 0.0) -> TensorDictBase | None:
    """GRPO: the decisions of the groups this batch completes (``None`` if none); PPO: GAE over the batch.
    ``cost``: per id written (``λ / K``), from each decision's advantage (GRPO) or reward (PPO)."""
    if advantage is not None:
        data = advantage.inv(batch.exclude("collector"))
        if data is not None and cost > 0:
            used = ids_written(data)
            data.set("advantage", data.get("advantage") - cost * (used - used.mean()))
        return data
    if cost > 0:
        batch.set(("next", "reward"), batch.get(("next", "reward")) - cost * ids_written(batch))
    with torch.no_grad():
        return loss.value_estimator(batch)


def ppo_update(loss: TokenPPOLoss, optimizer: torch.optim.Optimizer, data: TensorDictBase,
               cfg: RLConfig) -> dict[str, float]:
    """``cfg.epochs`` passes of ``cfg.minibatch``-decision steps over ``data`` (a replay buffer sampled without
    replacement), with gradient clipping; returns the mean of each logged figure and ``updates``."""
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(data.numel()), sampler=SamplerWithoutReplacement(),
                                    batch_size=cfg.minibatch)
    buffer.extend(data)
    sums: dict[str, float] = {}
    steps = 0
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for _ in range(cfg.epochs):
        for minibatch in buffer:
            out = loss(minibatch)
            total = sum(v for name, v in out.items() if name.startswith("loss_"))
            if not math.isfinite(total.item()):
                raise FloatingPointError(f"RL loss became {total.item()}")
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            out.set("grad_norm", nn.utils.clip_grad_norm_(params, cfg.grad_clip))
            optimizer.step()
            for name, value in out.items():
                if value.numel() == 1:
                    sums[name] = sums.get(name, 0.0) + float(value.detach())
            steps += 1
    return {name: value / steps for name, value in sums.items()} | {"updates": steps}
