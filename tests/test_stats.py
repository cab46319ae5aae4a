"""paper_repro.core.stats: the closed-form intervals against published values, the bootstraps on
constructed cases whose answer is known, determinism, and bad input."""

import math

import numpy as np
import pytest

from paper_repro.core import stats


@pytest.mark.parametrize("k, n, low, high", [
    # Newcombe (1998), Stat. Med. 17:857, Table I (method 3, Wilson score without correction)
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718), (29, 29, 0.8830, 1.0)])
def test_wilson_matches_the_published_values(k, n, low, high):
    assert stats.wilson_interval(k, n) == pytest.approx((low, high), abs=5e-5)


@pytest.mark.parametrize("counts, d, low, high", [
    # Newcombe (1998), Stat. Med. 17:873, Table II, method 10 (hybrid score)
    ((56, 70, 48, 80), 0.2, 0.0524, 0.3339), ((9, 10, 3, 10), 0.6, 0.1705, 0.8090),
    ((5, 56, 0, 29), 5 / 56, -0.0381, 0.1926), ((0, 10, 0, 20), 0.0, -0.1611, 0.2775),
    ((10, 10, 0, 20), 1.0, 0.6791, 1.0), ((10, 10, 0, 10), 1.0, 0.6075, 1.0)])
def test_newcombe_matches_the_published_examples(counts, d, low, high):
    est, lo, hi = stats.newcombe(*counts)
    assert est == pytest.approx(d)
    assert (lo, hi) == pytest.approx((low, high), abs=5e-5)


def test_bad_counts_raise_naming_the_argument():
    for args, name in (((5, 4), "k"), ((0, 0), "n"), ((math.nan, 4), "k"), ((True, 4), "k"),
                       ((1.5, 4), "k")):
        with pytest.raises(ValueError, match=name):
            stats.wilson_interval(*args)
    with pytest.raises(ValueError, match="z"):
        stats.wilson_interval(1, 4, z=0)
    with pytest.raises(ValueError, match="k2"):
        stats.newcombe(1, 4, 5, 4)
    with pytest.raises(ValueError, match="successes"):
        stats.hierarchical_rate([5, 1], [4, 4])
    with pytest.raises(ValueError, match="successes"):
        stats.hierarchical_rate([1, 2], [4])
    with pytest.raises(ValueError, match="successes"):
        stats.hierarchical_rate([], [])
    with pytest.raises(ValueError, match="k1 and k2"):
        stats.hierarchical_rate_difference([1, 2], [4, 4], [1], [4])
    with pytest.raises(ValueError, match="a and b"):
        stats.seed_rate_difference({}, {0: (1, 2)})


def test_bad_samples_raise_naming_the_argument():
    mean = lambda w, x: stats.mean(w, x)  # noqa: E731
    x = np.arange(5.0)
    cases = [(lambda: stats.paired_bootstrap((np.array([]),), mean), "samples\\[0\\]"),
             (lambda: stats.paired_bootstrap((x, x[:3]), mean), "first axis"),
             (lambda: stats.paired_bootstrap((np.r_[x, np.nan],), mean), "samples\\[0\\].*NaN"),
             (lambda: stats.paired_bootstrap(x, mean), "tuple"),
             (lambda: stats.paired_bootstrap((x,), mean, resamples=0), "resamples"),
             (lambda: stats.paired_bootstrap((x,), mean, level=1.0), "level"),
             (lambda: stats.clustered_bootstrap((x,), [0, 1], mean), "clusters"),
             (lambda: stats.paired_bootstrap_ratio(x, np.zeros(5)), "den"),
             (lambda: stats.paired_bootstrap_ratio(x, x[:4]), "num and den"),
             (lambda: stats.paired_bootstrap_ratio([], []), "num"),
             (lambda: stats.hierarchical_bootstrap([], mean), "groups"),
             (lambda: stats.hierarchical_bootstrap([(x,), (x, x)], mean), "same number"),
             (lambda: stats.hierarchical_bootstrap([(x,), (np.array([]),)], mean),
              "groups\\[1\\]\\[0\\]"),
             (lambda: stats.hierarchical_mean([1.0, np.nan], [0.1, 0.1]), "means"),
             (lambda: stats.hierarchical_mean([1.0, 2.0], [0.1, -0.1]), "ses"),
             (lambda: stats.hierarchical_mean([1.0, 2.0], [0.1]), "means and ses"),
             (lambda: stats.paired_bootstrap((x,), lambda w, a: w.sum(1) * np.nan), "statistic")]
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()


