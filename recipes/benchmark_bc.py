"""The behaviour-cloning benchmark: every tokenizer (and the continuous baseline) over seeds, with intervals.

    python recipes/benchmark_bc.py --tokenizers oat oatx quest bin fast none none@wall --seeds 0 1 2 \\
        --docs docs/results/metaworld_mt4
    python recipes/benchmark_bc.py --quick --out /tmp/bench   # a smoke run (its numbers are not meaningful)

Each (tokenizer, seed) is one ``recipes/bc_oat.py`` run in its own process, in ``<out>/<tokenizer>-seed<s>``,
on demos shared per seed (``<demos-root>/<suite>-<tasks>-<n>-seed<s>``, bc_oat's naming); a finished run
(its ``results.json``) is skipped and a killed one resumes from its checkpoints. ``none@wall`` is the
continuous baseline given OAT's training wall time (tokenizer + policy, same seed) instead of the same policy
steps: its step count is OAT's training seconds over the plain ``none`` run's seconds per step. ``KIND@bN``
(e.g. ``oat@b4``) trains the token policy with block-wise decoding, ``N`` ids per forward pass, on the
tokenizer of the same seed's ``KIND`` run (copied, so that only the decoding differs). ``--num-exec N`` (actions
executed per decision, bc_oat's default 16) evaluates the same trained runs again, training any that are missing,
into files of their own (``results-execN.json`` beside the default's), and aggregates those.

The aggregate — success per k with the mean over seeds and a 95% two-level bootstrap interval (seeds, then
episodes), the seeds' standard deviation, the share of the expert, per-task means, tokenizer MSE by prefix
(mean and t-interval over seeds), the open-loop MSE of the executed actions on the validation windows, batch-1
latency, training seconds — goes to ``<out>/results.{json,md}`` and ``<out>/success_by_k.png`` (and to
``--docs`` when given), with the command, the machine and the date.
"""

from __future__ import annotations

import datetime
import json
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from torchrl_oat import report
from torchrl_oat.stats import counts_from_eval, mean_interval, paired_difference, success_interval
from torchrl_oat.windows import HORIZON, NUM_EXEC

ROOT = Path(__file__).resolve().parents[1]
WALL = "none@wall"
REGRESSORS = ("none", WALL)
"""The continuous chunk regressors: at equal steps, and at the OAT run's training time."""
METHODS = ("oat", "oatx", "quest", "faster", "bin", "fast", *REGRESSORS)
"""The methods; a tokenizer kind may also carry a block size, ``oat@b4``."""


def split_method(method: str) -> tuple[str, int]:
    """``"oat@b4"`` → (``"oat"``, 4); ``"oat"`` → (``"oat"``, 1); none@wall stays whole."""
    kind, _, block = method.partition("@")
    if method == WALL or not block:
        return method, 1
    if not (block.startswith("b") and block[1:].isdigit() and int(block[1:]) >= 1) or kind in REGRESSORS:
        raise ValueError(f"{method!r}: a block size is written KIND@bN with a tokenizer kind, e.g. oat@b4")
    return kind, int(block[1:])


@dataclass
class Args:
    tokenizers: list[str] = field(default_factory=lambda: ["oat", "oatx", "quest", "bin", "fast", *REGRESSORS])
    """What to run: tokenizer kinds, none (continuous, same policy steps) and none@wall (OAT's wall time)."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds: each draws its own demos, split, initialisation, batches and evaluation episodes."""
    suite: str = "metaworld"
    """metaworld, robosuite or dm_control."""
    tasks: str = "mt4"
    """A task set or a comma-separated list of tasks."""
    demos_per_task: int = 50
    """Demos per task."""
    styles: int = 1
    """Expert strategies per task (N > 1: multimodal demos, bc_oat --demo-styles)."""
    demos_root: str = "runs/demos"
    """Where each seed's demos live (shared with bc_oat runs)."""
    out: str = "runs/benchmark_bc"
    """Run directories and the aggregate (default runs/benchmark_bc/<suite>-<tasks>)."""
    docs: str | None = None
    """Also write the aggregate as ``<docs>.{md,json}`` and ``<docs>.png`` (e.g. docs/results/metaworld_mt4)."""
    num_exec: int = NUM_EXEC
    """Actions executed per decision (bc_oat --num-exec): another value evaluates the same runs again."""
    bc_args: str = ""
    """Extra flags for every bc_oat run, given with an equals sign: ``--bc-args="--prefixes 8"``."""
    aggregate_only: bool = False
    """Run nothing: aggregate the finished runs (each row over the seeds it has; the table says how many)."""
    quick: bool = False
    """Smoke run: bc_oat --quick, seeds 0 and 1 unless given; its numbers are not meaningful."""


