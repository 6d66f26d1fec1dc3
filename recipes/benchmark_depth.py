"""Adaptive autoregressive depth: success against mean decision latency for fixed prefixes and depth rules.

    python recipes/benchmark_depth.py --runs runs/bench/bc20/oat-seed0 runs/bench/bc20/oat-seed1 \\
        --out runs/bench/depth --docs docs/results/adaptive_depth
    python recipes/benchmark_depth.py --quick --runs runs/metaworld-mt4-oat-seed0 --out /tmp/depth   # smoke run
    python recipes/benchmark_depth.py --runs RUN --learned RUN/rl-grpo-k8-depth0.3-seed0/agent.pt ...  # + learned

For each trained OAT run (a ``bc_oat.py`` directory or agent file) every configuration — fixed ``k`` ∈
``--prefixes``, :class:`~torchrl_oat.depth.ConfidenceRule` at each ``--confidence`` threshold and
:class:`~torchrl_oat.depth.RefinementRule` at each ``--refinement`` threshold (the confidence rules reading the next
id's distribution, or with ``--drawn-*`` the one the last id was drawn from), and with ``--learned`` the run's
fine-tuned policy with a learned stop head (``rl_finetune.py --adaptive-depth``) — is evaluated on the same fixed
episodes (the run's seed; ``--episodes`` per task; a fixed ``k`` the ``bc_oat.py`` run evaluated on those
episodes already is read from its ``eval/k<k>.json``) and its batch-1 decisions are timed on the same
observations (``--latency-obs`` states visited by the run's own ``k = K`` policy, round-robin over the
configurations, one torch thread), each by the ids it used. A configuration's latency is the mean over the
decisions of its evaluation: the time of a decision with ``k`` ids weighted by how often it chose ``k`` there (a
rule chooses other ``k`` at the visited states than on its own episodes, so their plain mean would price other
decisions). Each (run, configuration) evaluation is written to
``<out>/<run>/<config>.json`` and skipped when there, so an interrupted benchmark resumes.

The aggregate — per configuration the mean success over runs with a 95% two-level bootstrap interval (runs,
then episodes), mean ids per decision, mean latency and its share of ``k = K``'s, ids chosen per task — goes
to ``<out>/results.{json,md}``, the frontier plot ``<out>/frontier.png`` (success against mean latency) and
the histogram ``<out>/depth_by_task.png`` (and to ``--docs`` when given), with the machine.
"""

from __future__ import annotations

import datetime
import json
import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oat import keys, report
from torchrl_oat.agent import TokenAgent, load_agent
from torchrl_oat.depth import ConfidenceRule, DepthRule, RefinementRule
from torchrl_oat.evaluation import EVAL_SEED, evaluate_agent
from torchrl_oat.latency import latency_by_depth
from torchrl_oat.stats import counts_from_eval, success_interval
from torchrl_oat.top_k import SAMPLER


@dataclass
class Args:
    runs: list[str]
    """Trained OAT runs (bc_oat directories or agent files), e.g. one per seed."""
    prefixes: tuple[int, ...] = (1, 2, 4, 8)
    """Fixed prefix lengths to compare against."""
    confidence: tuple[float, ...] = (0.7, 0.9)
    """ConfidenceRule thresholds (largest next-id probability): stop where the next id is at least this sure."""
    uncertain: tuple[float, ...] = (0.3, 0.5)
    """ConfidenceRule(stop_when="uncertain") thresholds: stop where the next id is less sure than this."""
    drawn_confidence: tuple[float, ...] = (0.7, 0.9)
    """ConfidenceRule(reads="drawn") thresholds: stop where the last id was drawn at least this sure (no pass is
    spent on a block not drawn)."""
    drawn_uncertain: tuple[float, ...] = (0.3, 0.5)
    """ConfidenceRule(stop_when="uncertain", reads="drawn") thresholds."""
    refinement: tuple[float, ...] = (0.1, 0.2)
    """RefinementRule thresholds (RMS move of the executed actions, normalised units)."""
    episodes: int = 50
    """Evaluation episodes per task."""
    learned: tuple[str, ...] = ()
    """Per run (same order), an ``rl_finetune.py --adaptive-depth`` agent file: its learned stop, as "learned"."""
    latency_obs: int = 32
    """Observations the latency is averaged over."""
    out: str = "runs/benchmark_depth"
    """Where the per-run evaluations and the aggregate go."""
    docs: str | None = None
    """Also write the aggregate as ``<docs>.{md,json}`` and ``<docs>_frontier.png``."""
    quick: bool = False
    """Smoke run: 2 episodes per task, one threshold per rule, 4 latency observations timed in one round."""