def test_weighted_mean_and_median_match_numpy_on_repeated_samples():
    rng = np.random.default_rng(1)
    x = rng.normal(size=7)
    w = rng.integers(0, 4, (50, 7))
    w[:, 0] += 1  # no empty resample
    expanded = [np.repeat(x, row) for row in w]
    assert stats.mean(w, x) == pytest.approx([e.mean() for e in expanded])
    assert stats.median(w, x) == pytest.approx([np.median(e) for e in expanded])


def test_bootstraps_are_deterministic_for_a_fixed_seed():
    rng = np.random.default_rng(0)
    num, den = rng.gamma(2.0, size=60), rng.gamma(2.0, size=60)
    clusters = np.repeat(np.arange(12), 5)
    assert stats.paired_bootstrap_ratio(num, den, seed=3) == \
        stats.paired_bootstrap_ratio(num, den, seed=3)
    assert stats.paired_bootstrap_ratio(num, den, seed=3) != \
        stats.paired_bootstrap_ratio(num, den, seed=4)
    assert stats.clustered_bootstrap_ratio(num, den, clusters, seed=3) == \
        stats.clustered_bootstrap_ratio(num, den, clusters, seed=3)
    assert stats.hierarchical_rate([3, 8, 5], [10, 10, 10], seed=2) == \
        stats.hierarchical_rate([3, 8, 5], [10, 10, 10], seed=2)
    assert stats.hierarchical_mean([1.0, 2.0, 4.0], [0.1, 0.2, 0.1], seed=2) == \
        stats.hierarchical_mean([1.0, 2.0, 4.0], [0.1, 0.2, 0.1], seed=2)


def test_paired_bootstrap_of_a_mean_agrees_with_normal_theory():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=400)
    est, lo, hi = stats.paired_bootstrap((x,), stats.mean, resamples=4000)
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x))
    assert est == pytest.approx(x.mean())
    assert (lo, hi) == pytest.approx((x.mean() - half, x.mean() + half), abs=0.1 * half)


def test_paired_bootstrap_interval_covers_the_true_mean_about_95_percent():
    rng = np.random.default_rng(0)
    hits = 0
    for rep in range(200):
        x = rng.normal(1.0, 1.0, size=40)
        _, lo, hi = stats.paired_bootstrap((x,), stats.mean, resamples=500, seed=rep)
        hits += lo <= 1.0 <= hi
    assert 0.88 <= hits / 200 <= 0.99


def test_paired_ratio_uses_the_pairing():
    # num = 2 den exactly on every row: the paired ratio is 2 in every resample, however
    # variable den is; an unpaired bootstrap would give a wide interval
    den = np.random.default_rng(0).lognormal(0.0, 1.0, size=50)
    ratio, lo, hi = stats.paired_bootstrap_ratio(2 * den, den)
    assert (ratio, lo, hi) == pytest.approx((2.0, 2.0, 2.0))


def test_clustered_bootstrap_with_identical_windows_equals_the_episode_bootstrap():
    episodes = np.random.default_rng(0).normal(size=20)
    windows = np.repeat(episodes, 8)  # 8 perfectly correlated windows per episode
    clustered = stats.clustered_bootstrap((windows,), np.repeat(np.arange(20), 8), stats.mean,
                                          seed=5)
    episode_level = stats.paired_bootstrap((episodes,), stats.mean, seed=5)
    assert clustered == pytest.approx(episode_level, abs=1e-12)
    # treating the windows as independent is ~sqrt(8) times too narrow
    _, lo, hi = stats.paired_bootstrap((windows,), stats.mean, seed=5)
    assert (episode_level[2] - episode_level[1]) > 2 * (hi - lo)


def test_hierarchical_rate_is_wider_than_pooled_wilson_when_seeds_differ():
    k, n = [10, 50, 90], [100, 100, 100]
    rate, lo, hi = stats.hierarchical_rate(k, n)
    w_lo, w_hi = stats.wilson_interval(150, 300)
    assert rate == pytest.approx(0.5)
    assert hi - lo > 3 * (w_hi - w_lo)
    assert lo < 0.3 and hi > 0.7


def test_hierarchical_rate_with_one_seed_is_close_to_wilson():
    _, lo, hi = stats.hierarchical_rate([300], [1000], resamples=4000)
    assert (lo, hi) == pytest.approx(stats.wilson_interval(300, 1000), abs=0.006)


