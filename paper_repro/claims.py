"""The claims table: each claim of the paper, its value there, ours with a 95% interval, and a
verdict that follows from the interval by a rule written next to it.

    paper-repro claims            # results/claims.csv and results/claims.md
    paper-repro claims --readme   # also rewrite the README's claims block

It reads only the committed result tables under ``results/`` (the notebooks write them), so
it runs on a fresh clone. A claim whose evidence was not produced gets the verdict
``inconclusive`` with ``ours = "not run"`` and the missing table named.

Verdicts: ``reproduced``, ``not reproduced``, ``inconclusive``. Intervals:

- a success rate: Wilson 95% (``evaluate.wilson_interval``);
- a difference of two success rates (different policies, the same episode seeds):
  Newcombe's hybrid score interval, ``d - sqrt((p1 - l1)^2 + (u2 - p2)^2)`` to
  ``d + sqrt((u1 - p1)^2 + (p2 - l2)^2)`` with ``(l, u)`` each rate's Wilson interval;
- a ratio of validation losses: the paired bootstrap over held-out windows (notebook 02);
- the alpha optimum: the alphas whose paired validation-loss difference to the best alpha is
  not significant (``minus_best - 1.96 se <= 0``, notebook 03);
- success comparisons where both rates are under 5% are ``inconclusive`` whatever the
  interval (a task neither method solves says nothing about the claim);
- a latency ratio: the paired bootstrap over the benchmark's interleaved repeats (notebook 06);
- the toy's errors: point estimates (the table records no interval), said so in the row.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from paper_repro import provenance
from paper_repro.evaluate import wilson_interval
from paper_repro.viz import plots

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
COLUMNS = ("claim", "setting", "paper", "ours", "ci_low", "ci_high", "verdict", "rule",
           "evidence")
FLOOR = 0.05  # success rates all under this: inconclusive (the task is unsolved)
FLOOR_RULE = "; inconclusive whenever both rates are under 5% (the task is unsolved)"
README_BEGIN, README_END = "<!-- claims:begin -->", "<!-- claims:end -->"


def newcombe(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """``p1 - p2`` and its Newcombe (hybrid Wilson score) 95% interval."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1)
    l2, u2 = wilson_interval(k2, n2)
    d = p1 - p2
    return d, d - math.hypot(p1 - l1, u2 - p2), d + math.hypot(u1 - p1, p2 - l2)


def _verdict(reproduced: bool, refuted: bool, rates=()) -> str:
    """The verdict; ``inconclusive`` whatever the interval when every ``(k, n)`` of ``rates``
    is under ``FLOOR`` (a task neither method solves says nothing about the claim)."""
    if rates and all(k / n < FLOOR for k, n in rates):
        return INCONCLUSIVE
    return REPRODUCED if reproduced else NOT_REPRODUCED if refuted else INCONCLUSIVE


def _row(claim, setting, paper, ours, low, high, verdict, rule, evidence) -> dict:
    return dict(zip(COLUMNS, (claim, setting, paper, ours, low, high, verdict, rule, evidence),
                    strict=True))


def _missing(claim: str, paper: str, rule: str, table: str, setting: str = "-") -> dict:
    return _row(claim, setting, paper, "not run", None, None, INCONCLUSIVE, rule,
                f"results/{table}.csv missing")


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _rates(success: pd.DataFrame, **where) -> tuple[int, int] | None:
    """Pooled ``(successes, episodes)`` over seeds of the rows matching ``where``."""
    sel = success
    for k, v in where.items():
        sel = sel[sel[k] == v]
    return (int(sel["successes"].sum()), int(sel["episodes"].sum())) if len(sel) else None


# --------------------------------------------------------------------------- the claims


def speedup(tables: dict) -> list[dict]:
    claim, paper = "8x faster inference than DDIM-16 (152 -> 19 ms per chunk)", "8.0x"
    rule = ("p50 ratio at batch 1 on this CPU with its paired bootstrap 95% interval: "
            "reproduced if low >= 6.4x (80% of the claimed factor), not reproduced if high < "
            "6.4x, inconclusive otherwise (a point estimate where no interval was recorded)")
    lat = tables.get("latency_summary")
    if lat is None:
        return [_missing(claim, paper, rule, "latency_summary")]
    rows = []
    for r in lat[~lat["backbone"].str.startswith("paper")].itertuples():
        ratio = r.ratio_ddim16_over_hybridflow
        low, high = getattr(r, "ratio_low", ratio), getattr(r, "ratio_high", ratio)
        rows.append(_row(claim, f"{r.obs}, {r.backbone} ({r.ddim16_p50_ms:.1f} -> "
                         f"{r.hybridflow_p50_ms:.1f} ms)", paper, f"{ratio:.2f}x",
                         None if low == high else low, None if low == high else high,
                         _verdict(low >= 0.8 * 8, high < 0.8 * 8), rule,
                         "results/latency_summary.csv (notebook 06)"))
    return rows


