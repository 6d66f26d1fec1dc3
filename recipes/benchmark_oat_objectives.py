"""OAT training recipes compared at the same wall-time budget, over seeds: fidelity, order, stability, speed.

    python recipes/benchmark_oat_objectives.py --seeds 0 1 2 \\
        --variants reference "default:" "oatx:kind=oatx" "warmup:nested_warmup=800" \\
        --out runs/bench/oat_objectives

A variant is ``name:field=value,...`` over the default OAT tokenizer: fields of :class:`TrainConfig` (``lr``,
``steps``...) and ``batch_size`` set the training, any other field the tokenizer (``nested_loss=full+one``,
``width=96``, ``kind=oatx``...); ``reference`` is the OAT reference's objective and ``default`` the package
default. Every variant gets the wall time of the first one's ``steps``: its per-step cost is timed first and its
step count scaled to match (the cosine schedule spans the scaled count). Seeds run in turn (each on its own demos,
generated if missing; ``--demos-seed`` puts every seed on one seed's demos), each (variant, seed) result is
written atomically and skipped when present, and the table — validation MSE by prefix (whole chunk and the
executed part), per-register entropy, steps per minute, wall time, the spread of the k = 8 MSE over seeds — goes
to ``<out>/results.{json,md}``.
"""

from __future__ import annotations

import json
import logging
import statistics
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import torch
import tyro

from torchrl_oat import keys, metrics, report
from torchrl_oat.config import parse_fields
from torchrl_oat.demos import ensure_demos
from torchrl_oat.device import use_bf16
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizer_training import default_batch, suite_fields, train_config, train_tokenizer
from torchrl_oat.tokenizers.factory import build_tokenizer
from torchrl_oat.tokenizers.oat_config import OAT_REFERENCE
from torchrl_oat.training import TrainConfig
from torchrl_oat.windows import DemoWindows

TRAIN_FIELDS = {f.name for f in fields(TrainConfig)} | {"batch_size"}


@dataclass
class Args:
    variants: list[str] = field(default_factory=lambda: ["reference", "default"])
    """``name:field=value,...`` (or the presets ``reference``, ``default``); the first sets the wall budget.
    ``batch_size`` (chunks per step) counts as a training field."""
    seeds: list[int] = field(default_factory=lambda: [0, 1])
    """Seeds: each draws its own demos, split, initialisation and batches."""
    demos_seed: int | None = None
    """Train every seed on the demos and split of this seed instead of its own: the seeds then differ only in
    initialisation and batches, which separates the two sources of the seed spread."""
    out: str = "runs/bench/oat_objectives"
    """Output directory (one JSON per run, the aggregate table)."""
    tasks: str = "mt4"
    """MetaWorld task set or comma-separated tasks."""
    demos_per_task: int = 50
    """Demos per task."""
    demos_root: str = "runs/demos"
    """Where each seed's demos live (``<root>/metaworld-<tasks>-<n>-seed<seed>``, bc_oat's naming: shared)."""
    num_exec: int = 16
    """Actions a policy executes per chunk: the 'executed' MSE scores this many leading steps."""
    quick: bool = False
    """A tiny smoke run (2 demos per task, a small model, a few steps); its figures are not meaningful."""


def parse_variant(spec: str) -> tuple[str, dict, dict]:
    """``name:field=value,...`` → (name, tokenizer overrides, training overrides)."""
    name, _, body = spec.partition(":")
    if name == "reference" and not body:
        return name, dict(OAT_REFERENCE), {}
    try:
        parsed = parse_fields(body)
    except ValueError as err:
        raise SystemExit(f"variant {spec!r}: {err}") from None
    model = {k: v for k, v in parsed.items() if k not in TRAIN_FIELDS}
    train = {k: v for k, v in parsed.items() if k in TRAIN_FIELDS}
    return name, model, train


def run_one(name: str, model: dict, train: dict, windows: DemoWindows, steps: int, args: Args, path: Path) -> dict:
    """Train one variant; its weights go beside its result (``path`` with ``.pt``), for evaluating it later on
    another seed's validation set."""
    kind = model.pop("kind", "oat")
    train = dict(train)
    batch = train.pop("batch_size", default_batch(kind))
    start = time.perf_counter()
    tok = train_tokenizer(kind, windows, cfg=train_config(kind, **{**train, "steps": steps, "progress": False}),
                          batch_size=batch, **model)
    wall = time.perf_counter() - start
    tok.save(path.with_suffix(".pt"))
    x = tok.normalizer.normalize(windows.val[keys.ACTION_CHUNK_KEY])
    return {"variant": name, "kind": kind, "model": model, "train": {**train, "batch_size": batch}, "steps": steps,
            "wall_s": wall, "steps_per_min": 60 * steps / wall, "val_mse_by_prefix": metrics.mse_by_prefix(tok, x),
            "val_mse_executed_by_prefix": metrics.mse_by_prefix(tok, x, steps=args.num_exec),
            "position_entropy": metrics.position_entropy(tok, x)}


def step_costs(specs: list[tuple[str, dict, dict]], windows: DemoWindows, rounds: int = 3,
               steps: int = 20) -> dict[str, float]:
    """CPU seconds per training step of each variant (fresh copies, ``steps`` timed steps), timed in interleaved
    rounds; the median round counts. CPU time of this process, not wall time: runs side by side on a shared
    machine inflate each other's wall time unevenly (a wall-clock probe gave one variant 2,732 and 3,307 steps
    on two seeds)."""
    norm = ActionNormalizer.fit(windows.train_actions)
    probes, batches = {}, {}
    for name, model, train in specs:
        kind = model.get("kind", "oat")
        fields = suite_fields(kind, windows.suite) | {k: v for k, v in model.items() if k != "kind"}
        probes[name] = build_tokenizer(kind, norm, windows.horizon, **fields)
        batches[name] = train.get("batch_size", default_batch(kind))
    x = norm.normalize(windows.train[keys.ACTION_CHUNK_KEY][:max(batches.values())])
    times = {name: [] for name in probes}
    for _ in range(rounds):
        for name, probe in probes.items():
            rate = metrics.train_throughput(probe, x, bf16=use_bf16(None, x.device), batch=batches[name], steps=steps,
                                            clock=time.process_time)
            times[name].append(batches[name] / rate)
    return {name: statistics.median(t) for name, t in times.items()}


