"""Means with 95% intervals over seeds (and episodes): what a claim that one method beats another needs.

A closed-loop success figure stands on ``S`` seeds (each with its own demos, training and evaluation episodes)
and, within each seed, ``n`` episodes per task. :func:`success_interval` is a two-level bootstrap: resample
the seeds with replacement, then, inside each drawn seed, each task's episodes (a binomial draw at that seed's
task success rate, which is exactly what resampling its 0/1 outcomes with replacement gives); the statistic
is the mean over seeds of the mean over tasks. It is written here because ``scipy.stats.bootstrap``
resamples one level only. :func:`mean_interval` is the Student-t interval of a per-seed figure (a tokenizer's
MSE, a wall time), where there is no inner level.

Examples:
    >>> runs = [{"a": (40, 50), "b": (10, 50)}, {"a": (35, 50), "b": (15, 50)}, {"a": (45, 50), "b": (5, 50)}]
    >>> s = success_interval(runs)
    >>> round(s["mean"], 3), s["seeds"], s["episodes"]
    (0.5, 3, 300)
    >>> s["low"] < s["mean"] < s["high"]
    True
    >>> m = mean_interval([0.010, 0.012, 0.011])
    >>> round(m["mean"], 4), round(m["high"] - m["mean"], 4)
    (0.011, 0.0025)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats as scipy_stats

Counts = Mapping[str, tuple[int, int]]
"""One seed's outcomes: ``{task: (successes, episodes)}``."""


def counts_from_eval(success_by_task: Mapping[str, float], episodes: int) -> dict[str, tuple[int, int]]:
    """An evaluation's ``success_by_task`` and total ``episodes`` (split evenly over tasks) → :data:`Counts`."""
    per_task, rest = divmod(episodes, len(success_by_task))
    if rest:
        raise ValueError(f"{episodes} episodes do not split evenly over {len(success_by_task)} tasks")
    return {task: (round(rate * per_task), per_task) for task, rate in success_by_task.items()}


def success_interval(runs: Sequence[Counts], level: float = 0.95, samples: int = 10_000, seed: int = 0) -> dict:
    """Mean success over seeds and tasks with a two-level bootstrap interval.

    Args:
        runs: one :data:`Counts` per seed, all over the same tasks.
        level: the interval's coverage.
        samples: bootstrap resamples.
        seed: the bootstrap's random seed (the interval is reproducible).

    Returns:
        ``{"mean", "low", "high", "seed_std", "seeds", "episodes"}``; ``seed_std`` is the sample standard
        deviation of the per-seed means (0 for one seed).
    """
    if not runs:
        raise ValueError("success_interval needs at least one run")
    rates, episodes = _rates(runs, sorted(runs[0]))
    per_seed = rates.mean(1)  # [S]
    rng = np.random.default_rng(seed)
    S = len(runs)
    boot = _resampled(rates, episodes, rng.integers(0, S, size=(samples, S)), rng)  # seeds with replacement
    low, high = _quantiles(boot, level)
    return {"mean": float(per_seed.mean()), "low": low, "high": high,
            "seed_std": float(per_seed.std(ddof=1)) if S > 1 else 0.0, "seeds": S, "episodes": int(episodes.sum())}


def _rates(runs: Sequence[Counts], tasks: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Checked success rates and episode counts, both ``[S, T]`` (seeds × ``tasks``)."""
    if any(sorted(run) != tasks for run in runs):
        raise ValueError(f"every run must cover the same tasks {tasks}, got {[sorted(r) for r in runs]}")
    wins = np.array([[run[t][0] for t in tasks] for run in runs], dtype=np.int64)
    episodes = np.array([[run[t][1] for t in tasks] for run in runs], dtype=np.int64)
    if (episodes < 1).any() or (wins < 0).any() or (wins > episodes).any():
        raise ValueError("each task needs 0 <= successes <= episodes and at least one episode")
    return wins / episodes, episodes


def _resampled(rates: np.ndarray, episodes: np.ndarray, drawn: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The statistic over bootstrap draws ``[N]``: the seeds ``drawn [N, S]``, then each drawn seed's episodes per
    task binomially at its rate, averaged over seeds and tasks."""
    return (rng.binomial(episodes[drawn], rates[drawn]) / episodes[drawn]).mean(axis=(1, 2))


def _quantiles(boot: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(boot, [tail, 1.0 - tail])
    return float(low), float(high)


def paired_difference(runs_a: Sequence[Counts], runs_b: Sequence[Counts], level: float = 0.95,
                      samples: int = 10_000, seed: int = 0) -> dict:
    """Mean success of A minus B, paired by seed (``runs_a[i]`` and ``runs_b[i]`` share seed ``i``: its demos and
    evaluation episodes), with a two-level bootstrap interval: the seeds are drawn together for both methods, then
    each method's episodes per task binomially, as in :func:`success_interval`. Pairing removes what a seed does to
    both methods alike, so the interval is narrower than the two separate ones suggest when the seeds move them
    together.

    Returns:
        ``{"mean", "low", "high", "per_seed", "seeds"}``; ``per_seed``: the differences of the per-seed means.

    Examples:
        >>> a = [{"x": (30, 50)}, {"x": (20, 50)}]
        >>> b = [{"x": (25, 50)}, {"x": (15, 50)}]
        >>> d = paired_difference(a, b)
        >>> round(d["mean"], 2), [round(v, 2) for v in d["per_seed"]], d["low"] < d["mean"] < d["high"]
        (0.1, [0.1, 0.1], True)
    """
    if len(runs_a) != len(runs_b) or not runs_a:
        raise ValueError(f"paired_difference needs the same number of seeds for both methods (at least one), "
                         f"got {len(runs_a)} and {len(runs_b)}")
    tasks = sorted(runs_a[0])
    (rates_a, episodes_a), (rates_b, episodes_b) = _rates(runs_a, tasks), _rates(runs_b, tasks)
    rng = np.random.default_rng(seed)
    S = len(runs_a)
    drawn = rng.integers(0, S, size=(samples, S))  # [N, S]: the same seeds for both methods
    boot = _resampled(rates_a, episodes_a, drawn, rng) - _resampled(rates_b, episodes_b, drawn, rng)
    low, high = _quantiles(boot, level)
    per_seed = rates_a.mean(1) - rates_b.mean(1)
    return {"mean": float(per_seed.mean()), "low": low, "high": high, "per_seed": [float(v) for v in per_seed],
            "seeds": S}


def mean_interval(values: Sequence[float], level: float = 0.95) -> dict:
    """Mean of per-seed ``values`` with the Student-t interval (``low == high == mean`` for one value)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("mean_interval needs at least one value")
    mean = float(x.mean())
    half = 0.0
    if x.size > 1:
        half = float(scipy_stats.t.ppf(0.5 + level / 2.0, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size))
    return {"mean": mean, "low": mean - half, "high": mean + half, "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
            "n": int(x.size)}


__all__ = ["Counts", "counts_from_eval", "mean_interval", "paired_difference", "success_interval"]
