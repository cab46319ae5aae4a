"""Statistics: the one home of every interval the package reports.

Binomial rates (closed form):

- ``wilson_interval(k, n)``: Wilson score interval of one success rate;
- ``newcombe(k1, n1, k2, n2)``: Newcombe's hybrid score interval of ``p1 - p2``.

Bootstraps (numpy only; percentile intervals; a fixed ``seed`` gives the same answer). They
share one contract: ``statistic(w, *samples)`` gets the original arrays and a weight matrix
``w`` of shape ``(m, n)`` (how often each of the ``n`` rows is in each of ``m`` resamples) and
returns ``(m,)`` values, so a resample never copies the data; ``mean`` and ``median`` are the
weighted statistics most callers need, e.g. ``lambda w, a, b: mean(w, a) / mean(w, b)``.

- ``paired_bootstrap``: resample rows (one row = one unit, e.g. a benchmark repeat that
  times every case, or a held-out window scored by every method);
- ``clustered_bootstrap``: resample clusters (e.g. held-out episodes); all rows of a drawn
  cluster enter together, so correlated rows are not taken for independent evidence;
- ``hierarchical_bootstrap``: resample training seeds, then episodes within each drawn seed
  (per-episode arrays; episode ``j`` of a seed pairs the methods on one episode seed);
- ``hierarchical_rate`` / ``hierarchical_rate_difference`` / ``hierarchical_mean``: the same
  two levels from per-seed summaries (success counts, or a mean and its standard error), for
  tables that keep no per-episode rows; ``seed_rate_difference`` picks Newcombe (one seed)
  or the hierarchical bootstrap (several) from ``{seed: (k, n)}`` counts.

Seed-level rule (the training seed is the unit of replication): ``seed_t_interval``, the
Student-t interval over per-seed differences, and ``seed_level_difference``, the union of it
with the hierarchical bootstrap (the wider of the two on each side): with three to five seeds
the bootstrap's percentile interval is about the seeds' range and covers well under 95%; the
t-interval's coverage is the nominal one when the per-seed differences are near normal
(``tests/test_stats.py`` simulates both).

Shared arguments: ``resamples`` (number of resamples ``m``), ``seed`` (of
``numpy.random.default_rng``), ``level`` (coverage; 95% where a function has none), ``z`` (the
normal quantile, 1.96 for 95%). Every interval function returns ``(estimate, low, high)``
(``newcombe`` too; ``wilson_interval`` only ``(low, high)``) and raises ``ValueError``, naming
the argument, on empty, NaN or mismatched arrays, bad counts (not integers ``0 <= k <= n``,
``n >= 1``) or bad options.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats as _scipy_stats

Statistic = Callable[..., np.ndarray]
CHUNK = 100  # resamples drawn at once (bounds memory; fixed: the hierarchical draws depend on it)


def _check_count(k, n, names=("k", "n")) -> None:
    ok = all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in (k, n))
    if not ok or n < 1 or not 0 <= k <= n:
        raise ValueError(f"need integers 0 <= {names[0]} <= {names[1]} and {names[1]} >= 1, "
                         f"got {names[0]}={k!r}, {names[1]}={n!r}")


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of a binomial proportion ``p = k / n`` (``k``
    successes of ``n`` trials; ``z > 0``).

    ``(c - h, c + h)`` with ``c = (p + z^2 / 2n) / (1 + z^2 / n)`` and
    ``h = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2)``, clipped to ``[0, 1]``.
    """
    _check_count(k, n)
    if not z > 0:
        raise ValueError(f"z must be > 0, got {z!r}")
    p, z2 = k / n, z * z
    denom = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # exactly 0 at k = 0 and 1 at k = n (where c - h and c + h are 0 and 1 in exact
    # arithmetic; in floats 1 - 1e-16 would exclude a genuine 100/100)
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def newcombe(k1: int, n1: int, k2: int, n2: int, z: float = 1.96) -> tuple[float, float, float]:
    """``d = p1 - p2`` and Newcombe's hybrid score interval (Newcombe 1998, method 10).

    With ``(l_i, u_i)`` the Wilson interval of ``p_i = k_i / n_i``:
    ``(d - sqrt((p1 - l1)^2 + (u2 - p2)^2), d + sqrt((u1 - p1)^2 + (p2 - l2)^2))``.
    For independent samples (``k_i`` successes of ``n_i`` trials); with paired outcomes it is
    conservative. Returns ``(d, low, high)``, the bounds clipped to ``[-1, 1]``.
    """
    _check_count(k1, n1, ("k1", "n1"))
    _check_count(k2, n2, ("k2", "n2"))
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return (d, max(-1.0, d - math.hypot(p1 - l1, u2 - p2)),
            min(1.0, d + math.hypot(u1 - p1, p2 - l2)))