def matches_16_step(tables: dict) -> list[dict]:
    claim, paper = "HybridFlow (2 NFE) matches or beats 16-step baselines", ">= baseline"
    rule = ("Newcombe 95% interval of HybridFlow minus baseline: reproduced if its low end "
            ">= -10 pts (non-inferior by a 10-point margin), not reproduced if its high end "
            "< 0, inconclusive otherwise" + FLOOR_RULE)
    s = tables.get("success_vs_steps")
    if s is None:
        return [_missing(claim, paper, rule, "success_vs_steps")]
    rows = []
    for task in s["task"].unique():
        hyb = _rates(s, task=task, sampler="hybridflow", alpha=0.15, refine="reflow")
        for sampler, label in (("ddim", "Diffusion Policy DDIM"), ("euler", "ReFlow Euler"),
                               ("shortcut", "ShortCut")):
            base = _rates(s, task=task, sampler=sampler, steps=16)
            if hyb is None or base is None:
                continue
            d, lo, hi = newcombe(*hyb, *base)
            verdict = _verdict(lo >= -0.10, hi < 0, (hyb, base))
            rows.append(_row(claim, f"{task}: vs {label}-16 ({_pct(hyb[0] / hyb[1])} vs "
                             f"{_pct(base[0] / base[1])}, n={hyb[1]})", paper,
                             f"{100 * d:+.0f} pts", lo, hi, verdict, rule,
                             "results/success_vs_steps.csv (notebook 04)"))
    return rows


def _gain_rows(claim, paper, rule, verdict_of, pairs, evidence) -> list[dict]:
    """Rows of HybridFlow-minus-DP differences; ``verdict_of(lo, hi)`` gives ``(reproduced,
    refuted)``."""
    rows = []
    for setting, hyb, dp in pairs:
        d, lo, hi = newcombe(*hyb, *dp)
        rows.append(_row(claim, f"{setting} ({_pct(hyb[0] / hyb[1])} vs "
                         f"{_pct(dp[0] / dp[1])}, n={hyb[1]})", paper, f"{100 * d:+.0f} pts",
                         lo, hi, _verdict(*verdict_of(lo, hi), (hyb, dp)), rule, evidence))
    return rows


def gain_over_dp(tables: dict) -> list[dict]:
    claim, paper = "success +15-25 pts over Diffusion Policy (DDIM-16)", "+15 to +25 pts"
    rule = ("Newcombe 95% interval of HybridFlow minus DP: reproduced if low > 0 and high >= "
            "+15 pts, not reproduced if high < +15 pts, inconclusive otherwise" + FLOOR_RULE)

    def verdict(lo, hi):
        return lo > 0 and hi >= 0.15, hi < 0.15

    rows, pairs = [], []
    t1 = tables.get("table1_success_rates")
    if t1 is None:
        rows.append(_missing(claim, paper, rule, "table1_success_rates",
                             "real-robot stand-ins"))
    else:
        for cond in ("in_distribution", "fabric_fold"):
            d = t1[t1["condition"] == cond]
            d = d[d["episodes"] == d["episodes"].max()]
            hyb, dp = (_rates(d, method=m) for m in ("HybridFlow", "Diffusion Policy"))
            pairs.append((f"{cond} (stand-in)", hyb, dp))
    s = tables.get("success_vs_steps")
    if s is not None:
        for task in s["task"].unique():
            hyb = _rates(s, task=task, sampler="hybridflow", alpha=0.15, refine="reflow")
            dp = _rates(s, task=task, sampler="ddim", steps=16)
            if hyb and dp:
                pairs.append((task, hyb, dp))
    return rows + _gain_rows(claim, paper, rule, verdict, pairs,
                             "results/table1_success_rates.csv, results/success_vs_steps.csv")


