"""Token-space RL fine-tuning of a ``bc_oat.py`` run: evaluate, fine-tune with GRPO or PPO, evaluate again.

    python recipes/rl_finetune.py --checkpoint runs/metaworld-mt4-oat-seed0/agent.pt       # GRPO, k = K
    python recipes/rl_finetune.py --checkpoint RUN --algo ppo --num-tokens 2               # PPO acting with OAT2
    python recipes/rl_finetune.py --checkpoint RUN --quick --out /tmp/rl                   # a smoke run
    python recipes/rl_finetune.py --checkpoint RUN --collector ray --workers 8             # collect on Ray actors
    python recipes/rl_finetune.py --checkpoint RUN --adaptive-depth --token-cost 0.3       # learn when to stop

The before / after evaluations use the same fixed episodes (seeds) as ``bc_oat.py``'s. Every stage writes its
output atomically into ``--out`` and is skipped when it exists; ``--resume`` continues a killed fine-tuning
from its checkpoint. ``results.json``, ``results.md`` and ``success_curve.png`` summarise the run.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import torch
import tyro
from torchrl.record.loggers import get_logger

from torchrl_oat import report
from torchrl_oat.agent import TokenAgent, load_agent
from torchrl_oat.collectors import use_forkserver
from torchrl_oat.demos import package_versions
from torchrl_oat.depth import default_lengths
from torchrl_oat.device import resolve_device
from torchrl_oat.envs import QUICK_MAX_STEPS, resolve_tasks
from torchrl_oat.evaluation import evaluate_agent
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.rl import RLConfig, finetune


@dataclass
class Args:
    checkpoint: str
    """An agent file (bc_oat.py writes RUN/agent.pt), or a bc_oat.py run directory holding one."""
    algo: str = "grpo"
    """grpo (group-relative, no critic) or ppo (critic + GAE)."""
    out: str | None = None
    """Output directory (default CHECKPOINT/rl-<algo>-k<k>-seed<seed>)."""
    tasks: str | None = None
    """Tasks to fine-tune and evaluate on (default: the run's; a subset keeps the run's task one-hot)."""
    num_tokens: int | None = None
    """k, the ids per decision to act and learn with (default: all K; any prefix for OAT)."""
    reward: str = "success"
    """success (sparse, 1 at the succeeding decision) or sum (the env's dense reward summed over the chunk)."""
    minutes: float = 25.0
    """Fine-tuning time budget (collection + updates; the evaluations come on top)."""
    iterations: int = 1000
    """At most this many collect-and-update iterations."""
    group_size: int = RLConfig.group_size
    """G, rollouts per initial state (GRPO)."""
    num_envs: int = RLConfig.num_envs
    """Envs stepped together (ParallelEnv workers for --collector local; shared by the workers otherwise)."""
    collector: str = RLConfig.collector
    """Collection (and evaluation) engine: local (one ParallelEnv), multiproc (TorchRL's multi-process
    collector) or ray (TorchRL's RayCollector; pip install 'torchrl-oat[ray]')."""
    workers: int = RLConfig.workers
    """Collection processes / Ray actors for --collector multiproc / ray."""
    ray_address: str | None = None
    """The Ray cluster to join with --collector ray (default: start a local one)."""
    trajs_per_iter: int | None = None
    """Complete trajectories per iteration (default: 128 for grpo, 64 for ppo)."""
    epochs: int = RLConfig.epochs
    """Passes over each iteration's decisions."""
    minibatch: int = RLConfig.minibatch
    """Decisions per gradient step."""
    lr: float | None = None
    """Policy learning rate (default: 5e-5 for grpo, 1e-4 for ppo)."""
    kl_coef: float = RLConfig.kl_coef
    """KL penalty to the BC policy (0: none)."""
    entropy_coef: float = RLConfig.entropy_coef
    """Entropy bonus (0: none)."""
    adaptive_depth: bool = False
    """Learned depth: add a stop head to the BC policy (at --stop-lengths) and train when to stop with the ids."""
    stop_lengths: tuple[int, ...] | None = None
    """The prefix lengths a decision may stop after (default 1, 2, 4, .. below K)."""
    stop_init: float = 0.05
    """The fresh stop head's probability of stopping at each of them (0: never, so nothing to learn from)."""
    stop_reads: Literal["next", "drawn"] = "drawn"
    """What the stop head reads to stop after i ids: "drawn", the state id i was drawn from and id i (decided
    before the next pass, so i passes), or "next", the state of id i + 1 (one more pass where it stops)."""
    token_cost: float = RLConfig.token_cost
    """λ: each decision pays λ k / K for its k ids (with --adaptive-depth)."""
    cost_solved_groups: bool = RLConfig.cost_solved_groups
    """With --token-cost, also train on the groups that all succeed (the cost alone moves them: stop earlier);
    --no-cost-solved-groups: only on groups whose successes differ."""
    stop_lr: float = RLConfig.stop_lr
    """Learning rate of the stop head (with --adaptive-depth)."""
    max_steps: int | None = None
    """Simulator steps per episode, in fine-tuning and evaluation (default: the agent's bc_oat evaluation cap,
    else the suite's; --quick: 48)."""
    eval_episodes: int = 100
    """Evaluation episodes per task, before and after (the same seeds)."""
    eval_every: int = 0
    """Also evaluate every so many iterations, for the curve (0: only before and after)."""
    curve_episodes: int = 50
    """Episodes per task of those evaluations (the first of the same fixed episodes)."""
    seed: int = 0
    """Seeds the training episodes and the updates (the evaluation episodes follow the agent's bc_oat seed)."""
    num_envs_eval: int | None = None
    """Envs stepped together in the evaluations (default: the agent's bc_oat setting, else 8)."""
    device: str = "cpu"
    """Where the policy acts and learns: cpu or cuda[:N] (the envs and the decoding step on the CPU)."""
    logger: str = "csv"
    """TorchRL logger: csv, tensorboard or wandb (the latter two if installed)."""
    resume: bool = False
    """Continue a killed fine-tuning from its checkpoint (else an existing checkpoint is overwritten)."""
    quick: bool = False
    """A ~1-minute smoke run (2 iterations of 4 trajectories, 1 evaluation episode, no env processes);
    numbers not meaningful."""


def main(args: Args) -> dict:
    start = time.perf_counter()
    try:
        agent, device = load_agent(args.checkpoint), resolve_device(args.device)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"--checkpoint / --device: {err}") from None
    if not isinstance(agent, TokenAgent):
        raise SystemExit(f"--checkpoint {args.checkpoint}: a continuous ChunkAgent; RL here acts in token space")
    if args.token_cost and not args.adaptive_depth:
        raise SystemExit("--token-cost charges the ids of a policy that chooses how many: pass --adaptive-depth")
    run = Path(args.checkpoint).parent if Path(args.checkpoint).is_file() else Path(args.checkpoint)
    tok, policy, bc = agent.tokenizer, agent.policy.to(device), agent.meta
    if args.adaptive_depth:
        if not tok.prefix_decodable:
            raise SystemExit(f"--adaptive-depth needs a prefix-decodable tokenizer; {tok.kind} decodes only "
                             f"{list(tok.prefix_lengths)} ids")
        lengths = args.stop_lengths or default_lengths(policy.num_tokens)[:-1]
        try:
            learner = policy.with_stop_head(lengths, args.stop_init, args.stop_reads)
        except ValueError as err:
            raise SystemExit(f"--adaptive-depth: {err}") from None
    eval_seed, eval_envs = bc.get("seed", 0), args.num_envs_eval or bc.get("num_envs", 8)
    task_set = agent.tasks
    tasks = task_set if args.tasks is None else resolve_tasks(agent.suite, args.tasks)
    args.max_steps = args.max_steps or bc.get("max_steps") or (QUICK_MAX_STEPS if args.quick else None)
    if args.quick:
        args.iterations, args.group_size, args.num_envs, args.trajs_per_iter = 2, 2, 2, 4
        args.eval_episodes = args.curve_episodes = 1
    options = {f.name: getattr(args, f.name) for f in fields(RLConfig) if hasattr(args, f.name)}
    options["parallel"] = not args.quick  # quick: no env processes (as bc_oat.py --quick)
    try:
        cfg = RLConfig(**options, max_seconds=60 * args.minutes)
    except ValueError as err:
        raise SystemExit(str(err)) from err
    k = cfg.num_tokens or tok.num_tokens
    if args.adaptive_depth and k != tok.num_tokens:
        raise SystemExit(f"--adaptive-depth decides how many of the K = {tok.num_tokens} ids to write: leave "
                         f"--num-tokens unset (got {k})")
    depth = f"-depth{args.token_cost:g}" if args.adaptive_depth else ""
    out = Path(args.out or run / f"rl-{args.algo}-k{k}{depth}-seed{args.seed}")
    out.mkdir(parents=True, exist_ok=True)
    logger = get_logger(args.logger, logger_name=str(out / "logs"), experiment_name="rl_finetune")
    torch.manual_seed(args.seed)

    def evaluate(name: str, episodes: int) -> dict:
        path = out / "eval" / f"{name}.json"
        if path.exists():
            return json.loads(path.read_text())
        current = TokenAgent(tok, policy, suite=agent.suite, tasks=task_set, num_exec=agent.num_exec)
        result = evaluate_agent(current, tasks, prefix=k, episodes_per_task=episodes, num_envs=eval_envs,
                                max_steps=cfg.max_steps, seed=eval_seed, parallel=cfg.parallel,
                                collector=args.collector, workers=args.workers, ray_address=args.ray_address)
        if name in ("before", "after"):
            report.write_json(path, result)
        return result

    # 1. before, 2. fine-tune (checkpointed every iteration), 3. after — on the same episodes
    before = evaluate("before", args.eval_episodes)  # the BC policy, as it was trained
    print(f"before: success {before['success']:.3f} on {before['episodes']} episodes")
    if args.adaptive_depth:  # from here on the policy with its stop head learns
        policy = learner
        agent = TokenAgent(tok, policy, suite=agent.suite, tasks=task_set, num_exec=agent.num_exec, meta=agent.meta)
    policy_path = out / "policy.pt"
    if policy_path.exists():
        policy, record = TokenPolicy.load(policy_path).to(device), json.loads((out / "record.json").read_text())
    else:
        record = finetune(agent, cfg, tasks, seed=args.seed, checkpoint=out / "rl.ckpt", resume=args.resume,
                          logger=logger, eval_every=args.eval_every,
                          evaluate=lambda p: evaluate("curve", args.curve_episodes)["success"])  # in place
        report.write_json(out / "record.json", record)
        policy.save(policy_path)
        TokenAgent(tok, policy, suite=agent.suite, tasks=agent.tasks, num_exec=agent.num_exec,
                   meta={**agent.meta, "rl": asdict(cfg)}).save(out / "agent.pt")
    after = evaluate("after", args.eval_episodes)
    print(f"after:  success {after['success']:.3f}, {after['mean_tokens']:.2f} ids per decision "
          f"({record['env_steps']} env steps, {record['iteration']} "
          f"iterations, {record['seconds']:.0f} s of fine-tuning)")

    results = {
        "success_before": before["success"], "success_after": after["success"],
        "success_before_by_task": before["success_by_task"], "success_after_by_task": after["success_by_task"],
        "mean_ids_before": before["mean_tokens"], "mean_ids_after": after["mean_tokens"],
        "episodes": after["episodes"], "env_steps": record["env_steps"], "train_episodes": record["episodes"],
        "iterations": record["iteration"], "finetune_s": record["seconds"], "wall_s": time.perf_counter() - start,
        "curve": [{"env_steps": 0, "success": before["success"], "episodes": before["episodes"]}]
                 + [{**e, "episodes": args.curve_episodes * len(tasks)} for e in record["evals"]]
                 + [{"env_steps": record["env_steps"], "success": after["success"], "episodes": after["episodes"]}],
        "train_curve": [{"env_steps": h["env_steps"], "success": h["train_success"], "ids": h.get("train_ids")}
                        for h in record["history"]],
        "config": {**asdict(args), "rl": asdict(cfg), "bc": bc}, "versions": package_versions(),
    }
    report.write_json(out / "results.json", results)
    report.write_text(out / "results.md", report.rl_table(results))
    report.plot_rl_curve(results, out / "success_curve.png")
    print(report.rl_table(results))
    print(f"results -> {out / 'results.json'} ({results['wall_s']:.0f} s)")
    return results


if __name__ == "__main__":
    use_forkserver()  # multiproc workers start from one import, not one each
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