# --------------------------------------------------------------------- weighted statistics


def mean(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Weighted mean ``sum_i w_ri x_i / sum_i w_ri`` of ``(n,)`` values ``x`` per resample
    ``r`` of the ``(m, n)`` non-negative weights ``w``: ``(m,)``."""
    return (w * x).sum(axis=1) / w.sum(axis=1)


def median(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Median of each resample, ``np.median(np.repeat(x, w_r))`` for integer weights ``w_r``
    (``w`` and ``x`` as in ``mean``).

    With ``T = sum_i w_ri`` and ``x`` sorted, the mean of the order statistics of ranks
    ``floor((T + 1) / 2)`` and ``floor(T / 2) + 1`` (1-based).
    """
    order = np.argsort(x, kind="stable")
    xs, cw = x[order], np.cumsum(w[:, order], axis=1)
    total = cw[:, -1:]
    lo = np.argmax(cw >= np.floor((total + 1) / 2), axis=1)
    hi = np.argmax(cw >= np.floor(total / 2) + 1, axis=1)
    return (xs[lo] + xs[hi]) / 2


# --------------------------------------------------------------------------- bootstraps


def _array(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0 or len(a) == 0:
        raise ValueError(f"{name} must be a non-empty array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _samples(samples, name: str = "samples") -> list[np.ndarray]:
    if isinstance(samples, np.ndarray) or not isinstance(samples, tuple | list) or not samples:
        raise ValueError(f"{name} must be a non-empty tuple of arrays")
    arrays = [_array(a, f"{name}[{i}]") for i, a in enumerate(samples)]
    if len({len(a) for a in arrays}) > 1:
        raise ValueError(f"{name} must share their first axis, got lengths "
                         f"{[len(a) for a in arrays]}")
    return arrays


def _check_options(resamples, level) -> None:
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 1:
        raise ValueError(f"resamples must be an integer >= 1, got {resamples!r}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")


def _counts(rng: np.random.Generator, m: int, c: int) -> np.ndarray:
    """``(m, c)`` counts of ``c`` draws with replacement from ``c`` units, per resample."""
    idx = rng.integers(0, c, (m, c)) + c * np.arange(m)[:, None]
    return np.bincount(idx.ravel(), minlength=m * c).reshape(m, c)


def _resample(draw: Callable, resamples: int, seed: int) -> np.ndarray:
    """The ``(resamples,)`` values of ``draw(rng, m)``, drawn ``CHUNK`` resamples at a time."""
    rng = np.random.default_rng(seed)
    return np.concatenate([draw(rng, min(CHUNK, resamples - start))
                           for start in range(0, resamples, CHUNK)])


def _percentiles(boot: np.ndarray, tail: float = 2.5) -> tuple[float, float]:
    """The ``tail`` and ``100 - tail`` percentiles of the resampled values."""
    low, high = np.percentile(boot, [tail, 100 - tail])
    return float(low), float(high)


def _run(weights: Callable, statistic: Statistic, arrays, n: int, resamples: int, seed: int,
         level: float) -> tuple[float, float, float]:
    """Estimate (all weights 1) and the percentile interval of ``statistic`` over resamples
    whose ``(m, n)`` weights ``weights(rng, m)`` draws."""
    estimate = np.asarray(statistic(np.ones((1, n)), *arrays), dtype=float).reshape(-1)
    if estimate.shape != (1,) or not np.isfinite(estimate[0]):
        raise ValueError(f"statistic must return one finite value per resample, got {estimate}")
    boot = _resample(lambda rng, m: np.asarray(statistic(weights(rng, m), *arrays),
                                               dtype=float).reshape(m), resamples, seed)
    if not np.isfinite(boot).all():
        raise ValueError("statistic returned NaN or inf on a resample (e.g. a zero denominator)")
    return float(estimate[0]), *_percentiles(boot, 50 * (1 - level))


def cluster_se(x, clusters) -> float:
    """Cluster-robust standard error of the mean of ``x`` (rows of a cluster are correlated,
    clusters independent): with ``m = mean(x)``, ``S_c = sum_{i in c} (x_i - m)`` over the
    ``C`` clusters, ``se^2 = C / (C - 1) * sum_c S_c^2 / n^2``. With one row per cluster it is
    the usual ``std(x, ddof=1) / sqrt(n)``; with a single cluster it is undefined: NaN (a
    "significantly different" test on it is then false).

    Args:
        x: ``(n,)`` values (e.g. per-window validation errors or their paired differences).
        clusters: ``(n,)`` cluster label of each value (e.g. the held-out episode).
    """
    x = _array(x, "x")
    labels = np.asarray(clusters)
    if labels.shape != x.shape:
        raise ValueError(f"clusters must have shape {x.shape}, got {labels.shape}")
    _, inverse = np.unique(labels, return_inverse=True)
    c = int(inverse.max()) + 1
    if c < 2:
        return float("nan")
    sums = np.bincount(inverse, weights=x - x.mean(), minlength=c)
    return float(np.sqrt(c / (c - 1) * (sums ** 2).sum()) / len(x))


def clustered_bootstrap(samples: Sequence, clusters, statistic: Statistic, resamples: int = 2000,
                        seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """Cluster bootstrap: draw ``C`` clusters with replacement, every row of a drawn cluster
    enters the resample (``w_ri`` = how often row ``i``'s cluster was drawn in resample ``r``).

    The interval is the ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles of
    ``statistic(w, *samples)`` over ``resamples`` draws; the estimate is the statistic with
    all weights 1 (it and every resample must be finite).

    Args:
        samples: tuple of arrays of shape ``(n, ...)`` (rows aligned across arrays).
        clusters: ``(n,)`` cluster label of each row (e.g. the held-out episode of a window).
        statistic: ``statistic(w, *samples) -> (m,)`` with ``w`` of shape ``(m, n)``.
    """
    arrays = _samples(samples)
    _check_options(resamples, level)
    labels = np.asarray(clusters)
    if labels.shape != (len(arrays[0]),):
        raise ValueError(f"clusters must have shape ({len(arrays[0])},), got {labels.shape}")
    _, inverse = np.unique(labels, return_inverse=True)
    c = int(inverse.max()) + 1
    return _run(lambda rng, m: _counts(rng, m, c)[:, inverse], statistic, arrays,
                len(labels), resamples, seed, level)


def paired_bootstrap(samples: Sequence, statistic: Statistic, resamples: int = 2000,
                     seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """Paired bootstrap: draw ``n`` rows with replacement, the same rows from every array
    (row ``i`` of every array is one unit): ``clustered_bootstrap`` with one row per cluster.
    """
    arrays = _samples(samples)
    return clustered_bootstrap(arrays, np.arange(len(arrays[0])), statistic, resamples, seed,
                               level)


def clustered_bootstrap_ratio(num, den, clusters, resamples: int = 2000,
                              seed: int = 0) -> tuple[float, float, float]:
    """``mean(num) / mean(den)`` over rows and its cluster bootstrap 95% interval: ``num`` and
    ``den`` are ``(n,)`` values on the same rows (e.g. two methods' losses per held-out window),
    ``clusters`` the ``(n,)`` label of each row (all rows of a cluster, e.g. the windows of one
    held-out episode, move together). ``mean(den)`` must not be 0.
    """
    num, den = _array(num, "num"), _array(den, "den")
    if num.shape != den.shape:
        raise ValueError(f"num and den must have the same shape, got {num.shape}, {den.shape}")
    if den.mean() == 0:
        raise ValueError("den has mean 0: the ratio is undefined")
    return clustered_bootstrap((num, den), clusters, lambda w, a, b: mean(w, a) / mean(w, b),
                               resamples, seed)


def paired_bootstrap_ratio(num, den, resamples: int = 2000,
                           seed: int = 0) -> tuple[float, float, float]:
    """``mean(num) / mean(den)`` and its paired bootstrap 95% interval (rows resampled
    together): ``clustered_bootstrap_ratio`` with one row per cluster."""
    num = _array(num, "num")
    return clustered_bootstrap_ratio(num, den, np.arange(len(num)), resamples, seed)


def hierarchical_bootstrap(groups: Sequence, statistic: Statistic, resamples: int = 2000,
                           seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """Two-level bootstrap: draw ``S`` training seeds with replacement, then, for each drawn
    copy of seed ``s``, ``n_s`` of its episodes with replacement.

    A seed drawn ``c`` times gives its episodes multinomial weights ``Mult(c n_s, 1/n_s)`` (the
    sum of ``c`` independent episode draws). The arrays of a seed are resampled together, so
    ``(a_s, b_s)`` with episode ``j`` of both on one episode seed gives a paired difference:
    ``lambda w, a, b: mean(w, a) - mean(w, b)``. The statistic sees the seeds' rows
    concatenated in ``groups`` order.

    Args:
        groups: one tuple of arrays per training seed, each array ``(n_s, ...)``, the same
            number of arrays for every seed.
        statistic: ``statistic(w, *arrays) -> (m,)``, ``w`` of shape ``(m, sum_s n_s)``; the
            estimate (all weights 1) pools every episode of every seed.
    """
    if not isinstance(groups, tuple | list) or not groups:
        raise ValueError("groups must be a non-empty sequence (one tuple of arrays per seed)")
    per_seed = [_samples(g, f"groups[{s}]") for s, g in enumerate(groups)]
    if len({len(g) for g in per_seed}) > 1:
        raise ValueError("groups must all hold the same number of arrays")
    _check_options(resamples, level)
    sizes = [len(g[0]) for g in per_seed]
    arrays = [np.concatenate(a) for a in zip(*per_seed, strict=True)]

    def weights(rng, m):
        c = _counts(rng, m, len(sizes))
        return np.concatenate([rng.multinomial(c[:, s] * n, np.full(n, 1 / n))
                               for s, n in enumerate(sizes)], axis=1)

    return _run(weights, statistic, arrays, sum(sizes), resamples, seed, level)


def _seed_counts(k, n, names=("successes", "episodes")) -> tuple[np.ndarray, np.ndarray]:
    k, n = np.asarray(k), np.asarray(n)
    if k.ndim != 1 or len(k) == 0 or k.shape != n.shape:
        raise ValueError(f"{names[0]} and {names[1]} must be non-empty 1-D arrays of one length, "
                         f"got shapes {k.shape}, {n.shape}")
    for a, b in zip(k.tolist(), n.tolist(), strict=True):
        _check_count(a, b, names)
    return k.astype(np.int64), n.astype(np.int64)


def _seed_rates(rng: np.random.Generator, m: int, *counts) -> list[np.ndarray]:
    """``(m,)`` resampled pooled rates of each ``(k, n)`` of per-seed counts, all on one draw
    of seeds (``hierarchical_rate``)."""
    c = _counts(rng, m, len(counts[0][0]))
    return [rng.binomial(c * n, k / n).sum(1) / (c * n).sum(1) for k, n in counts]


def hierarchical_rate(successes, episodes, resamples: int = 2000,
                      seed: int = 0) -> tuple[float, float, float]:
    """Pooled success rate over training seeds, ``sum_s k_s / sum_s n_s``, and its
    hierarchical bootstrap 95% interval from ``(S,)`` per-seed ``successes`` and ``episodes``.

    Seeds are drawn with replacement (seed ``s`` ``c_s`` times); a copy's episodes drawn
    with replacement make ``Binomial(n_s, k_s / n_s)`` successes, so a resample's rate is
    ``sum_s Binomial(c_s n_s, p_s) / sum_s c_s n_s``.
    """
    k, n = _seed_counts(successes, episodes)
    _check_options(resamples, 0.95)
    boot = _resample(lambda rng, m: _seed_rates(rng, m, (k, n))[0], resamples, seed)
    return float(k.sum() / n.sum()), *_percentiles(boot)


def hierarchical_rate_difference(k1, n1, k2, n2, resamples: int = 2000,
                                 seed: int = 0) -> tuple[float, float, float]:
    """``p1 - p2`` of two methods trained with the same seeds (pooled rates) and its
    hierarchical bootstrap 95% interval from per-seed counts.

    Each resample draws seed indices once for both methods (seed ``s`` of method 1 with
    seed ``s`` of method 2), then episodes within each method's copy
    (``Binomial(c_s n_is, p_is)``). Counts keep no episode pairing, so the within-seed draws
    are independent (conservative when the episode seeds are shared; with per-episode arrays
    use ``hierarchical_bootstrap``). ``k_i, n_i``: ``(S,)`` successes and episodes per seed
    of method ``i``, seeds in the same order.
    """
    k1, n1 = _seed_counts(k1, n1, ("k1", "n1"))
    k2, n2 = _seed_counts(k2, n2, ("k2", "n2"))
    if len(k1) != len(k2):
        raise ValueError(f"k1 and k2 must have one entry per seed, got {len(k1)} and {len(k2)}")
    _check_options(resamples, 0.95)
    boot = _resample(lambda rng, m: np.subtract(*_seed_rates(rng, m, (k1, n1), (k2, n2))),
                     resamples, seed)
    return float(k1.sum() / n1.sum() - k2.sum() / n2.sum()), *_percentiles(boot)


def seed_rate_difference(a: dict, b: dict, resamples: int = 2000,
                         seed: int = 0) -> tuple[float, float, float]:
    """``p_a - p_b`` of two settings evaluated per training seed, and its 95% interval.

    Over the seeds both have: one seed, Newcombe's interval (``newcombe``); several, the
    hierarchical bootstrap (``hierarchical_rate_difference``). Without a common seed the
    counts are pooled and Newcombe's interval is used. ``a``, ``b``: ``{training seed:
    (successes, episodes)}`` of the two settings.
    """
    if not a or not b:
        raise ValueError("a and b must each hold at least one seed's (successes, episodes)")
    common = sorted(set(a) & set(b))
    if len(common) < 2:
        keep = common or None
        (ka, na), (kb, nb) = (np.sum([c for s, c in x.items() if keep is None or s in keep],
                                     axis=0, dtype=np.int64).tolist() for x in (a, b))
        return newcombe(ka, na, kb, nb)
    (ka, na), (kb, nb) = (np.array([x[s] for s in common], dtype=np.int64).T for x in (a, b))
    return hierarchical_rate_difference(ka, na, kb, nb, resamples, seed)


def hierarchical_mean(means, ses, resamples: int = 2000, seed: int = 0,
                      z: float = 1.96) -> tuple[float, float, float]:
    """Mean over training seeds of per-seed estimates ``m_s`` (each with standard error
    ``se_s``) and its 95% interval.

    One seed: the normal interval ``m +- z se``. Several: a hierarchical bootstrap that
    draws seeds with replacement and, within each drawn copy, ``m_s + se_s N(0, 1)`` (the
    seed's own sampling error, a parametric inner level); the percentile interval of the
    resampled means. ``means`` and ``ses`` are ``(S,)``; ``ses >= 0``.
    """
    m, se = _array(means, "means"), _array(ses, "ses")
    if m.shape != se.shape or m.ndim != 1:
        raise ValueError(f"means and ses must be 1-D of one length, got {m.shape}, {se.shape}")
    if (se < 0).any():
        raise ValueError("ses must be >= 0")
    _check_options(resamples, 0.95)
    if len(m) == 1:
        return float(m[0]), float(m[0] - z * se[0]), float(m[0] + z * se[0])
    rng, s = np.random.default_rng(seed), len(m)
    idx = rng.integers(0, s, (resamples, s))
    boot = (m[idx] + se[idx] * rng.standard_normal((resamples, s))).mean(1)
    return float(m.mean()), *_percentiles(boot)


def seed_t_interval(diffs, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of ``(S,)`` per-seed values (``S >= 2``, e.g. per-seed differences of success
    rates) and its Student-t interval, ``mean +- t_{S-1, (1 + level) / 2} sd / sqrt(S)``
    (``sd`` with ``S - 1`` degrees of freedom)."""
    d = _array(diffs, "diffs")
    if d.ndim != 1 or len(d) < 2:
        raise ValueError(f"diffs must be 1-D with at least 2 seeds, got shape {d.shape}")
    _check_options(2, level)
    half = (_scipy_stats.t.ppf((1 + level) / 2, len(d) - 1) * d.std(ddof=1)
            / math.sqrt(len(d)))
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


def seed_level_difference(k1, n1, k2, n2, resamples: int = 2000,
                          seed: int = 0) -> dict[str, float]:
    """``p1 - p2`` of two methods trained with the same ``S >= 2`` seeds, with both 95%
    intervals and the rule's: ``{"estimate", "t_low", "t_high", "boot_low", "boot_high",
    "low", "high"}``. ``t_*``: ``seed_t_interval`` of the per-seed differences
    ``k1_s / n1_s - k2_s / n2_s``; ``boot_*``: ``hierarchical_rate_difference``; ``low, high``:
    their union (the wider of the two on each side). ``estimate`` is the pooled difference
    (the mean of the per-seed ones when every seed has the same episodes)."""
    k1, n1 = _seed_counts(k1, n1, ("k1", "n1"))
    k2, n2 = _seed_counts(k2, n2, ("k2", "n2"))
    if len(k1) != len(k2) or len(k1) < 2:
        raise ValueError(f"k1 and k2 must have one entry per seed, at least 2, got {len(k1)} "
                         f"and {len(k2)}")
    est, b_lo, b_hi = hierarchical_rate_difference(k1, n1, k2, n2, resamples, seed)
    _, t_lo, t_hi = seed_t_interval(k1 / n1 - k2 / n2)
    return {"estimate": est, "t_low": t_lo, "t_high": t_hi, "boot_low": b_lo,
            "boot_high": b_hi, "low": min(t_lo, b_lo), "high": max(t_hi, b_hi)}