def ood_gain(tables: dict) -> list[dict]:
    claim, paper = "out-of-distribution gain (unseen pink object)", "70% vs 45% (+25 pts)"
    rule = ("Newcombe 95% interval of HybridFlow minus DP on pink: reproduced if low > 0, "
            "not reproduced if high <= 0, inconclusive otherwise" + FLOOR_RULE)
    t1 = tables.get("table1_success_rates")
    if t1 is None:
        return [_missing(claim, paper, rule, "table1_success_rates")]
    d = t1[t1["condition"] == "ood_pink"]
    d = d[d["episodes"] == d["episodes"].max()]
    hyb, dp = (_rates(d, method=m) for m in ("HybridFlow", "Diffusion Policy"))
    return _gain_rows(claim, paper, rule, lambda lo, hi: (lo > 0, hi <= 0),
                      [("pick_place_color, pink", hyb, dp)], "results/table1_success_rates.csv")


def alpha_optimum(tables: dict) -> list[dict]:
    claim, paper = "ReNoise ratio optimum alpha in [0.15, 0.20]", "[0.15, 0.20]"
    rule = ("interval = the alphas not significantly worse than the best (paired validation "
            "loss, or Newcombe for success): reproduced if the best alpha is in [0.15, 0.20], "
            "not reproduced if no alpha of [0.15, 0.20] is in the interval, else inconclusive")

    def verdict(best, plausible):
        if 0.15 <= best <= 0.20:
            return REPRODUCED
        return INCONCLUSIVE if any(0.15 <= a <= 0.20 for a in plausible) else NOT_REPRODUCED

    rows = []
    val = tables.get("alpha_ablation_val")
    if val is None:
        rows.append(_missing(claim, paper, rule, "alpha_ablation_val"))
    else:
        for task, d in val[val["refine"] == "reflow"].groupby("task", sort=False):
            d = d.groupby("alpha")[["val_loss", "minus_best", "minus_best_se"]].mean()
            best = float(d["val_loss"].idxmin())
            plausible = d.index[d["minus_best"] - 1.96 * d["minus_best_se"] <= 0].tolist()
            rows.append(_row(claim, f"{task}: validation loss", paper, f"alpha = {best:g}",
                             min(plausible), max(plausible), verdict(best, plausible), rule,
                             "results/alpha_ablation_val.csv (notebook 03)"))
    succ = tables.get("alpha_ablation_success")
    if succ is not None:
        hyb = succ[(succ["sampler"] == "hybridflow") & (succ["refine"] == "reflow")]
        for task, d in hyb.groupby("task", sort=False):
            rates = {a: _rates(d, alpha=a) for a in sorted(d["alpha"].unique())}
            best = max(rates, key=lambda a: rates[a][0] / rates[a][1])
            plausible = [a for a, r in rates.items() if newcombe(*r, *rates[best])[2] >= 0]
            rows.append(_row(claim, f"{task}: success ({_pct(rates[best][0] / rates[best][1])}"
                             " at best)", paper, f"alpha = {best:g}", min(plausible),
                             max(plausible), verdict(best, plausible), rule,
                             "results/alpha_ablation_success.csv (notebook 03)"))
    return rows


def meanflow_plateau(tables: dict) -> list[dict]:
    claim = "MeanFlow 1-step validation loss plateaus ~10x above DP/ReFlow (~1e-3 vs ~1e-4)"
    paper = "~10x"
    rule = ("paired bootstrap 95% interval of MeanFlow-1 / min(DP DDIM-16, ReFlow Euler-16) "
            "final validation loss: reproduced if low >= 3, not reproduced if high < 3, "
            "inconclusive otherwise")
    v = tables.get("validation_loss_claims")
    if v is None or "plateau_ratio_low" not in v:
        return [_missing(claim, paper, rule, "validation_loss_claims")]
    return [_row(claim, f"{r.task} ({r.meanflow_1:.1e} vs {r.plateau_reference:.1e})", paper,
                 f"{r.plateau_ratio:.2f}x", r.plateau_ratio_low, r.plateau_ratio_high,
                 _verdict(r.plateau_ratio_low >= 3, r.plateau_ratio_high < 3), rule,
                 "results/validation_loss_claims.csv (notebook 02)") for r in v.itertuples()]