def run_dir(args: Args, method: str, seed: int) -> Path:
    return Path(args.out) / f"{method.replace('@', '-')}-seed{seed}"


def results_file(args: Args, method: str, seed: int) -> Path:
    """The run's ``results.json``, or, under another ``--num-exec``, the one bc_oat writes beside it."""
    suffix = "" if args.num_exec == NUM_EXEC else f"-exec{args.num_exec}"
    return run_dir(args, method, seed) / f"results{suffix}.json"


def styled(args: Args) -> str:
    return f"-styles{args.styles}" if args.styles > 1 else ""


def demos_dir(args: Args, seed: int) -> Path:
    return Path(args.demos_root) / (f"{args.suite}-{args.tasks.replace(',', '+')}-{args.demos_per_task}-seed{seed}"
                                    + styled(args))


def wall_matched_steps(args: Args, seed: int) -> int:
    """Policy steps that give the continuous baseline OAT's training seconds (same seed, finished runs)."""
    oat, plain = (json.loads(results_file(args, m, seed).read_text()) for m in ("oat", "none"))
    budget = sum(oat["train_seconds"].values())
    per_step = plain["train_seconds"]["policy"] / plain["policy_steps"]
    return max(1, round(budget / per_step))


def run_one(args: Args, method: str, seed: int) -> dict:
    """One bc_oat run (skipped when finished); returns its results."""
    out, done = run_dir(args, method, seed), results_file(args, method, seed)
    if done.exists():
        print(f"== {method} seed {seed}: done ({done})", flush=True)
        return json.loads(done.read_text())
    kind, block = split_method(method)
    if block > 1:  # the same tokenizer as the plain run of this seed: only the decoding differs
        plain = run_dir(args, kind, seed) / "tokenizer.pt"
        out.mkdir(parents=True, exist_ok=True)
        if plain.exists() and not (out / "tokenizer.pt").exists():
            shutil.copyfile(plain, out / "tokenizer.pt")
    flags = ["--tokenizer", "none" if method == WALL else kind, "--seed", str(seed), "--out", str(out),
             "--demos-dir", str(demos_dir(args, seed)), "--suite", args.suite, "--tasks", args.tasks,
             "--demos-per-task", str(args.demos_per_task), "--demo-styles", str(args.styles),
             "--num-exec", str(args.num_exec), "--resume",
             *shlex.split(args.bc_args)]
    if args.quick:
        flags.append("--quick")
    if method == WALL:
        flags += ["--policy-steps", str(wall_matched_steps(args, seed))]
    if block > 1:
        flags += ["--block-size", str(block)]
    print(f"== {method} seed {seed}: bc_oat.py {' '.join(flags)}", flush=True)
    subprocess.run([sys.executable, str(ROOT / "recipes" / "bc_oat.py"), *flags], check=True)
    return json.loads(done.read_text())


def ordered(methods: list[str]) -> list[str]:
    """Run order (a none@wall run needs its seed's oat and none runs first, a KIND@bN run its KIND run; they
    then join the table)."""
    extra = [m for m in ("oat", "none") if WALL in methods and m not in methods]
    extra += [split_method(m)[0] for m in methods if split_method(m)[1] > 1]
    return sorted(set(methods) | set(extra), key=lambda m: (METHODS.index(split_method(m)[0]), split_method(m)[1]))


def _val_mse(result: dict, k: str) -> float | None:
    """The tokenizer's validation MSE behind row ``k`` (a tokenizer that decodes only whole sequences, e.g.
    QueST, reports it as ``"full"``, its one row)."""
    mse = result["tokenizer"].get("val_mse_by_prefix") or {}
    return mse.get(k, mse.get("full") if len(result["success_by_prefix"]) == 1 else None)


def aggregate(runs: dict[str, list[dict]]) -> dict:
    """Per method and k: success interval (seeds × episodes), per-task means, MSE, latency, training time."""
    table = {}
    for method, results in runs.items():
        rows = {}
        for k in results[0]["success_by_prefix"]:
            counts = [counts_from_eval(r["success_by_prefix_by_task"][k], r["episodes_by_prefix"][k]) for r in results]
            tasks = list(counts[0])
            mse = [m for m in (_val_mse(r, k) for r in results) if m is not None]
            open_loop = [r["open_loop_by_prefix"][k]["executed_mse"] for r in results
                         if k in (r.get("open_loop_by_prefix") or {})]  # runs before it was measured lack it
            rows[k] = {"success": success_interval(counts),
                       "success_by_task": {t: sum(c[t][0] / c[t][1] for c in counts) / len(counts) for t in tasks},
                       "val_mse": mean_interval(mse) if mse else None,
                       "open_loop_mse": mean_interval(open_loop) if open_loop else None,
                       "latency_ms": mean_interval([r["latency_ms_by_prefix"][k] for r in results])["mean"]}
        expert = [sum(r["expert_success"].values()) / len(r["expert_success"]) for r in results]
        table[method] = {"by_k": rows, "expert_success": sum(expert) / len(expert),
                         "train_seconds": mean_interval([sum(r["train_seconds"].values()) for r in results]),
                         "policy_steps": [r["policy_steps"] for r in results],
                         "seeds": [r["config"]["seed"] for r in results]}
    return table