def test_hierarchical_counts_agree_with_the_per_episode_bootstrap():
    k1, k2, n = [20, 60, 35], [10, 30, 25], 100
    outcomes = [np.r_[np.ones(k), np.zeros(n - k)] for k in k1]
    counts = stats.hierarchical_rate(k1, [n] * 3, resamples=4000)
    episodes = stats.hierarchical_bootstrap([(o,) for o in outcomes], stats.mean,
                                            resamples=4000)
    assert counts == pytest.approx(episodes, abs=0.02)
    # the difference, episodes unpaired: shuffle each method's outcomes independently
    rng = np.random.default_rng(0)
    groups = [tuple(rng.permutation(np.r_[np.ones(k), np.zeros(n - k)]) for k in pair)
              for pair in zip(k1, k2, strict=True)]
    diff = stats.hierarchical_bootstrap(groups, lambda w, a, b: stats.mean(w, a)
                                        - stats.mean(w, b), resamples=4000)
    assert stats.hierarchical_rate_difference(k1, [n] * 3, k2, [n] * 3, resamples=4000) == \
        pytest.approx(diff, abs=0.025)


def test_hierarchical_bootstrap_keeps_episode_pairs_together():
    # two methods that agree on 95% of the episodes of each seed: the paired interval is much
    # narrower than the count-based (unpaired within seed) one
    rng = np.random.default_rng(0)
    groups = []
    for p in (0.3, 0.5, 0.7):
        a = (rng.random(200) < p).astype(float)
        b = np.where(rng.random(200) < 0.05, 1 - a, a)
        groups.append((a, b))
    _, lo, hi = stats.hierarchical_bootstrap(groups, lambda w, a, b: stats.mean(w, a)
                                             - stats.mean(w, b))
    k1, k2 = [int(a.sum()) for a, _ in groups], [int(b.sum()) for _, b in groups]
    _, ulo, uhi = stats.hierarchical_rate_difference(k1, [200] * 3, k2, [200] * 3)
    assert hi - lo < 0.6 * (uhi - ulo)


def test_hierarchical_mean():
    assert stats.hierarchical_mean([2.0], [0.5]) == pytest.approx((2.0, 2.0 - 0.98, 2.98))
    m, lo, hi = stats.hierarchical_mean([0.0, 1.0, 2.0], [0.01, 0.01, 0.01])
    assert m == pytest.approx(1.0)
    assert lo < 0.5 and hi > 1.5  # seed-to-seed spread dominates the tiny within-seed se


def test_seed_rate_difference_picks_newcombe_or_the_hierarchical_bootstrap():
    assert stats.seed_rate_difference({0: (56, 70)}, {0: (48, 80)}) == \
        pytest.approx(stats.newcombe(56, 70, 48, 80))
    a, b = {0: (90, 100), 1: (50, 100), 2: (20, 100)}, {0: (40, 100), 1: (40, 100), 2: (40, 100)}
    d, lo, hi = stats.seed_rate_difference(a, b)
    assert (d, lo, hi) == stats.hierarchical_rate_difference([90, 50, 20], [100] * 3, [40] * 3,
                                                             [100] * 3)
    n_d, n_lo, n_hi = stats.newcombe(160, 300, 120, 300)
    assert d == pytest.approx(n_d) and hi - lo > 2 * (n_hi - n_lo)


def test_cluster_se_reduces_to_the_textbook_cases():
    rng = np.random.default_rng(3)
    x = rng.normal(size=40)
    # one row per cluster: the usual standard error of the mean
    assert np.isclose(stats.cluster_se(x, np.arange(40)), x.std(ddof=1) / np.sqrt(40))
    # k identical rows per cluster: the standard error of the C cluster means
    means = rng.normal(size=10)
    rows, labels = np.repeat(means, 4), np.repeat(np.arange(10), 4)
    assert np.isclose(stats.cluster_se(rows, labels), means.std(ddof=1) / np.sqrt(10))
    # correlated rows make it wider than the naive i.i.d. formula
    assert stats.cluster_se(rows, labels) > rows.std(ddof=1) / np.sqrt(len(rows))
    with pytest.raises(ValueError, match="clusters"):
        stats.cluster_se(x, np.arange(39))
    assert math.isnan(stats.cluster_se(x, np.zeros(40)))  # one cluster: undefined

