"""The main job: demos → tokenizer → token policy → closed-loop evaluation per prefix length, on MetaWorld MT4.

    python recipes/bc_oat.py                       # the default run (OAT, 50 demos per task)
    python recipes/bc_oat.py --tokenizer bin       # the same recipe with another tokenizer (or none)
    python recipes/bc_oat.py --quick --out /tmp/x  # a ~2-minute smoke run (its numbers are not meaningful)

Every stage writes its output atomically into the run directory and is skipped when that output exists;
``--resume`` continues a killed training stage from its checkpoint. ``agent.pt`` is the trained agent in one
file (:func:`torchrl_oat.agent.load_agent`; ``rl_finetune.py --checkpoint`` takes it). ``results.json``,
``results.md`` and ``success_latency.png`` summarise the run. ``torchrun --nproc-per-node N recipes/bc_oat.py``
trains the tokenizer and the policy data-parallel (the batches split over the ranks); rank 0 alone writes
files and evaluates.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import tyro
from torchrl.envs.utils import ExplorationType
from torchrl.record.loggers import get_logger

from torchrl_oat import distributed, keys, metrics, report
from torchrl_oat.agent import ChunkAgent, TokenAgent
from torchrl_oat.bc import TRAIN_DEFAULTS, train_policy
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.collectors import use_forkserver
from torchrl_oat.config import make_config, parse_fields
from torchrl_oat.demos import check_observation_size, ensure_demos, load_demos, package_versions
from torchrl_oat.device import module_device, use_bf16
from torchrl_oat.envs import QUICK_MAX_STEPS
from torchrl_oat.evaluation import evaluate_agent
from torchrl_oat.latency import latency_by_prefix
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.open_loop import open_loop_error
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.policy_config import TokenPolicyConfig
from torchrl_oat.tokenizer_training import quick_fields, train_config, train_tokenizer
from torchrl_oat.tokenizers import REGISTRY, load_tokenizer
from torchrl_oat.tokenizers.factory import KINDS, PAPER_OBJECTIVES
from torchrl_oat.training import TrainConfig, checkpoint_seconds
from torchrl_oat.windows import HORIZON, NUM_EXEC, DemoWindows

QUICK_BATCH = 32
"""Policy batch of a --quick run (a smoke run: 256-window batches of 128 Bin ids took most of its time)."""


@dataclass
class Args:
    suite: str = "metaworld"
    """metaworld, robosuite or dm_control."""
    tasks: str = "mt4"
    """A task set (mt4; robomimic, all; scripted) or a comma-separated list of tasks."""
    demos_per_task: int = 50
    """Successful expert demonstrations per task (the paper's setting: 50)."""
    demo_styles: int = 1
    """Expert strategies per task: N > 1 trains on multimodal demos (metaworld; see generate_demos.py --styles)."""
    tokenizer: str = "oat"
    """oat, oatx, quest, faster, bin, fast, or none (a continuous chunk-regression policy, same encoder and
    budget)."""
    tokenizer_fields: str = ""
    """Tokenizer config overrides, ``field=value,...`` (e.g. ``patch_steps=8,levels=3`` for a 24-token FASTER;
    the run directory does not name them: pass --out)."""
    objective: str = "default"
    """default (the package's) or reference (the paper's: OAT's one prefix per sample, k uniform over {1, 2, 4, 8};
    FASTER's L1 losses)."""
    tokenizer_steps: int | None = None
    """Tokenizer training steps (default: the kind's CPU-sized default)."""
    policy_steps: int = TRAIN_DEFAULTS["steps"]
    """Policy training steps (batch 256)."""
    block_size: int = 1
    """Token policy: ids predicted per forward pass (block-wise autoregressive decoding; divides K)."""
    policy_fields: str = ""
    """Token policy config overrides, ``field=value,...`` (``TokenPolicyConfig``: e.g. ``dropout=0.1,depth=2``;
    applied when the policy trains; the run directory does not name them: pass --out)."""
    code_smoothing: float = 0.0
    """ε: the token policy's targets put this share on ids whose FSQ codes lie near the demo's (oat, oatx, quest;
    0: plain cross-entropy)."""
    eval_episodes: int = 50
    """Evaluation episodes per task, for each prefix length."""
    prefixes: tuple[int, ...] = (1, 2, 4, 8)
    """Prefix lengths k to evaluate (prefix-decodable tokenizers; the others are evaluated at their full length)."""
    num_envs: int = 8
    """Envs stepped together during evaluation (ParallelEnv workers)."""
    max_steps: int | None = None
    """Simulator steps per evaluation episode (default: the suite's cap; --quick: 48)."""
    collector: str = "local"
    """Evaluation engine: local (waves of a ParallelEnv), multiproc (TorchRL's multi-process collector) or ray
    (TorchRL's RayCollector); the same fixed episodes under each."""
    workers: int = 2
    """Evaluation processes / Ray actors for --collector multiproc / ray (they share the --num-envs envs)."""
    balance_tasks: bool | None = None
    """Training batches weigh every task the same (default: when the tasks' window counts differ by over 2x,
    e.g. dm_control's scripted set; MetaWorld MT4 stays uniform over windows)."""
    num_exec: int = NUM_EXEC
    """Actions executed per decision (of the 32 in a chunk). On a finished run, another value evaluates the same
    agent again into files of its own (``eval/k8-exec8.json``, ``results-exec8.json``)."""
    greedy: bool = False
    """Evaluate with argmax ids (TorchRL DETERMINISTIC) instead of sampling (temperature 1, top-k 10, the paper)."""
    greedy_after: int | None = None
    """Evaluate drawing only the first m ids of each decision, the later ones by argmax (coarse-to-fine decoding;
    default: all drawn)."""
    seed: int = 0
    """Seeds the demos, training and the evaluation episodes."""
    device: str = "cpu"
    """Where the tokenizer and the policy train and decide: cpu or cuda[:N] (the simulators step on the CPU)."""
    bf16: bool | None = None
    """bf16 autocast for training (default: where the CPU or GPU computes bf16 natively, fp32 elsewhere)."""
    logger: str = "csv"
    """TorchRL logger: csv, tensorboard or wandb (the latter two if installed)."""
    out: str | None = None
    """Run directory (default runs/<suite>-<tasks>-<tokenizer>-seed<seed>)."""
    demos_dir: str | None = None
    """Where the demos live (default runs/demos/<suite>-<tasks>-<n>-seed<seed>, shared between runs)."""
    resume: bool = False
    """Continue a killed training stage from its checkpoint (else an existing checkpoint is overwritten)."""
    quick: bool = False
    """A smoke run (tiny demos, models, budgets, 1 short episode per task in-process); numbers not meaningful."""


def main(args: Args) -> dict:
    start, machine = time.perf_counter(), report.machine()  # before the latency stage sets 1 thread
    if args.tokenizer not in (*KINDS, "none"):
        raise SystemExit(f"--tokenizer must be one of {', '.join(KINDS)}, none; got {args.tokenizer!r}")
    if args.objective not in ("default", "reference"):
        raise SystemExit(f"--objective must be default or reference, got {args.objective!r}")
    if args.objective == "reference" and args.tokenizer not in PAPER_OBJECTIVES:
        raise SystemExit(f"--objective reference applies to --tokenizer {' or '.join(PAPER_OBJECTIVES)}, not "
                         f"{args.tokenizer!r}")
    if args.block_size != 1 and args.tokenizer == "none":
        raise SystemExit("--block-size applies to token policies, not --tokenizer none")
    try:
        tok_fields = parse_fields(args.tokenizer_fields)
    except ValueError as err:
        raise SystemExit(f"--tokenizer-fields: {err}") from None
    try:
        policy_fields = parse_fields(args.policy_fields)
        make_config(TokenPolicyConfig, None, policy_fields, "the token policy")
    except ValueError as err:
        raise SystemExit(f"--policy-fields: {err}") from None
    if args.greedy_after is not None and (args.tokenizer == "none" or args.greedy or args.greedy_after < 0):
        raise SystemExit("--greedy-after takes a count of ids >= 0, for a token policy sampling its ids (not with "
                         f"--tokenizer none or --greedy); got {args.greedy_after} with --tokenizer {args.tokenizer}"
                         + (" --greedy" if args.greedy else ""))
    if policy_fields and args.tokenizer == "none":
        raise SystemExit("--policy-fields applies to token policies, not --tokenizer none")
    if args.code_smoothing and (args.tokenizer == "none" or not REGISTRY[args.tokenizer].lattice_ids):
        lattice = ", ".join(kind for kind in KINDS if REGISTRY[kind].lattice_ids)
        raise SystemExit(f"--code-smoothing needs FSQ ids ({lattice}), not --tokenizer {args.tokenizer}")
    if not 0.0 <= args.code_smoothing <= 1.0:
        raise SystemExit(f"--code-smoothing must lie in [0, 1], got {args.code_smoothing}")
    if not 1 <= args.num_exec <= HORIZON:
        raise SystemExit(f"--num-exec must lie in [1, {HORIZON}] (the actions of a chunk), got {args.num_exec}")
    try:
        device = distributed.init(args.device)  # joins torchrun's process group when started by torchrun
    except ValueError as err:
        raise SystemExit(f"--device: {err}") from None
    main_rank = distributed.is_main()  # the one process that writes files and evaluates
    if args.quick:
        args.demos_per_task, args.eval_episodes, args.num_envs = 2, 1, 4
        args.max_steps = args.max_steps or QUICK_MAX_STEPS
        args.tokenizer_steps = args.tokenizer_steps or 20  # budgets given on the command line are kept
        args.policy_steps = 20 if args.policy_steps == TRAIN_DEFAULTS["steps"] else args.policy_steps
    tasks_name = args.tasks.replace(",", "+")
    run_name = (args.tokenizer + ("-reference" if args.objective == "reference" else "")
                + (f"-b{args.block_size}" if args.block_size != 1 else ""))
    styled = f"-styles{args.demo_styles}" if args.demo_styles > 1 else ""
    out = Path(args.out or f"runs/{args.suite}-{tasks_name}{styled}-{run_name}-seed{args.seed}"
                           + ("-quick" if args.quick else ""))
    demos_dir = Path(args.demos_dir or f"runs/demos/{args.suite}-{tasks_name}-{args.demos_per_task}-seed{args.seed}"
                                       + styled)
    out.mkdir(parents=True, exist_ok=True)
    logger = get_logger(args.logger, logger_name=str(out / "logs"), experiment_name="bc_oat") if main_rank else None

    # 1. demos, shared between runs: the first run generates them (others started beside it wait for it); under
    # torchrun rank 0 does, and the other ranks read them
    demos = ensure_demos(args.suite, args.tasks, episodes=args.demos_per_task, out=demos_dir, seed=args.seed,
                         styles=args.demo_styles) if main_rank else None
    distributed.barrier()
    if demos is None:
        demos = load_demos(demos_dir)
    meta = demos.meta
    if meta.get("styles", 1) != args.demo_styles:
        raise SystemExit(f"{demos_dir} holds demos with {meta.get('styles', 1)} styles, not --demo-styles "
                         f"{args.demo_styles}: pass another --demos-dir")
    try:  # before any training: an agent of other observations could not be evaluated
        check_observation_size(demos, demos_dir)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    print(f"demos: {meta['num_episodes']} episodes, {meta['num_transitions']} transitions in {demos_dir}")
    torch.manual_seed(args.seed)  # after the demos: a run that generates them trains as one that loads them
    windows = DemoWindows(demos, seed=args.seed, balance_tasks=args.balance_tasks)
    small = {"width": 32, "depth": 1} if args.quick else {}
    # training seconds per stage, kept across resumed runs (a skipped stage keeps the time it took, a resumed
    # one adds the time its checkpoint holds)
    seconds_path = out / "train_seconds.json"
    seconds = json.loads(seconds_path.read_text()) if seconds_path.exists() else {}
    trained = False  # whether this call trains a stage (then it writes the agent file)

    # 2. tokenizer
    tok, tok_summary = None, {"kind": "none", "num_tokens": None}
    if args.tokenizer != "none":
        tok_path = out / "tokenizer.pt"
        if tok_path.exists():
            tok = load_tokenizer(tok_path)
            tok = tok.to(device) if tok.learned else tok
        else:
            reference = PAPER_OBJECTIVES[args.tokenizer] if args.objective == "reference" else {}
            overrides = {"bf16": args.bf16} | ({"steps": args.tokenizer_steps} if args.tokenizer_steps else {})
            model = quick_fields(args.tokenizer) if args.quick else {}
            model |= reference  # the kind's config fields
            model |= tok_fields
            tick = time.perf_counter() - (checkpoint_seconds(out / "tokenizer.ckpt") if args.resume else 0.0)
            tok = train_tokenizer(args.tokenizer, windows, cfg=train_config(args.tokenizer, **overrides),
                                  checkpoint=out / "tokenizer.ckpt", resume=args.resume, logger=logger,
                                  device=device, **model)
            seconds["tokenizer"], trained = time.perf_counter() - tick, True
            if main_rank:
                tok.save(tok_path)
                report.write_json(seconds_path, seconds)
        val_x = tok.normalizer.normalize(windows.val[keys.ACTION_CHUNK_KEY].to(module_device(tok)))
        mse = metrics.mse_by_prefix(tok, val_x)
        executed = metrics.mse_by_prefix(tok, val_x, steps=args.num_exec)
        tok_summary = {"kind": tok.kind, "num_tokens": tok.num_tokens, "vocab_size": tok.vocab_size,
                       "tokens_per_chunk": metrics.token_stats(tok, val_x)["tokens_per_chunk"],
                       "val_mse_by_prefix": mse, "val_executed_mse_by_prefix": executed}
        print(f"tokenizer {tok.kind}: K={tok.num_tokens}, V={tok.vocab_size}; validation MSE by prefix: "
              + metrics.format_by_prefix(mse))
        print(f"  on the {args.num_exec} executed actions: "
              + metrics.format_by_prefix(executed))
        if args.greedy_after is not None and args.greedy_after > tok.num_tokens:
            raise SystemExit(f"--greedy-after {args.greedy_after} exceeds the tokenizer's {tok.num_tokens} ids")

    # 3. policy
    policy_cls = ChunkPolicy if tok is None else TokenPolicy
    policy_path = out / "policy.pt"
    if policy_path.exists():
        policy = policy_cls.load(policy_path).to(device)
    else:
        cfg = TrainConfig(**{**TRAIN_DEFAULTS, "steps": args.policy_steps, "bf16": args.bf16,
                             **({"warmup": 5} if args.quick else {})})
        tick = time.perf_counter() - (checkpoint_seconds(out / "policy.ckpt") if args.resume else 0.0)
        blocks = {"block_size": args.block_size} if args.block_size != 1 else {}
        batch = {"batch_size": QUICK_BATCH} if args.quick else {}
        policy = train_policy(windows, tok, cfg=cfg, checkpoint=out / "policy.ckpt", resume=args.resume,
                              logger=logger, device=device, code_smoothing=args.code_smoothing, **small, **blocks,
                              **batch, **policy_fields)
        seconds["policy"], trained = time.perf_counter() - tick, True
        if main_rank:
            policy.save(policy_path)
            report.write_json(seconds_path, seconds)
    if not main_rank:  # training is over: rank 0 alone evaluates and reports
        distributed.shutdown()
        return {}

    # the trained agent as one file: policy, tokenizer, and what an env needs to serve it
    contract = {"suite": args.suite, "tasks": meta["tasks"], "num_exec": args.num_exec, "meta": asdict(args)}
    agent = ChunkAgent(policy, **contract) if tok is None else TokenAgent(tok, policy, **contract)
    if trained or not (out / "agent.pt").exists():  # a later evaluation (another --num-exec) leaves it as trained
        agent.save(out / "agent.pt")

    # 4. closed-loop evaluation per prefix length, and latency at batch 1
    prefixes = (metrics.prefix_lengths_for(tok, args.prefixes) if tok is not None else []) or [None]
    exploration = ExplorationType.DETERMINISTIC if args.greedy else ExplorationType.RANDOM
    variant = "-greedy" if args.greedy else "" if args.greedy_after is None else f"-greedy-after{args.greedy_after}"
    if args.num_exec != NUM_EXEC:  # another execution of the same decisions: its own files, beside the default's
        variant += f"-exec{args.num_exec}"
    evals = {}
    for k in prefixes:
        name = str(k or (tok.num_tokens if tok is not None else "chunk"))
        path = out / "eval" / f"k{name}{variant}.json"
        if path.exists():
            evals[name] = json.loads(path.read_text())
        else:
            evals[name] = evaluate_agent(
                agent, prefix=k, episodes_per_task=args.eval_episodes, num_envs=args.num_envs, seed=args.seed,
                max_steps=args.max_steps, exploration=exploration, greedy_after=args.greedy_after,
                collector=args.collector, workers=args.workers,
                parallel=not args.quick)  # quick: no env processes
            report.write_json(path, evals[name])
        logger.log_scalar("eval/success", evals[name]["success"], step=int(k or 0))
        print(f"k={name}: success {evals[name]['success']:.3f} "
              f"({', '.join(f'{t} {s:.2f}' for t, s in evals[name]['success_by_task'].items())})")
    # open loop: the agent's chunks against the expert's on the validation windows (seconds, no simulator)
    units = ActionNormalizer.fit(windows.train_actions)
    open_loop = {name: open_loop_error(agent, windows.val, normalizer=units, prefix=k, exploration=exploration,
                                       greedy_after=args.greedy_after, seed=args.seed)
                 for name, k in zip(evals, prefixes, strict=True)} if windows.val.shape[0] else {}
    obs = windows.val[:1].select(keys.OBS_HISTORY, keys.TASK)
    torch.set_num_threads(1)  # batch-1 decisions are op-overhead bound: one thread is fastest here
    latency = latency_by_prefix({name: (agent, k) for name, k in zip(evals, prefixes, strict=True)}, obs,
                                **({"rounds": 1, "repeats": 3} if args.quick else {"rounds": 5}))

    results = {
        "success_by_prefix": {k: e["success"] for k, e in evals.items()},
        "success_by_prefix_by_task": {k: e["success_by_task"] for k, e in evals.items()},
        "episodes_by_prefix": {k: e["episodes"] for k, e in evals.items()},
        "latency_ms_by_prefix": latency,
        "open_loop_by_prefix": open_loop,
        "expert_success": meta["expert_success"],
        "tokens_per_chunk": tok_summary["tokens_per_chunk"] if tok is not None else None,
        "decode_failures": {k: e["decode_failures"] for k, e in evals.items()},
        "eval_env_steps": sum(e["env_steps"] for e in evals.values()),
        "tokenizer": tok_summary,
        "wall_s": time.perf_counter() - start,
        "train_seconds": seconds,
        "policy_steps": args.policy_steps,
        "balanced_tasks": windows.balance_tasks,
        "config": asdict(args),
        "versions": package_versions(),
        "machine": machine,
        "bf16": use_bf16(args.bf16, device),
        "ranks": distributed.world_size(),
    }
    # another decoding or execution of the same run reports beside the default one, never over it
    path = out / f"results{variant}.json"
    report.write_json(path, results)
    report.write_text(path.with_suffix(".md"), report.results_table(results))
    report.plot_success_latency(results, out / f"success_latency{variant}.png")
    print(report.results_table(results))
    print(f"results -> {path} ({results['wall_s']:.0f} s)")
    distributed.shutdown()
    return results


if __name__ == "__main__":
    use_forkserver()  # multiproc workers start from one import, not one each
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