def configs(args: Args, num_tokens: int) -> dict[str, int | DepthRule]:
    """Name → a fixed prefix ``k`` or a depth rule."""
    fixed = {f"k{k}": k for k in args.prefixes if k <= num_tokens}
    rules = {f"confidence{t:g}": ConfidenceRule(t) for t in args.confidence}
    rules |= {f"uncertain{t:g}": ConfidenceRule(t, stop_when="uncertain") for t in args.uncertain}
    rules |= {f"drawn-confidence{t:g}": ConfidenceRule(t, reads="drawn") for t in args.drawn_confidence}
    rules |= {f"drawn-uncertain{t:g}": ConfidenceRule(t, stop_when="uncertain", reads="drawn")
              for t in args.drawn_uncertain}
    rules |= {f"refinement{t:g}": RefinementRule(t) for t in args.refinement}
    return fixed | rules


def visited_observations(agent: TokenAgent, count: int, seed: int) -> TensorDict:
    """``count`` observation histories ``[count]`` visited by the agent's full-length policy (spread evenly over
    its tasks and over one episode each, under the run's own step cap)."""
    rows = []
    per_task = -(-count // len(agent.tasks))
    for task in agent.tasks:
        env = agent.make_env(task, seed=seed, max_steps=agent.meta.get("max_steps"))
        with set_exploration_type(ExplorationType.RANDOM), torch.inference_mode():
            roll = env.rollout(10_000, agent.actor())
        env.close()
        pick = torch.linspace(0, roll.shape[0] - 1, per_task).round().long()
        rows.append(roll[pick].select(keys.OBS_HISTORY, keys.TASK))
    return torch.cat(rows)[:count].clone()


def sampled_as(result: dict, seed: int) -> bool:
    """Whether an evaluation sampled its ids as this benchmark's do: locally, from the generator an evaluation
    with ``seed`` seeds, by the same sampler (one written before evaluations seeded their sampling drew from
    whatever state the process was in; one on workers drew from theirs; one by another sampler read other draws
    from the same seed: none is comparable)."""
    return (result.get("sampling_seed") == EVAL_SEED + seed and result.get("collector") == "local"
            and result.get("sampler") == SAMPLER)


def run_evaluation(args: Args, path: str, k: int, seed: int) -> dict | None:
    """The ``bc_oat.py`` run's own evaluation at fixed prefix ``k`` when it is the one this benchmark would make
    (same episodes per task, ids sampled from the same seed, the task's own episode length), else ``None``."""
    run = Path(path)
    file, results = run / "eval" / f"k{k}.json", run / "results.json"
    if not (run.is_dir() and file.exists() and results.exists()):
        return None
    config = json.loads(results.read_text()).get("config", {})
    same = (config.get("eval_episodes") == args.episodes and not config.get("greedy", False)
            and config.get("max_steps") is None and not config.get("quick", False) and not args.quick)
    own = json.loads(file.read_text())
    return own if same and sampled_as(own, seed) else None


def evaluate_run(args: Args, path: str, out: Path, learned: str | None = None) -> dict:
    """Every configuration of one run (and its learned-stop agent): its evaluation (cached per configuration)
    and latencies."""
    agent = load_agent(path)
    if not isinstance(agent, TokenAgent) or not agent.tokenizer.prefix_decodable:
        raise ValueError(f"{path}: adaptive depth needs an agent with a prefix-decodable tokenizer (OAT), got "
                         f"{type(agent).__name__} {getattr(agent.tokenizer, 'kind', '')}")
    seed = agent.meta.get("seed", 0)
    table = {name: (agent, how) for name, how in configs(args, agent.num_tokens).items()}
    if learned is not None:
        tuned = load_agent(learned)
        if getattr(tuned.policy, "stop_head", None) is None:
            raise ValueError(f"--learned {learned}: its policy has no stop head (rl_finetune.py --adaptive-depth "
                             "writes one)")
        table["learned"] = (tuned, None)  # all K ids unless its head stops
    results = {}
    for name, (who, how) in table.items():
        file = out / f"{name}.json"
        if file.exists():
            cached = json.loads(file.read_text())
            if sampled_as(cached, seed):
                results[name] = cached
                continue
            print(f"  {name}: {file} was not sampled as this benchmark samples (locally, from the run's seed); "
                  "evaluating again", flush=True)
        own = run_evaluation(args, path, how, seed) if who is agent and not isinstance(how, DepthRule) else None
        if own is not None:  # bc_oat evaluated this prefix on these episodes already
            report.write_json(file, own)
            results[name] = own
            print(f"  {name}: success {own['success']:.3f} (the run's own evaluation)", flush=True)
            continue
        rule = how if isinstance(how, DepthRule) else None
        r = evaluate_agent(who, prefix=None if rule else how, depth=rule, episodes_per_task=args.episodes,
                           num_envs=agent.meta.get("num_envs", 8), max_steps=agent.meta.get("max_steps"), seed=seed,
                           parallel=not args.quick, progress=False)
        report.write_json(file, r)
        results[name] = r
        print(f"  {name}: success {r['success']:.3f}, {r['mean_tokens']:.2f} ids per decision ({r['seconds']:.0f} s)",
              flush=True)
    latency_file = out / "latency_by_depth.json"
    latency = json.loads(latency_file.read_text()) if latency_file.exists() else {}
    missing = {name: entry for name, entry in table.items() if name not in latency}
    if missing:  # the configurations not timed yet (all, or ones added since)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        obs = visited_observations(agent, args.latency_obs, seed)
        timing = {"rounds": 1, "repeats": 2} if args.quick else {"rounds": 3}
        latency |= {name: {str(k): ms for k, ms in by_k.items()}
                    for name, by_k in latency_by_depth(missing, obs, **timing).items()}
        torch.set_num_threads(threads)
        report.write_json(latency_file, latency)
    return {"evaluations": results, "latency_by_depth": latency, "num_tokens": agent.num_tokens}


def evaluated_latency(run: dict, name: str) -> tuple[float, float]:
    """A configuration's mean decision latency over the decisions it made in its evaluation: the median time of
    a decision that used ``k`` ids (timed at the visited states) weighted by how often it used ``k`` there, and
    the share of decisions whose ``k`` was never timed (costed at the fixed prefix ``k``'s time, else the
    nearest timed ``k``'s)."""
    timed = {int(k): ms for k, ms in run["latency_by_depth"][name].items()}
    counts: dict[int, int] = {}
    for by_k in run["evaluations"][name]["tokens_by_task"].values():
        for k, c in by_k.items():
            counts[int(k)] = counts.get(int(k), 0) + c
    total, untimed, ms = sum(counts.values()), 0, 0.0
    if not total:
        raise ValueError(f"{name}: its evaluation recorded no decisions")
    for k, c in counts.items():
        if k not in timed:
            untimed += c
            fixed = run["latency_by_depth"].get(f"k{k}", {}).get(str(k))
            cost = fixed if fixed is not None else timed[min(timed, key=lambda t: abs(t - k))]
        else:
            cost = timed[k]
        ms += c * cost
    return ms / total, untimed / total


def aggregate(per_run: dict[str, dict]) -> dict:
    """Mean over runs per configuration: success with its interval, ids per decision, latency."""
    names = list(next(iter(per_run.values()))["evaluations"])
    full = f"k{next(iter(per_run.values()))['num_tokens']}"
    rows = {}
    for name in names:
        evals = [run["evaluations"][name] for run in per_run.values()]
        success = success_interval([counts_from_eval(e["success_by_task"], e["episodes"]) for e in evals])
        weighted = [evaluated_latency(run, name) for run in per_run.values()]
        latency = sum(ms for ms, _ in weighted) / len(weighted)
        tokens_by_task = {}
        for e in evals:
            for task, counts in e["tokens_by_task"].items():
                merged = tokens_by_task.setdefault(task, {})
                for k, c in counts.items():
                    merged[k] = merged.get(k, 0) + c
        rows[name] = {"success": success, "mean_tokens": sum(e["mean_tokens"] for e in evals) / len(evals),
                      "latency_ms": latency, "latency_untimed_share": max(u for _, u in weighted),
                      "latency_by_depth": [run["latency_by_depth"][name] for run in per_run.values()],
                      "tokens_by_task": tokens_by_task,
                      "tokens_by_decision": [e["tokens_by_decision"] for e in evals]}
    for row in rows.values():
        row["latency_share"] = row["latency_ms"] / rows[full]["latency_ms"] if full in rows else None
    return {"configs": rows, "full": full}


def markdown(table: dict, header: str) -> str:
    lines = [header, "", "| configuration | success [95% interval] | ids per decision | latency ms | of k = K |",
             "|---|---|---|---|---|"]
    for name, row in table["configs"].items():
        s = row["success"]
        share = f"{row['latency_share']:.2f}" if row["latency_share"] is not None else "–"
        lines.append(f"| {name} | {s['mean']:.3f} [{s['low']:.3f}, {s['high']:.3f}] | {row['mean_tokens']:.2f} | "
                     f"{row['latency_ms']:.2f} | {share} |")
    return "\n".join(lines) + "\n"


def plot(table: dict, frontier: Path, histogram: Path) -> None:
    rows = table["configs"]
    fig, ax = report.subplots(figsize=(5.5, 3.6))
    labels = {"k": "fixed k", "confidence": "stop when the next id is sure",
              "uncertain": "stop when the next id is unsure", "drawn-confidence": "stop when the last id was sure",
              "drawn-uncertain": "stop when the last id was unsure", "refinement": "refinement rule",
              "learned": "learned stop (RL)"}
    for group, marker, color in (("k", "o-", "C0"), ("confidence", "s", "C1"), ("uncertain", "D", "C3"),
                                 ("drawn-confidence", "s", "C5"), ("drawn-uncertain", "D", "C6"),
                                 ("refinement", "^", "C2"), ("learned", "*", "C4")):
        names = [n for n in rows if re.sub(r"[\d.]+$", "", n) == group]
        if not names:
            continue
        x = [rows[n]["latency_ms"] for n in names]
        y = [rows[n]["success"]["mean"] for n in names]
        err = [[y_ - rows[n]["success"]["low"] for n, y_ in zip(names, y, strict=True)],
               [rows[n]["success"]["high"] - y_ for n, y_ in zip(names, y, strict=True)]]
        ax.errorbar(x, y, yerr=err, fmt=marker, color=color, capsize=3,
                    label=labels[group])
        for n, x_, y_ in zip(names, x, y, strict=True):
            ax.annotate(n.removeprefix(group) if group != "k" else n, (x_, y_), fontsize=7,
                        textcoords="offset points", xytext=(3, 3))
    ax.set(xlabel="mean decision latency, batch 1 (ms)", ylabel="success rate")
    ax.legend(fontsize=8)
    report.save_figure(fig, frontier)
    adaptive = [n for n in rows if not n.startswith("k")]
    tasks = list(rows[adaptive[0]]["tokens_by_task"]) if adaptive else []
    fig, axes = report.subplots(1, max(1, len(adaptive)), figsize=(2.6 * max(1, len(adaptive)), 2.8), squeeze=False)
    for ax, name in zip(axes[0], adaptive, strict=False):
        counts = rows[name]["tokens_by_task"]
        lengths = sorted({int(k) for c in counts.values() for k in c})
        for j, task in enumerate(tasks):
            total = sum(counts[task].values())
            ax.bar([i + 0.8 * j / len(tasks) for i in range(len(lengths))],
                   [counts[task].get(str(k), 0) / total for k in lengths], width=0.8 / len(tasks), label=task)
        ax.set_xticks(range(len(lengths)), [str(k) for k in lengths])
        ax.set(title=name, xlabel="ids per decision", ylim=(0, 1))
    axes[0][0].set_ylabel("share of decisions")
    if tasks:
        axes[0][0].legend(fontsize=6)
    report.save_figure(fig, histogram)


def main(args: Args) -> dict:
    if args.quick:
        args.episodes, args.latency_obs = 2, 4
        args.confidence, args.uncertain = args.confidence[-1:], args.uncertain[-1:]
        args.drawn_confidence, args.drawn_uncertain = args.drawn_confidence[-1:], args.drawn_uncertain[-1:]
        args.refinement = args.refinement[-1:]
    if args.learned and len(args.learned) != len(args.runs):
        raise SystemExit(f"--learned gives one agent per run: {len(args.runs)} runs, {len(args.learned)} agents")
    out = Path(args.out)
    per_run = {}
    for i, path in enumerate(args.runs):
        name = Path(path).parent.name if Path(path).is_file() else Path(path).name
        print(f"== {name}", flush=True)
        per_run[name] = evaluate_run(args, path, out / name, args.learned[i] if args.learned else None)
    table = aggregate(per_run)
    table |= {"runs": list(per_run), "episodes_per_task": args.episodes, "latency_obs": args.latency_obs,
              "command": "python " + shlex.join(sys.argv), "machine": report.machine(),
              "date": datetime.date.today().isoformat()}
    header = (f"{len(per_run)} run(s) ({', '.join(per_run)}), {args.episodes} episodes per task each; latency: "
              f"batch 1, each decision timed by its ids at {args.latency_obs} visited observations, weighted by the "
              f"ids chosen in the evaluation ({report.cpu_name(table['machine'])})")
    untimed = {n: r["latency_untimed_share"] for n, r in table["configs"].items() if r["latency_untimed_share"]}
    if untimed:
        header += ("\n\nDecisions whose ids were never timed (costed at the fixed prefix's time), largest share over "
                   "runs: " + ", ".join(f"{n} {u:.3f}" for n, u in untimed.items()))
    text = markdown(table, header)
    print(text)
    targets = [(out / "results", out / "frontier.png", out / "depth_by_task.png")]
    if args.docs:
        docs = Path(args.docs)
        targets.append((docs, docs.with_name(docs.name + "_frontier.png"), docs.with_name(docs.name + "_by_task.png")))
    for base, frontier, histogram in targets:
        report.write_json(base.with_suffix(".json"), table)
        report.write_text(base.with_suffix(".md"), text)
        plot(table, frontier, histogram)
    return table


if __name__ == "__main__":
    main(tyro.cli(Args))