def multistep_meanflow(tables: dict) -> list[dict]:
    claim, paper = "multi-step MeanFlow does not improve on 1 step", "no significant gain"
    rule_loss = ("paired bootstrap 95% interval of val loss K steps / 1 step: reproduced if "
                 "low >= 0.9 (any gain < 10%), not reproduced if high < 0.9, else inconclusive")
    rule_succ = ("Newcombe 95% interval of success K steps minus 1 step: reproduced if high < "
                 "+10 pts, not reproduced if low > 0, inconclusive otherwise" + FLOOR_RULE)
    rule_toy = ("point estimate (2,000 samples, no interval recorded): reproduced if the "
                "K-step error is >= 0.9x the 1-step error, otherwise not reproduced")
    rows = []
    v = tables.get("validation_loss_claims")
    if v is None or "meanflow_2_over_1_low" not in v:
        rows.append(_missing(claim, paper, rule_loss, "validation_loss_claims"))
    else:
        for r in v.itertuples():
            for k in (2, 4):
                ratio, lo, hi = (getattr(r, f"meanflow_{k}_over_1{s}") for s in
                                 ("", "_low", "_high"))
                rows.append(_row(claim, f"{r.task}: validation loss, {k} steps", paper,
                                 f"{ratio:.2f}x", lo, hi, _verdict(lo >= 0.9, hi < 0.9),
                                 rule_loss,
                                 "results/validation_loss_claims.csv (notebook 02)"))
    s = tables.get("success_vs_steps")
    if s is not None:
        for task in s["task"].unique():
            one = _rates(s, task=task, sampler="meanflow", steps=1)
            for k in (2, 4):
                many = _rates(s, task=task, sampler="meanflow", steps=k)
                if one is None or many is None:
                    continue
                d, lo, hi = newcombe(*many, *one)
                rows.append(_row(claim, f"{task}: success, {k} steps ({_pct(many[0] / many[1])}"
                                 f" vs {_pct(one[0] / one[1])})", paper, f"{100 * d:+.0f} pts",
                                 lo, hi, _verdict(hi < 0.10, lo > 0, (many, one)), rule_succ,
                                 "results/success_vs_steps.csv (notebook 04)"))
    toy = tables.get("toy_refine_erratum")
    if toy is not None:
        err = toy[toy["network"] == "trained"].set_index("sampler")["err"]
        for k in (2, 4):
            ratio = err[f"meanflow K={k}"] / err["meanflow K=1"]
            rows.append(_row(claim, f"toy mixture (trained): error to the exact map, {k} steps",
                             paper, f"{ratio:.2f}x", None, None,
                             _verdict(ratio >= 0.9, ratio < 0.9), rule_toy,
                             "results/toy_refine_erratum.csv (notebook 01)"))
    return rows


def erratum(tables: dict) -> list[dict]:
    claim = "Local Refine erratum: printed x = z_a - u(z_a, a, a) is worse than z_a - a u"
    paper = "(DESIGN.md erratum)"
    rule_toy = ("point estimate (2,000 samples): reproduced if the printed error is > 1.1x "
                "the correct one, not reproduced if < 0.9x, inconclusive otherwise")
    rule_succ = ("Newcombe 95% interval of success printed minus correct (alpha 0.15): "
                 "reproduced if high < 0, not reproduced if low > 0, inconclusive otherwise"
                 + FLOOR_RULE)
    rule_val = ("validation loss printed / correct at alpha 0.15 (interval from each loss's "
                "standard error, delta method): reproduced if low > 1, not reproduced if "
                "high < 1, inconclusive otherwise")
    rows = []
    toy = tables.get("toy_refine_erratum")
    if toy is None:
        rows.append(_missing(claim, paper, rule_toy, "toy_refine_erratum"))
    else:
        for net, d in toy.groupby("network", sort=False):
            err = d.set_index("sampler")["err"]
            ratio = err["hybridflow refine=printed"] / err["hybridflow refine=reflow"]
            rows.append(_row(claim, f"toy mixture ({net}): error to the exact map", paper,
                             f"{ratio:.1f}x", None, None, _verdict(ratio > 1.1, ratio < 0.9),
                             rule_toy,
                             "results/toy_refine_erratum.csv (notebook 01)"))
    val = tables.get("alpha_ablation_val")
    if val is not None and "val_loss_se" in val:
        at = val[(val["alpha"] - 0.15).abs() < 1e-9].groupby(["task", "refine"])[
            ["val_loss", "val_loss_se"]].mean()
        for task in at.index.get_level_values("task").unique():
            p, c = at.loc[(task, "printed")], at.loc[(task, "reflow")]
            ratio = p["val_loss"] / c["val_loss"]
            rel = math.hypot(p["val_loss_se"] / p["val_loss"], c["val_loss_se"] / c["val_loss"])
            lo, hi = ratio * math.exp(-1.96 * rel), ratio * math.exp(1.96 * rel)
            rows.append(_row(claim, f"{task}: validation loss at alpha 0.15", paper,
                             f"{ratio:.2f}x", lo, hi, _verdict(lo > 1, hi < 1), rule_val,
                             "results/alpha_ablation_val.csv (notebook 03)"))
    succ = tables.get("alpha_ablation_success")
    if succ is not None:
        for task, d in succ[succ["sampler"] == "hybridflow"].groupby("task", sort=False):
            d = d[(d["alpha"] - 0.15).abs() < 1e-9]
            printed, correct = _rates(d, refine="printed"), _rates(d, refine="reflow")
            if printed is None or correct is None:
                continue
            diff, lo, hi = newcombe(*printed, *correct)
            rows.append(_row(claim, f"{task}: success ({_pct(printed[0] / printed[1])} vs "
                             f"{_pct(correct[0] / correct[1])})", paper, f"{100 * diff:+.0f} pts",
                             lo, hi, _verdict(hi < 0, lo > 0, (printed, correct)), rule_succ,
                             "results/alpha_ablation_success.csv (notebook 03)"))
    return rows