def aggregate(runs: list[dict], variants: list[str]) -> list[dict]:
    """Per variant: the mean over seeds of each figure, and the spread of the k = 8 (full-length) MSE."""
    rows = []
    for name in variants:
        mine = [r for r in runs if r["variant"] == name]
        if not mine:
            continue
        ks = list(mine[0]["val_mse_by_prefix"])
        full = [r["val_mse_by_prefix"][ks[-1]] for r in mine]
        rows.append({
            "variant": name, "seeds": [r["seed"] for r in mine],
            "mse": {k: statistics.fmean(r["val_mse_by_prefix"][k] for r in mine) for k in ks},
            "mse_executed": {k: statistics.fmean(r["val_mse_executed_by_prefix"][k] for r in mine) for k in ks},
            "full_mse_by_seed": full, "full_max_over_min": max(full) / min(full),
            "steps": statistics.fmean(r["steps"] for r in mine),
            "steps_per_min": statistics.fmean(r["steps_per_min"] for r in mine),
            "wall_s": statistics.fmean(r["wall_s"] for r in mine),
        })
    return rows


def table(rows: list[dict]) -> str:
    """The markdown table; the columns are every prefix length any row has (FASTER: its whole levels only)."""
    ks = sorted({k for r in rows for k in r["mse"]}, key=lambda k: (k == "full", int(k) if k.isdigit() else 0))
    head = ["variant", "seeds", *(f"k={k}" for k in ks), "exec full", "full per seed", "max/min", "steps",
            "steps/min", "wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        last = list(r["mse"])[-1]
        lines.append("| " + " | ".join([
            r["variant"], str(len(r["seeds"])), *(f"{r['mse'][k]:.4f}" if k in r["mse"] else "–" for k in ks),
            f"{r['mse_executed'][last]:.4f}", " / ".join(f"{v:.4f}" for v in r["full_mse_by_seed"]),
            f"{r['full_max_over_min']:.2f}", f"{r['steps']:.0f}", f"{r['steps_per_min']:.0f}", f"{r['wall_s']:.0f}",
        ]) + " |")
    return "\n".join(lines) + "\n"


def main(args: Args) -> dict:
    specs = [parse_variant("default:" if v == "default" else v) for v in args.variants]
    names = [name for name, _, _ in specs]
    if len(set(names)) != len(names):
        raise SystemExit(f"variant names must differ: {names}")
    if args.quick:
        args.demos_per_task = 2
        specs = [(n, {**m, "width": 32, "encoder_depth": 1, "decoder_depth": 1}, {**t, "steps": 10, "warmup": 2})
                 for n, m, t in specs]
    out = Path(args.out)
    runs = []
    suffix = "" if args.demos_seed is None else f"-demos{args.demos_seed}"
    for seed in args.seeds:
        data_seed = seed if args.demos_seed is None else args.demos_seed
        tasks = args.tasks.replace(",", "+")
        demos_dir = Path(args.demos_root) / f"metaworld-{tasks}-{args.demos_per_task}-seed{data_seed}"
        demos = ensure_demos("metaworld", args.tasks, episodes=args.demos_per_task, out=demos_dir, seed=data_seed)
        windows = DemoWindows(demos, seed=data_seed)
        todo = any(not (out / f"{name}-seed{seed}{suffix}.json").exists() for name, _, _ in specs)
        probe = {"rounds": 1, "steps": 3} if args.quick else {}
        cost = step_costs(specs, windows, **probe) if todo else {}
        for name, model, train in specs:
            path = out / f"{name}-seed{seed}{suffix}.json"
            if path.exists():
                runs.append(json.loads(path.read_text()))
                continue
            # the wall budget: the first variant's steps at its step cost; the others scale to the same time
            first_name, first_model, first_train = specs[0]
            first_cfg = {k: v for k, v in first_train.items() if k != "batch_size"}
            first_steps = train_config(first_model.get("kind", "oat"), **first_cfg).steps
            steps = max(1, round(first_steps * cost[first_name] / cost[name]))
            torch.manual_seed(seed)
            result = {"seed": seed, "demos_seed": data_seed, "step_seconds_probe": cost[name],
                      **run_one(name, dict(model), train, windows, steps, args, path)}
            report.write_json(path, result)
            logging.info("%s seed %d: %d steps in %.0f s, MSE by prefix %s", name, seed, steps, result["wall_s"],
                         {k: round(v, 4) for k, v in result["val_mse_by_prefix"].items()})
            runs.append(result)
    rows = aggregate(runs, names)
    machine = report.machine()
    summary = {"rows": rows, "runs": runs, "machine": machine}
    report.write_json(out / "results.json", summary)
    demos = "each seed's own" if args.demos_seed is None else f"seed {args.demos_seed}'s, for every seed"
    report.write_text(out / "results.md", f"CPU: {report.cpu_name(machine)} (AMX: {machine['amx']}); demos: {demos}\n\n"
                      f"{table(rows)}")
    print(table(rows))
    return summary


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s", force=True)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    main(tyro.cli(Args))
