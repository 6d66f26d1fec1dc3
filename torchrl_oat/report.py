"""Writing a run's results: atomic JSON, a markdown table, and the success / latency versus ``k`` plot.

Examples:
    >>> results = {"success_by_prefix": {"1": 0.2, "8": 0.6}, "latency_ms_by_prefix": {"1": 1.0, "8": 3.0},
    ...            "success_by_prefix_by_task": {"1": {"a": 0.2}, "8": {"a": 0.6}}, "expert_success": {"a": 0.8},
    ...            "episodes_by_prefix": {"1": 100, "8": 100}, "open_loop_by_prefix": {"8": {"executed_mse": 0.01}}}
    >>> print(results_table(results))
    | k | success | ± s.e. | of expert | a | latency ms | open-loop MSE |
    |---|---|---|---|---|---|---|
    | 1 | 0.200 | 0.040 | 0.25 | 0.20 | 1.00 | – |
    | 8 | 0.600 | 0.049 | 0.75 | 0.60 | 3.00 | 0.0100 |
    <BLANKLINE>
"""

from __future__ import annotations

import json
import math
import os
import platform
from pathlib import Path

import torch

from torchrl_oat.device import native_bf16


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON, atomically (a temp file, then a rename)."""
    write_text(path, json.dumps(obj, indent=2))


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` atomically (a temp file, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def machine() -> dict:
    """What a timing or a bf16 result depends on: the CPU model (with its family and model numbers, which tell
    apart CPU generations sold under one name, e.g. ``AMD EPYC`` Zen 3 and Zen 5), whether it has AMX, whether it
    computes bf16 natively (AMX or AVX512-BF16: training then runs under bf16 autocast by default), cores and
    torch threads."""
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""

    def field(name: str) -> str | None:
        return next((line.split(":", 1)[1].strip() for line in info.splitlines()
                     if line.split(":", 1)[0].strip() == name), None)

    return {"cpu": field("model name") or platform.processor() or platform.machine(),
            "cpu_family": field("cpu family"), "cpu_model": field("model"), "amx": "amx_bf16" in info,
            "native_bf16": native_bf16(torch.device("cpu")), "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads()}


def cpu_name(info: dict) -> str:
    """``machine()``'s CPU as one label: ``AMD EPYC (family 26, model 2)`` (the name alone where the numbers are
    unknown, as in results written before they were recorded)."""
    numbers = info.get("cpu_family"), info.get("cpu_model")
    return info["cpu"] + (f" (family {numbers[0]}, model {numbers[1]})" if all(numbers) else "")


def subplots(*args, **kwargs):
    """``matplotlib.pyplot.subplots`` on the file-only Agg backend, imported on first use (pyplot costs ~1 s
    of every process's start otherwise, plotting or not)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(*args, **kwargs)


def save_figure(fig, path: str | os.PathLike) -> None:
    """Lay out ``fig`` and write it to ``path`` atomically (a temp file, then a rename); closes it."""
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=120)
    import matplotlib.pyplot as plt  # already imported: the figure came from it

    plt.close(fig)
    os.replace(tmp, path)


def expert_mean(results: dict) -> float | None:
    """The experts' mean success over tasks (``None`` for imported demos, whose expert is unknown)."""
    known = [s for s in results["expert_success"].values() if s is not None]
    return sum(known) / len(known) if len(known) == len(results["expert_success"]) else None


def results_table(results: dict) -> str:
    """One markdown row per evaluated ``k``: mean success with its binomial standard error, its share of the
    experts' mean (– when unknown), per task, latency, and the open-loop MSE of the executed actions (–
    when not measured)."""
    expert = expert_mean(results)
    tasks = list(next(iter(results["success_by_prefix_by_task"].values())))
    lines = ["| k | success | ± s.e. | of expert | " + " | ".join(tasks) + " | latency ms | open-loop MSE |",
             "|---" * (len(tasks) + 6) + "|"]
    open_loop = results.get("open_loop_by_prefix") or {}
    for k, success in results["success_by_prefix"].items():
        per_task = " | ".join(f"{results['success_by_prefix_by_task'][k][t]:.2f}" for t in tasks)
        se = math.sqrt(success * (1 - success) / results["episodes_by_prefix"][k])
        share = f"{success / expert:.2f}" if expert else "–"
        executed = f"{open_loop[k]['executed_mse']:.4f}" if k in open_loop else "–"
        lines.append(f"| {k} | {success:.3f} | {se:.3f} | {share} | {per_task} | "
                     f"{results['latency_ms_by_prefix'][k]:.2f} | {executed} |")
    return "\n".join(lines) + "\n"


