"""The seed-level rule of issue 40: the Student-t interval over per-seed differences, its union
with the hierarchical bootstrap, and a simulation of their coverage on data whose true
difference is known."""

import numpy as np
import pytest

from paper_repro.core import stats


def test_t_interval_matches_the_textbook():
    # diffs 1, 2, 3: mean 2, sd 1; t_{2, 0.975} = 4.302653 (published tables)
    est, lo, hi = stats.seed_t_interval([1.0, 2.0, 3.0])
    half = 4.302653 / np.sqrt(3)
    assert est == 2.0 and lo == pytest.approx(2 - half, abs=1e-5)
    assert hi == pytest.approx(2 + half, abs=1e-5)
    # 90%: t_{4, 0.95} = 2.131847
    d = np.array([0.1, -0.2, 0.05, 0.3, 0.0])
    _, lo, hi = stats.seed_t_interval(d, level=0.90)
    assert hi - lo == pytest.approx(2 * 2.131847 * d.std(ddof=1) / np.sqrt(5), abs=1e-6)


@pytest.mark.parametrize("diffs, match", [([0.1], "at least 2 seeds"),
                                          ([[0.1, 0.2]], "at least 2 seeds"),
                                          ([0.1, float("nan")], "NaN")])
def test_t_interval_refuses_bad_input(diffs, match):
    with pytest.raises(ValueError, match=match):
        stats.seed_t_interval(diffs)


def test_the_rule_is_the_union_of_both_intervals():
    k1, n1 = [60, 70, 40, 55, 65], [100] * 5
    k2, n2 = [50, 52, 48, 45, 60], [100] * 5
    r = stats.seed_level_difference(k1, n1, k2, n2)
    d = np.array(k1) / 100 - np.array(k2) / 100
    assert r["estimate"] == pytest.approx(d.mean())
    assert (r["t_low"], r["t_high"]) == pytest.approx(stats.seed_t_interval(d)[1:])
    assert (r["boot_low"], r["boot_high"]) == pytest.approx(
        stats.hierarchical_rate_difference(k1, n1, k2, n2)[1:])
    assert r["low"] == min(r["t_low"], r["boot_low"])
    assert r["high"] == max(r["t_high"], r["boot_high"])
    with pytest.raises(ValueError, match="at least 2"):
        stats.seed_level_difference([1], [10], [2], [10])


def _draw(rng, seeds, episodes, a, b, shared, own):
    """Per-seed success counts of two methods: ``p = sigmoid(mean + u_s + v_s)``, ``u_s``
    shared by both methods of seed ``s`` (its data, its initialisation), ``v_s`` its own."""
    u = rng.normal(0, shared, seeds)
    p1 = 1 / (1 + np.exp(-(a + u + rng.normal(0, own, seeds))))
    p2 = 1 / (1 + np.exp(-(b + u + rng.normal(0, own, seeds))))
    return rng.binomial(episodes, p1), rng.binomial(episodes, p2)


def test_coverage_of_the_rules_by_simulation():
    # 1,000 simulated comparisons of 5 training seeds x 100 episodes, where the seed moves a
    # method's success as it does in release 1 (tens of points); the true difference is the
    # population mean of p1 - p2 over seeds, by Monte Carlo
    rng = np.random.default_rng(0)
    seeds, episodes, a, b, shared, own = 5, 100, 0.4, 0.0, 0.5, 0.6
    big = np.random.default_rng(1)
    u = big.normal(0, shared, 2_000_000)
    truth = np.mean(1 / (1 + np.exp(-(a + u + big.normal(0, own, u.size))))
                    - 1 / (1 + np.exp(-(b + u + big.normal(0, own, u.size)))))
    hits = {"t": 0, "boot": 0, "rule": 0}
    for i in range(1000):
        k1, k2 = _draw(rng, seeds, episodes, a, b, shared, own)
        r = stats.seed_level_difference(k1, [episodes] * seeds, k2, [episodes] * seeds,
                                        resamples=1000, seed=i)
        hits["t"] += r["t_low"] <= truth <= r["t_high"]
        hits["boot"] += r["boot_low"] <= truth <= r["boot_high"]
        hits["rule"] += r["low"] <= truth <= r["high"]
    coverage = {k: v / 1000 for k, v in hits.items()}
    # the t-interval holds its 95% (1,000 draws: +-1.4 points is 2 standard errors); the
    # bootstrap over 5 seeds does not; the rule covers at least as often as the t-interval
    assert 0.936 <= coverage["t"] <= 0.964, coverage
    assert coverage["boot"] < 0.93, coverage
    assert coverage["rule"] >= coverage["t"], coverage
