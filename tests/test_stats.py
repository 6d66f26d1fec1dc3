import numpy as np
import pytest

from torchrl_oat.stats import counts_from_eval, mean_interval, paired_difference, success_interval


def test_success_interval_known_input():
    runs = [{"a": (30, 50), "b": (20, 50)}, {"a": (35, 50), "b": (25, 50)}]
    s = success_interval(runs, samples=4000)
    assert s["mean"] == pytest.approx(0.55) and s["seeds"] == 2 and s["episodes"] == 200
    assert s["seed_std"] == pytest.approx(np.std([0.5, 0.6], ddof=1))
    assert s["low"] < 0.55 < s["high"] and s["high"] - s["low"] < 0.3
    assert success_interval(runs, samples=4000) == s  # seeded: reproducible


def test_success_interval_widens_with_seed_disagreement_and_narrows_with_episodes():
    agree = [{"a": (50, 100)}] * 3
    disagree = [{"a": (20, 100)}, {"a": (50, 100)}, {"a": (80, 100)}]
    width = {name: success_interval(r)["high"] - success_interval(r)["low"] for name, r in
             (("agree", agree), ("disagree", disagree))}
    assert width["disagree"] > 2 * width["agree"]
    many = [{"a": (500, 1000)}] * 3
    assert success_interval(many)["high"] - success_interval(many)["low"] < width["agree"] / 2


def test_success_interval_coverage_on_simulated_seeds():
    """About 95% of intervals from simulated 3-seed experiments hold the true mean (seed effects + episodes)."""
    rng = np.random.default_rng(1)
    hits, trials = 0, 200
    for _ in range(trials):
        p = np.clip(0.5 + rng.normal(0, 0.05, size=3), 0, 1)
        runs = [{"a": (int(rng.binomial(200, q)), 200)} for q in p]
        s = success_interval(runs, samples=2000, seed=int(rng.integers(1 << 30)))
        hits += s["low"] <= 0.5 <= s["high"]
    assert hits / trials > 0.75  # a 3-seed percentile bootstrap undercovers somewhat; far below would be a bug


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="at least one run"):
        success_interval([])
    with pytest.raises(ValueError, match="same tasks"):
        success_interval([{"a": (1, 2)}, {"b": (1, 2)}])
    with pytest.raises(ValueError, match="successes <= episodes"):
        success_interval([{"a": (3, 2)}])
    with pytest.raises(ValueError, match="split evenly"):
        counts_from_eval({"a": 0.5, "b": 0.5}, 5)
    with pytest.raises(ValueError, match="at least one value"):
        mean_interval([])


def test_counts_and_mean_interval():
    assert counts_from_eval({"a": 0.5, "b": 0.25}, 8) == {"a": (2, 4), "b": (1, 4)}
    m = mean_interval([1.0])
    assert m["low"] == m["high"] == 1.0 and m["n"] == 1


def test_paired_difference_removes_what_a_seed_does_to_both():
    """Seeds far apart that move both methods alike: the paired interval is narrow and excludes 0, while the two
    separate intervals overlap."""
    a = [{"x": (60, 200)}, {"x": (120, 200)}, {"x": (180, 200)}]
    b = [{"x": (40, 200)}, {"x": (100, 200)}, {"x": (160, 200)}]
    d = paired_difference(a, b, samples=4000)
    assert d["mean"] == pytest.approx(0.1) and d["per_seed"] == pytest.approx([0.1, 0.1, 0.1]) and d["seeds"] == 3
    assert 0.0 < d["low"] < 0.1 < d["high"] < 0.2
    sa, sb = success_interval(a), success_interval(b)
    assert sa["low"] < sb["high"]  # unpaired, the intervals overlap
    assert paired_difference(a, b, samples=4000) == d  # seeded: reproducible
    same = paired_difference(a, a, samples=4000)
    assert same["mean"] == 0.0 and same["low"] < 0.0 < same["high"]  # episodes still resampled


def test_paired_difference_bad_inputs_raise():
    with pytest.raises(ValueError, match="same number of seeds"):
        paired_difference([{"x": (1, 2)}], [])
    with pytest.raises(ValueError, match="same tasks"):
        paired_difference([{"x": (1, 2)}], [{"y": (1, 2)}])
    with pytest.raises(ValueError, match="successes <= episodes"):
        paired_difference([{"x": (3, 2)}], [{"x": (1, 2)}])