def paired(runs: dict[str, list[dict]]) -> dict:
    """The first method's last row (its largest k) minus every other method's last row, paired by seed over the
    seeds both ran (:func:`~torchrl_oat.stats.paired_difference`)."""
    def last(result: dict) -> tuple[str, dict]:
        k = list(result["success_by_prefix"])[-1]
        return k, counts_from_eval(result["success_by_prefix_by_task"][k], result["episodes_by_prefix"][k])

    first, *others = runs
    reference = {r["config"]["seed"]: r for r in runs[first]}
    out = {}
    for method in others:
        both = [r for r in runs[method] if r["config"]["seed"] in reference]
        if not both:
            continue
        k_a, k_b = last(reference[both[0]["config"]["seed"]])[0], last(both[0])[0]
        diff = paired_difference([last(reference[r["config"]["seed"]])[1] for r in both], [last(r)[1] for r in both])
        out[f"{first} k={k_a} - {method} k={k_b}"] = diff | {"seed_ids": [r["config"]["seed"] for r in both]}
    return out


def markdown(table: dict, header: str, differences: dict | None = None) -> str:
    lines = [header, "", "| method | k | success (mean [95% interval]) | seed s.d. | of expert | per task "
             "| tokenizer MSE | open-loop MSE | latency ms | policy steps | train s | seeds × episodes |",
             "|---" * 12 + "|"]
    for method, entry in table.items():
        for k, row in entry["by_k"].items():
            s, mse, open_loop = row["success"], row["val_mse"], row.get("open_loop_mse")
            tasks = ", ".join(f"{t.removesuffix('-v3')} {v:.2f}" for t, v in row["success_by_task"].items())
            lines.append(
                f"| {method} | {k} | {s['mean']:.3f} [{s['low']:.3f}, {s['high']:.3f}] | {s['seed_std']:.3f} | "
                f"{s['mean'] / entry['expert_success']:.2f} | {tasks} | "
                + (f"{mse['mean']:.4f} ± {mse['high'] - mse['mean']:.4f}" if mse else "–") + " | "
                + (f"{open_loop['mean']:.4f} ± {open_loop['high'] - open_loop['mean']:.4f}" if open_loop else "–")
                + f" | {row['latency_ms']:.2f} | {round(sum(entry['policy_steps']) / len(entry['policy_steps']))} | "
                f"{entry['train_seconds']['mean']:.0f} | "
                f"{s['seeds']} × {s['episodes'] // s['seeds']} |")
    expert = sum(e["expert_success"] for e in table.values()) / len(table)
    text = "\n".join(lines) + f"\n\nExpert (scripted, demo generation): {expert:.3f} mean success over tasks.\n"
    if differences:
        text += ("\nPaired by seed (seeds drawn together, each method's episodes per task binomially; 95%):\n\n"
                 + "".join(f"- {name}: {d['mean']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}] (seeds "
                           f"{', '.join(map(str, d['seed_ids']))}; per seed "
                           f"{' / '.join(f'{v:+.3f}' for v in d['per_seed'])})\n" for name, d in differences.items()))
    return text