CLAIMS: tuple[Callable[[dict], list[dict]], ...] = (
    speedup, matches_16_step, gain_over_dp, ood_gain, alpha_optimum, meanflow_plateau,
    multistep_meanflow, erratum)
TABLES = ("latency_summary", "success_vs_steps", "table1_success_rates", "alpha_ablation_val",
          "alpha_ablation_success", "validation_loss_claims", "toy_refine_erratum")


def load_tables(results: Path) -> dict[str, pd.DataFrame]:
    """The result tables the claims read (those present)."""
    return {name: pd.read_csv(results / f"{name}.csv") for name in TABLES
            if (results / f"{name}.csv").is_file()}


def build(results: Path | None = None) -> pd.DataFrame:
    """The claims table from the tables under ``results`` (default ``<out_root>/results``)."""
    tables = load_tables(Path(results or plots.out_root() / "results"))
    return pd.DataFrame([r for claim in CLAIMS for r in claim(tables)], columns=COLUMNS)


def markdown(table: pd.DataFrame) -> str:
    """The table as Markdown (interval in brackets; rules listed once per claim below)."""
    def interval(r):
        if pd.isna(r.ci_low):
            return "-" if r.ours == "not run" else "point estimate"
        pts = r.ours.endswith("pts")
        return (f"[{100 * r.ci_low:+.0f}, {100 * r.ci_high:+.0f}]" if pts
                else f"[{r.ci_low:.3g}, {r.ci_high:.3g}]")

    lines = ["| claim | setting | paper | ours | 95% interval | verdict |",
             "|---|---|---|---|---|---|"]
    last = None
    for r in table.itertuples():
        lines.append(f"| {r.claim if r.claim != last else ''} | {r.setting} | {r.paper} | "
                     f"{r.ours} | {interval(r)} | **{r.verdict}** |")
        last = r.claim
    rules = dict.fromkeys(f"- *{r.claim}*: {r.rule}" for r in table.itertuples())
    return "\n".join(lines) + "\n\nVerdict rules:\n\n" + "\n".join(rules) + "\n"


def update_readme(text: str, table_md: str) -> str:
    """``text`` with the block between the claims markers replaced by ``table_md``."""
    if README_BEGIN not in text or README_END not in text:
        raise ValueError(f"README lacks the markers {README_BEGIN} ... {README_END}")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    return f"{head}{README_BEGIN}\n{table_md}{README_END}{tail}"


def write(readme: Path | None = None) -> pd.DataFrame:
    """Write ``results/claims.csv`` (with provenance) and ``results/claims.md``; with
    ``readme``, rewrite its claims block too. Returns the table."""
    table = build()
    meta = provenance.collect()
    plots.save_table(table, "claims", meta)
    md = markdown(table)
    stamp = f"\nMade by `paper-repro claims` at {meta['git_sha'][:10]} on {meta['date_utc']}.\n"
    (plots.out_root() / "results" / "claims.md").write_text("# Claims\n\n" + md + stamp)
    if readme is not None:
        readme.write_text(update_readme(readme.read_text(), md))
    return table


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``paper-repro claims``."""
    p = subparsers.add_parser("claims", help="build the claims table from results/",
                              description=__doc__.splitlines()[0])
    p.add_argument("--readme", nargs="?", const="README.md", default=None, metavar="PATH",
                   help="also rewrite the claims block of this README (default README.md)")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    """Run ``paper-repro claims``."""
    table = write(Path(args.readme) if args.readme else None)
    print(table.groupby("verdict").size().to_string())
    return 0


if __name__ == "__main__":
    from paper_repro import cli

    sys.exit(cli.main(["claims", *sys.argv[1:]]))