def plot_success_latency(results: dict, path: str | os.PathLike) -> None:
    """Success rate and decision latency (batch 1) versus the prefix length ``k``, side by side."""
    names = list(results["success_by_prefix"])
    fig, (left, right) = subplots(1, 2, figsize=(8, 3.2))
    left.plot(names, [results["success_by_prefix"][k] for k in names], "o-")
    expert = expert_mean(results)
    if expert is not None:
        left.axhline(expert, color="gray", linestyle="--", label="expert")
    left.set(xlabel="tokens k", ylabel="success rate", ylim=(0, 1.05))
    left.legend()
    right.plot(names, [results["latency_ms_by_prefix"][k] for k in names], "o-", color="C1")
    right.set(xlabel="tokens k", ylabel="ms per decision (batch 1)")
    save_figure(fig, path)


def rl_table(results: dict) -> str:
    """Success before and after RL fine-tuning (overall with binomial standard errors, then per task).

    Examples:
        >>> print(rl_table({"success_before": 0.3, "success_after": 0.5, "episodes": 100, "env_steps": 5000,
        ...                 "success_before_by_task": {"a": 0.3}, "success_after_by_task": {"a": 0.5}}))
        | | success | ± s.e. | a | env steps |
        |---|---|---|---|---|
        | before | 0.300 | 0.046 | 0.30 | 0 |
        | after | 0.500 | 0.050 | 0.50 | 5000 |
        <BLANKLINE>
    """
    tasks = list(results["success_before_by_task"])
    ids = "mean_ids_before" in results  # ids per decision (an adaptive-depth run)
    lines = ["| | success | ± s.e. | " + " | ".join(tasks) + " | env steps |" + (" ids / decision |" if ids else ""),
             "|---" * (len(tasks) + 4 + ids) + "|"]
    for name, steps in (("before", 0), ("after", results["env_steps"])):
        success = results[f"success_{name}"]
        se = math.sqrt(success * (1 - success) / results["episodes"])
        per_task = " | ".join(f"{results[f'success_{name}_by_task'][t]:.2f}" for t in tasks)
        extra = f" {results[f'mean_ids_{name}']:.2f} |" if ids else ""
        lines.append(f"| {name} | {success:.3f} | {se:.3f} | {per_task} | {steps} |{extra}")
    return "\n".join(lines) + "\n"


def plot_rl_curve(results: dict, path: str | os.PathLike) -> None:
    """Success versus env steps during fine-tuning: the fixed evaluation episodes (points) and the training
    rollouts (a moving average over iterations)."""
    fig, ax = subplots(figsize=(5.5, 3.4))
    train = results["train_curve"]
    if train:
        window = max(1, len(train) // 10)
        values = [t["success"] for t in train]
        smooth = [sum(values[max(0, i - window + 1) : i + 1]) / len(values[max(0, i - window + 1) : i + 1])
                  for i in range(len(values))]
        ax.plot([t["env_steps"] for t in train], smooth, color="C1", alpha=0.8,
                label=f"training rollouts (mean of {window})")
    curve = results["curve"]
    sizes = sorted({c.get("episodes", 0) for c in curve})
    ax.plot([c["env_steps"] for c in curve], [c["success"] for c in curve], "o-", color="C0",
            label="fixed evaluation episodes (" + " / ".join(map(str, sizes)) + ")")
    ax.set(xlabel="env steps", ylabel="success rate", ylim=(0, 1.05))
    ax.legend()
    save_figure(fig, path)
