"""Scaling measurements: RL collection throughput and evaluation wall time per collection engine and worker
count, and data-parallel tokenizer training (torchrun, 2 ranks x 1 thread) against one process x 2 threads.

    python recipes/benchmark_scaling.py --agent runs/metaworld-mt4-oat-seed0/agent.pt      # everything
    python recipes/benchmark_scaling.py --agent RUN --parts collect                          # one part
    python recipes/benchmark_scaling.py --agent RUN --quick --out /tmp/scaling               # a smoke run

``collect``: the RL collector (:func:`torchrl_oat.collectors.make_collector`) of ``--num-envs`` envs (GRPO
groups of ``--group-size``) over ``--batches`` batches of ``--num-envs`` complete trajectories, after its
start-up (the workers' processes and envs, and the first batch, timed apart; the first multiproc configuration
also starts the fork server, :func:`~torchrl_oat.collectors.use_forkserver`); simulator steps per second of
collection alone (no updates). ``eval``: ``evaluate_agent`` of
``--eval-episodes`` fixed episodes per task at the agent's full prefix. ``ddp``: ``train_tokenizer.py`` for
``--ddp-steps`` steps, one process with 2 threads and ``torchrun --nproc-per-node 2`` (1 thread each), per
seed, reporting steps/s and the validation MSE by prefix. ``update``: the learner's side of an iteration, one
``ppo_update`` (RLConfig's epochs and minibatch) on a collected batch of 64 trajectories (PPO's default iteration),
in seconds per decision — with ``collect``'s per-worker rate, what an estimate for more workers needs. Each
part writes ``OUT/<part>.json`` (skipped when it exists) and the whole ``OUT/scaling.md``.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import tyro

from torchrl_oat import keys, metrics, report
from torchrl_oat.agent import load_agent
from torchrl_oat.collectors import make_collector, use_forkserver
from torchrl_oat.demos import load_demos
from torchrl_oat.envs import DEFAULT_MAX_STEPS
from torchrl_oat.evaluation import evaluate_agent
from torchrl_oat.objectives import TokenPPOLoss
from torchrl_oat.rl import RLConfig, ppo_update, rollout_factories, trajectory_stats
from torchrl_oat.rl_config import ALGO_DEFAULTS
from torchrl_oat.tokenizers import load_tokenizer
from torchrl_oat.windows import DemoWindows


@dataclass
class Args:
    agent: str
    """A bc_oat.py agent file or run directory (the policy that acts)."""
    out: str = "runs/scaling"
    """Output directory."""
    parts: tuple[str, ...] = ("collect", "eval", "update", "ddp")
    """Which measurements to run."""
    engines: tuple[str, ...] = ("local", "multiproc", "ray")
    """Collection engines."""
    workers: tuple[int, ...] = (2, 4, 8)
    """Worker counts for multiproc and ray (local steps one process per env)."""
    num_envs: int = 16
    """Envs stepped together (the RL default)."""
    group_size: int = 2
    """GRPO group size (divides num_envs / workers for every worker count)."""
    batches: int = 4
    """Timed collection batches per configuration."""
    eval_episodes: int = 50
    """Evaluation episodes per task."""
    eval_envs: int = 8
    """Evaluation envs (bc_oat.py's default)."""
    eval_prefixes: tuple[int, ...] = (1, 2, 4, 8)
    """Prefixes the evaluation part evaluates, one after another (bc_oat.py's default)."""
    demos: str = "runs/demos/metaworld-mt4-50-seed0"
    """Demos for the ddp part."""
    tokenizer: str = "oat"
    """Tokenizer kind of the ddp part."""
    ddp_steps: int = 800
    """Tokenizer training steps of the ddp part."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the ddp part."""
    max_steps: int | None = None
    """Simulator steps per episode (default: the suite's)."""
    quick: bool = False
    """A smoke run: 2 workers, tiny budgets; numbers not meaningful."""


def collect_rate(agent, engine: str, workers: int, args: Args) -> dict:
    cfg = RLConfig(num_envs=args.num_envs, group_size=args.group_size, trajs_per_iter=args.num_envs,
                   collector=engine, workers=workers, max_steps=args.max_steps, progress=False)
    decisions = -(-(cfg.max_steps or DEFAULT_MAX_STEPS[agent.suite]) // agent.num_exec)
    start = time.perf_counter()
    collector = make_collector(rollout_factories(agent, agent.tasks, cfg), agent.actor(),
                               trajs_per_batch=cfg.trajs_per_iter, collector=engine, workers=workers,
                               group=cfg.group_size, max_traj_len=decisions)
    steps, tick = 0, None
    try:
        for i, batch in enumerate(collector):
            if i == 0:  # start-up: the workers' processes, their envs, the first batch
                warmup, tick = time.perf_counter() - start, time.perf_counter()
                continue
            steps += trajectory_stats(batch)["env_steps"]
            collector.update_policy_weights_()  # what an RL iteration pays for its weights
            if i == args.batches:
                break
        seconds = time.perf_counter() - tick
    finally:
        collector.shutdown()
    return {"engine": engine, "workers": workers, "env_steps": steps, "seconds": seconds,
            "steps_per_s": steps / seconds, "startup_s": warmup}


def update_time(agent, args: Args) -> dict:
    cfg = RLConfig(num_envs=args.num_envs, group_size=args.group_size, max_steps=args.max_steps, progress=False,
                   trajs_per_iter=4 if args.quick else ALGO_DEFAULTS["ppo"]["trajs_per_iter"])
    decisions = -(-(cfg.max_steps or DEFAULT_MAX_STEPS[agent.suite]) // agent.num_exec)
    collector = make_collector(rollout_factories(agent, agent.tasks, cfg), agent.actor(),
                               trajs_per_batch=cfg.trajs_per_iter, max_traj_len=decisions)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    batch.set("advantage", torch.randn(batch.numel(), 1))  # the update's cost does not depend on the values
    policy = agent.policy.train(False)
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.0)  # lr 0: time the step, leave the policy alone
    tick = time.perf_counter()
    figures = ppo_update(TokenPPOLoss(policy), optimizer, batch, cfg)
    seconds = time.perf_counter() - tick
    return {"decisions": batch.numel(), "env_steps": trajectory_stats(batch)["env_steps"], "seconds": seconds,
            "updates": figures["updates"], "seconds_per_decision": seconds / batch.numel()}


def eval_time(agent, engine: str, workers: int, args: Args, out: Path) -> dict:
    """``evaluate_agent`` at each of ``--eval-prefixes`` one after another, as ``bc_oat.py`` runs them (cached per
    engine and worker count in ``<out>/eval/``, so an interrupted benchmark resumes)."""
    path = out / "eval" / f"{engine}-{workers}.json"
    if path.exists():
        return json.loads(path.read_text())
    by_prefix = {}
    for k in args.eval_prefixes:
        r = evaluate_agent(agent, prefix=k, episodes_per_task=args.eval_episodes, num_envs=args.eval_envs,
                           collector=engine, workers=workers, max_steps=args.max_steps, progress=False)
        by_prefix[str(k)] = {"seconds": r["seconds"], "env_steps": r["env_steps"], "success": r["success"],
                             "episodes": r["episodes"]}
    seconds = sum(r["seconds"] for r in by_prefix.values())
    steps = sum(r["env_steps"] for r in by_prefix.values())
    row = {"engine": engine, "workers": workers, "episodes": next(iter(by_prefix.values()))["episodes"],
           "seconds": seconds, "env_steps": steps, "steps_per_s": steps / seconds, "by_prefix": by_prefix}
    report.write_json(path, row)
    return row


def ddp_runs(args: Args, out: Path) -> list[dict]:
    windows = DemoWindows(load_demos(args.demos), seed=0)
    rows = []
    for seed in args.seeds:
        for ranks in (1, 2):
            path = out / "ddp" / f"{args.tokenizer}-ranks{ranks}-seed{seed}" / "tok.pt"
            head = [sys.executable] if ranks == 1 else [sys.executable, "-m", "torch.distributed.run",
                                                         "--standalone", "--nproc-per-node", "2"]
            env = {**os.environ, "OMP_NUM_THREADS": "1" if ranks == 2 else "2"}
            if not path.exists():
                cmd = [*head, "recipes/train_tokenizer.py", "--tokenizer", args.tokenizer, "--demos", args.demos,
                       "--out", str(path), "--steps", str(args.ddp_steps), "--seed", str(seed)]
                if args.quick:
                    cmd.append("--quick")
                subprocess.run(cmd, check=True, env=env, capture_output=True)
            tok = load_tokenizer(path)
            x = tok.normalizer.normalize(windows.val[keys.ACTION_CHUNK_KEY])
            log = path.parent / "logs" / path.stem / "scalars" / f"tokenizer_{args.tokenizer}"
            rates = sorted(float(r[1]) for r in csv.reader(open(log / "steps_per_s.csv")))
            losses = [float(r[1]) for r in csv.reader(open(log / "mse.csv"))]
            rows.append({"seed": seed, "ranks": ranks, "steps_per_s": rates[len(rates) // 2],
                         "val_mse_by_prefix": metrics.mse_by_prefix(tok, x), "train_mse_curve": losses})
    return rows


def table(results: dict) -> str:
    lines = [f"Machine: {report.cpu_name(results['machine'])}; agent {results['config']['agent']}.", ""]
    if "collect" in results:
        lines += ["| engine | workers | simulator steps/s | start-up s |", "|---|---|---|---|"]
        lines += [f"| {r['engine']} | {r['workers']} | {r['steps_per_s']:.0f} | {r['startup_s']:.1f} |"
                  for r in results["collect"]]
        lines.append("")
    if "eval" in results:
        ks = list(results["eval"][0]["by_prefix"]) if results["eval"] else []
        lines += [f"| engine | workers | episodes per k | wall s, k = {' / '.join(ks)} | wall s, all | steps/s |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {r['engine']} | {r['workers']} | {r['episodes']} | "
                  + " / ".join(f"{p['seconds']:.1f}" for p in r["by_prefix"].values())
                  + f" | {r['seconds']:.1f} | {r['steps_per_s']:.0f} |" for r in results["eval"]]
        lines.append("")
    if "update" in results:
        u = results["update"]
        lines += [f"Update: {u['updates']} gradient steps over {u['decisions']} decisions ({u['env_steps']} "
                  f"simulator steps) in {u['seconds']:.2f} s ({1000 * u['seconds_per_decision']:.2f} ms a decision).",
                  ""]
    if "ddp" in results:
        lines += ["| seed | ranks x threads | steps/s | val MSE k=1 / 2 / 4 / 8 |", "|---|---|---|---|"]
        lines += [f"| {r['seed']} | {'2 x 1' if r['ranks'] == 2 else '1 x 2'} | {r['steps_per_s']:.1f} | "
                  + " / ".join(f"{v:.4f}" for v in r["val_mse_by_prefix"].values()) + " |" for r in results["ddp"]]
    return "\n".join(lines) + "\n"


def main(args: Args) -> dict:
    if args.quick:
        args.workers, args.batches, args.num_envs, args.group_size, args.max_steps = (2,), 1, 4, 2, 24
        args.eval_episodes, args.eval_envs, args.eval_prefixes, args.ddp_steps, args.seeds = 1, 4, (1, 8), 5, (0,)
    unknown = set(args.parts) - {"collect", "eval", "update", "ddp"}
    if unknown:
        raise SystemExit(f"--parts: unknown {sorted(unknown)} (collect, eval, update, ddp)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    agent = load_agent(args.agent)
    results = {"machine": report.machine(), "config": asdict(args)}
    for part in args.parts:
        path = out / f"{part}.json"
        if path.exists():
            results[part] = json.loads(path.read_text())
            continue
        # local steps one process per env: its "workers" are its envs
        envs = args.num_envs if part == "collect" else args.eval_envs
        configs = [(e, w) for e in args.engines for w in ((envs,) if e == "local" else args.workers)]
        if part == "collect":
            results[part] = [collect_rate(agent, e, w, args) for e, w in configs]
        elif part == "eval":
            results[part] = [eval_time(agent, e, w, args, out) for e, w in configs]
        elif part == "update":
            results[part] = update_time(agent, args)
        else:
            results[part] = ddp_runs(args, out)
        report.write_json(path, results[part])
        print(table(results))
    report.write_json(out / "scaling.json", results)
    report.write_text(out / "scaling.md", table(results))
    print(table(results))
    return results


if __name__ == "__main__":
    use_forkserver()  # multiproc workers start from one import, not one each
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(2)
    main(tyro.cli(Args))
