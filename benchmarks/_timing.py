"""Interleaved timing shared by the benchmarks.

On a shared CPU absolute times drift with the other jobs' load, so every benchmark times its
variants side by side: each repetition runs every variant once (in a rotated order, so no
variant always runs first or after the same neighbour), and the report compares variants
through per-repetition ratios (each against the reference timed in the same repetition).
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable
from pathlib import Path

from paper_repro.core import provenance
from paper_repro.runs import bench


def interleave(variants: dict[str, Callable[[], object]], reps: int,
               warmup: int = 2) -> dict[str, list[float]]:
    """``paper_repro.runs.bench.interleaved`` (each variant ``warmup`` times, then ``reps``
    rounds of all variants in a rotated order) keyed by name. Returns ``{name: [seconds per
    repetition]}`` (index ``i`` = repetition ``i``)."""
    ms = bench.interleaved(list(variants.values()), reps, warmup)
    return {name: (ms[:, j] / 1e3).tolist() for j, name in enumerate(variants)}


def quantile(xs: list[float], q: float) -> float:
    """Linear-interpolation quantile, ``q`` in [0, 1]."""
    xs = sorted(xs)
    pos = q * (len(xs) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def summarize(times: dict[str, list[float]], reference: str) -> dict[str, dict]:
    """Per variant: median and p95 in ms, and ``ratio`` = median over repetitions of
    ``time / time(reference)`` in the same repetition (with its p5-p95 spread)."""
    ref = times[reference]
    out = {}
    for name, ts in times.items():
        ratios = [a / b for a, b in zip(ts, ref, strict=True)]
        out[name] = {"median_ms": 1e3 * statistics.median(ts), "p95_ms": 1e3 * quantile(ts, 0.95),
                     f"ratio_to_{reference}": statistics.median(ratios),
                     "ratio_p5": quantile(ratios, 0.05), "ratio_p95": quantile(ratios, 0.95)}
    return out


def print_table(title: str, summary: dict[str, dict], reference: str) -> None:
    print(f"\n{title}")
    print(f"  {'variant':<34} {'median ms':>10} {'p95 ms':>10} {'x ' + reference:>14} "
          f"{'(p5 - p95)':>15}")
    for name, s in summary.items():
        r = s[f"ratio_to_{reference}"]
        print(f"  {name:<34} {s['median_ms']:>10.2f} {s['p95_ms']:>10.2f} {r:>14.3f} "
              f"  ({s['ratio_p5']:.3f} - {s['ratio_p95']:.3f})")


def write_json(path: str | None, results: dict, **extra) -> None:
    """Write ``results`` with provenance (git sha, CPU, threads, date) to ``path``."""
    if path:
        Path(path).write_text(json.dumps({"provenance": provenance.collect(**extra),
                                          "results": results}, indent=2) + "\n")