def plot(table: dict, path: Path) -> None:
    """Success against k with 95% intervals per tokenizer; the continuous baselines and the expert as lines."""
    fig, ax = report.subplots(figsize=(6, 3.8))
    ks = []
    for k in sorted({int(k) for e in table.values() for k in e["by_k"] if k.isdigit()}):
        if not ks or k >= 1.25 * ks[-1]:  # a label per tick that has room on the log axis (FAST's 117 by Bin's 128)
            ks.append(k)
    tokens = [m for m in table if m not in REGRESSORS]
    for i, (method, entry) in enumerate(table.items()):
        rows = entry["by_k"]
        s = [rows[k]["success"] for k in rows]
        if method in REGRESSORS:  # one chunk regressor: a band across the plot
            ax.axhline(s[0]["mean"], color=f"C{i}", linestyle=":", label=f"continuous ({method})")
            ax.axhspan(s[0]["low"], s[0]["high"], color=f"C{i}", alpha=0.1)
            continue
        dodge = 1.04 ** (tokens.index(method) - (len(tokens) - 1) / 2)  # methods at one k side by side, not on top
        x = [int(k) * dodge for k in rows]
        ax.errorbar(x, [v["mean"] for v in s], yerr=[[v["mean"] - v["low"] for v in s], [v["high"] - v["mean"]
                    for v in s]], fmt="o-" if len(x) > 1 else "s", capsize=3, color=f"C{i}", label=method)
    ax.axhline(sum(e["expert_success"] for e in table.values()) / len(table), color="gray", linestyle="--",
               label="expert")
    ax.set(xlabel="tokens k", ylabel="success rate", ylim=(0, 1.05), xscale="log", xticks=ks or [1])
    ax.set_xticklabels([str(k) for k in ks] or ["1"])
    ax.minorticks_off()
    ax.legend(fontsize=7, ncol=2)
    report.save_figure(fig, path)


def main(args: Args) -> dict:
    try:
        bad = [m for m in args.tokenizers if split_method(m)[0] not in METHODS]
    except ValueError as err:
        raise SystemExit(f"--tokenizers: {err}") from None
    if bad:
        raise SystemExit(f"unknown --tokenizers {bad}; valid: {', '.join(METHODS)} (a kind may add @bN)")
    decoding = [f for f in shlex.split(args.bc_args) if f.split("=")[0] in ("--greedy", "--greedy-after")]
    if decoding:
        raise SystemExit(f"--bc-args {decoding}: the benchmark evaluates with the paper's decoding (every id drawn); "
                         "evaluate another decoding with bc_oat.py --greedy / --greedy-after on its run "
                         "directories (its results go to results-greedy*.json, beside the benchmark's)")
    if any(f.split("=")[0] == "--num-exec" for f in shlex.split(args.bc_args)):
        raise SystemExit("--bc-args --num-exec: pass --num-exec to the benchmark itself, which reads the results "
                         "files that bc_oat writes for it")
    if not 1 <= args.num_exec <= HORIZON:
        raise SystemExit(f"--num-exec must lie in [1, {HORIZON}] (the actions of a chunk), got {args.num_exec}")
    if args.quick:
        args.demos_per_task = 2  # what bc_oat --quick generates, so the shared demo directories say so
    if args.out == "runs/benchmark_bc":
        args.out = (f"runs/benchmark_bc/{args.suite}-{args.tasks.replace(',', '+')}{styled(args)}"
                    + ("-quick" if args.quick else ""))
    runs = {m: [] for m in ordered(args.tokenizers)}
    for seed in args.seeds:  # seed-major: every method of a seed shares its demos, and a partial run is balanced
        for method in runs:
            done = results_file(args, method, seed)
            if not args.aggregate_only:
                runs[method].append(run_one(args, method, seed))
            elif done.exists():
                runs[method].append(json.loads(done.read_text()))
    runs = {m: r for m, r in runs.items() if r}
    if not runs:
        raise SystemExit(f"no finished runs under {args.out}")
    table, differences = aggregate(runs), paired(runs)
    machine = report.machine()
    command = "python recipes/benchmark_bc.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    kind = f"multimodal demos ({args.styles} expert styles)" if args.styles > 1 else "scripted-expert demos"
    header = (f"Behaviour cloning on {args.suite} {args.tasks}, {args.demos_per_task} {kind} per task, "
              f"{args.num_exec} of {HORIZON} actions executed per decision, seeds "
              f"{', '.join(map(str, args.seeds))}; `{command}`; {report.cpu_name(machine)}, AMX {machine['amx']}, "
              f"native bf16 {machine.get('native_bf16')}, {machine['cpus']} cores, {datetime.date.today().isoformat()}."
              " Intervals: 95%, bootstrap over "
              "seeds and episodes (success) or Student-t over seeds (MSE).")
    result = {"table": table, "paired": differences, "command": command, "machine": machine,
              "date": datetime.date.today().isoformat(),
              "seeds": args.seeds, "styles": args.styles, "num_exec": args.num_exec, "quick": args.quick}
    text = markdown(table, header, differences)
    targets = [Path(args.out) / "results"] + ([Path(args.docs)] if args.docs else [])
    for base in targets:
        report.write_json(base.with_suffix(".json"), result)
        report.write_text(base.with_suffix(".md"), text)
        plot(table, base.with_suffix(".png"))
    print(text)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
