"""The claims table: each verdict rule on synthetic result tables built to land on each of its
outcomes (reproduced, not reproduced, inconclusive; exceeded where the rule has it), the
overlap of two conditions, the gates (failed baseline, calibration), seeds and provenance."""

import json

import pandas as pd
import pytest

from paper_repro.core import config, stats
from paper_repro.experiments import claims, evidence, profiles, report

R, NR, INC, EXC = claims.REPRODUCED, claims.NOT_REPRODUCED, claims.INCONCLUSIVE, claims.EXCEEDED


def _success(task, rows, seed=0, **extra):
    return pd.DataFrame([dict(task=task, objective=o, sampler=s, steps=k, alpha=0.15,
                              refine="reflow", seed=seed, successes=n_ok, episodes=n) | extra
                         for o, s, k, n_ok, n in rows])


def _hyb_vs_dp(task, hyb, dp, n=100, seed=0, **extra):
    return _success(task, [("meanflow", "hybridflow", 2, hyb, n), ("ddpm", "ddim", 16, dp, n)],
                    seed, **extra)


def _tables(tmp_path, **tables):
    for name, df in tables.items():
        df.to_csv(tmp_path / f"{name}.csv", index=False)
    return evidence.load_tables(tmp_path)


def _calibration(*rows):
    return pd.DataFrame([dict(task=t, knobs=json.dumps(k), successes=60, episodes=100,
                              in_range=ok, date_utc=f"2026-01-0{i + 1}T00:00:00Z")
                         for i, (t, k, ok) in enumerate(rows)])


def _verdicts(rows):
    return {r["setting"].split(" (")[0]: r["verdict"] for r in rows if r["ours"] != "not run"}


def test_decide_resolves_overlapping_conditions_to_inconclusive():
    assert claims._decide(True, False) == R and claims._decide(False, True) == NR
    assert claims._decide(False, False, True) == EXC
    assert claims._decide(True, True) == INC and claims._decide(False, True, True) == INC
    assert claims._decide(False, False) == INC


@pytest.mark.parametrize("d, lo, hi, verdict", [
    (0.20, 0.12, 0.28, R), (0.11, 0.04, 0.19, INC), (0.05, -0.03, 0.13, NR),
    (0.40, 0.30, 0.50, EXC), (0.20, -0.02, 0.40, INC), (0.30, 0.20, 0.40, INC)])
def test_gain_rule_is_two_sided(d, lo, hi, verdict):
    assert claims._decide(*claims._gain(d, lo, hi)) == verdict


def test_gain_over_dp_on_tables(tmp_path):
    s = pd.concat([_hyb_vs_dp("a", 150, 100, n=250),    # +20 [+12, +28]
                   _hyb_vs_dp("b", 12, 1),               # +11 [+4, +19], DP at 1%
                   _hyb_vs_dp("c", 225, 200, n=500),     # +5 [-1, +11]
                   _hyb_vs_dp("lift", 90, 50)])          # +40 [+28, +50], calibrated
    rows = claims.gain_over_dp(_tables(tmp_path, success_vs_steps=s, calibration=_calibration(
        ("lift", {}, True))))
    assert _verdicts(rows) == {"a": R, "b": INC, "c": NR, "lift": EXC}
    note = {r["setting"].split(" (")[0]: r["note"] for r in rows}
    assert "Diffusion Policy at 1% (< 5%)" in note["b"] and note["lift"] == ""


@pytest.mark.parametrize("calibration, reason", [
    (None, "calibration.csv missing"), (_calibration(("can", {}, True)), "no calibration row"),
    (_calibration(("lift", {}, True), ("lift", {}, False)), "failed calibration"),
    (_calibration(("lift", {"x": 1}, True)), "no calibration row at knobs")])
def test_an_uncalibrated_task_is_inconclusive_with_the_reason(tmp_path, calibration, reason):
    tables = {"success_vs_steps": _hyb_vs_dp("lift", 90, 50, knobs="{}")}
    if calibration is not None:
        tables["calibration"] = calibration
    (row,) = (r for r in claims.gain_over_dp(_tables(tmp_path, **tables)) if r["ours"] != "not run")
    assert row["verdict"] == INC and reason in row["note"]


def test_a_calibration_speaks_only_for_its_training_budget(tmp_path):
    cal = _calibration(("lift", {}, True)).assign(train_steps=10000)
    runs = pd.DataFrame([dict(task="lift", objective=o, seed=0, steps=5000)
                         for o in ("meanflow", "ddpm")])
    tables = dict(success_vs_steps=_hyb_vs_dp("lift", 90, 50, knobs="{}"), calibration=cal)
    (row,) = (r for r in claims.gain_over_dp(_tables(tmp_path, **tables, train_runs=runs))
              if r["ours"] != "not run")
    assert row["verdict"] == INC and "training budget (5000 steps)" in row["note"]
    (row,) = (r for r in claims.gain_over_dp(_tables(
        tmp_path, **tables, train_runs=runs.assign(steps=10000))) if r["ours"] != "not run")
    assert row["verdict"] == EXC
    # and for its batch size, where both tables record it
    for cal_batch, run_batch, note in ((256, 64, "training budget (10000 steps of batch 64)"),
                                       (64, 64, ""), (None, 64, "")):
        c = cal if cal_batch is None else cal.assign(batch_size=cal_batch)
        (row,) = (r for r in claims.gain_over_dp(_tables(
            tmp_path, **tables | {"calibration": c},
            train_runs=runs.assign(steps=10000, batch_size=run_batch)))
            if r["ours"] != "not run")
        assert (note in row["note"]) if note else row["verdict"] == EXC, cal_batch
    # runs that do not record their batch were trained at their profile's
    full = profiles.PROFILES["full"]
    batch = config.override(config.TRAIN[full.train_preset], full.train_overrides).batch_size
    for cal_batch, verdict in ((batch, EXC), (batch // 4, INC)):
        (row,) = (r for r in claims.gain_over_dp(_tables(
            tmp_path, calibration=cal.assign(batch_size=cal_batch),
            success_vs_steps=_hyb_vs_dp("lift", 90, 50, knobs="{}", profile="full"),
            train_runs=runs.assign(steps=10000))) if r["ours"] != "not run")
        assert row["verdict"] == verdict, cal_batch


def test_a_calibration_of_another_design_does_not_speak_for_the_profiles(tmp_path):
    """An attempt with a design override (feature_shift=1) at the same knobs and budget is not
    a calibration of the profile's design (none), even when it is the newest row."""
    full = profiles.PROFILES["full"]
    own = json.dumps(list(full.train_overrides_of("lift")))
    other = json.dumps([*full.train_overrides_of("lift"), "feature_shift=1"])
    # the same config by another list: a field set and set back, a budget moved twice
    same = json.dumps([*full.train_overrides_of("lift"), "feature_shift=2", "feature_shift=0",
                       "train_steps=10", "train_steps=10000"])
    cal = _calibration(("lift", {}, True), ("lift", {}, False))
    tables = dict(success_vs_steps=_hyb_vs_dp("lift", 90, 50, knobs="{}", profile="full"))
    for overrides, verdict, note in (((own, other), EXC, ""), ((same, other), EXC, ""),
                                     ((other, own), INC, "failed calibration"),
                                     ((other, other), INC, "no calibration row")):
        c = cal.assign(train_overrides=list(overrides))
        (row,) = (r for r in claims.gain_over_dp(_tables(tmp_path, **tables, calibration=c))
                  if r["ours"] != "not run")
        assert row["verdict"] == verdict and note in row["note"], overrides


def test_a_calibrated_column_of_the_rows_is_used(tmp_path):
    s = pd.concat([_hyb_vs_dp("lift", 90, 50, calibrated=True),
                   _hyb_vs_dp("can", 90, 50, calibrated=False)])
    assert _verdicts(claims.gain_over_dp(_tables(tmp_path, success_vs_steps=s))) == {
        "lift": EXC, "can": INC}


def test_sim_tasks_are_the_profiles():
    try:
        from paper_repro.experiments import profiles
    except ImportError:  # before the profiles moved out of repro
        from paper_repro.experiments import repro as profiles
    assert evidence.SIM_TASKS == profiles.SIM_TASKS
    assert evidence.REAL_TASKS == profiles.REAL_TASKS
    assert set(evidence.TABLE1_TASK.values()) == set(profiles.REAL_TASKS)


def test_matches_16_step_outcomes_and_overlap(tmp_path):
    n = 400
    s = pd.concat([
        # a: HybridFlow equal to every baseline (non-inferior); b: far below DDIM
        _success("a", [("meanflow", "hybridflow", 2, 300, n), ("ddpm", "ddim", 16, 300, n),
                       ("flow_matching", "euler", 16, 300, n),
                       ("shortcut", "shortcut", 16, 300, n)]),
        _hyb_vs_dp("b", 100, 300, n=n),
        # c: neither solves the task: nothing to conclude, however tight the interval
        _hyb_vs_dp("c", 0, 1, n=n),
        # d: 190/200 vs 200/200 is within the margin and significantly worse at once
        _hyb_vs_dp("d", 190, 200, n=200),
        # e: the baseline failed (0%): HybridFlow's 40% says nothing
        _hyb_vs_dp("e", 40, 0)])
    v = _verdicts(claims.matches_16_step(_tables(tmp_path, success_vs_steps=s)))
    assert v["a: vs Diffusion Policy DDIM-16"] == R and v["a: vs ShortCut-16"] == R
    assert v["b: vs Diffusion Policy DDIM-16"] == NR
    assert v["c: vs Diffusion Policy DDIM-16"] == INC
    assert v["d: vs Diffusion Policy DDIM-16"] == INC
    assert v["e: vs Diffusion Policy DDIM-16"] == INC


def test_ood_gain_outcomes(tmp_path):
    def t1(hyb, dp, n=200):
        return pd.DataFrame([dict(condition="ood_pink", task="pick_place_color", method=m,
                                  seed=0, successes=k, episodes=n)
                             for m, k in (("HybridFlow", hyb), ("Diffusion Policy", dp))])

    cal = _calibration(("pick_place_color", {}, True))
    for (hyb, dp), verdict in (((140, 90), R), ((60, 140), NR), ((100, 95), INC),
                               ((100, 2), INC)):
        (row,) = claims.ood_gain(_tables(tmp_path, table1_success_rates=t1(hyb, dp),
                                         calibration=cal))
        assert row["verdict"] == verdict, (hyb, dp)


def test_table1_comparisons_pass_the_calibration_gate_of_their_stand_in(tmp_path):
    """A Table 1 row speaks only if its stand-in's Diffusion Policy calibrated: fabric_fold's
    +24 pts is inconclusive while its latest calibration row is out of range."""
    t1 = pd.DataFrame([dict(condition=c, method=m, trials="n", successes=k, episodes=100)
                       for c in ("in_distribution", "fabric_fold")
                       for m, k in (("HybridFlow", 74), ("Diffusion Policy", 54))])
    for fabric_ok, verdict in ((False, INC), (True, R)):
        cal = _calibration(("pick_place_color", {}, True), ("fabric_fold", {}, not fabric_ok),
                           ("fabric_fold", {"attach_radius": 0.025}, fabric_ok))
        rows = claims.gain_over_dp(_tables(tmp_path, table1_success_rates=t1, calibration=cal))
        v = _verdicts(rows)
        assert v["in_distribution"] == R and v["fabric_fold"] == verdict
        if not fabric_ok:
            (row,) = (r for r in rows if r["setting"].startswith("fabric_fold"))
            assert "fabric_fold: Diffusion Policy failed calibration" in row["note"]
    # rows that name their knobs and budget are gated by the calibration at those only
    cal = _calibration(("pick_place_color", {}, True), ("fabric_fold", {"a": 1}, False),
                       ("fabric_fold", {"a": 2}, True)).assign(train_steps=10000)
    for knobs, steps, note in (({"a": 1}, 10000, "failed calibration"), ({"a": 2}, 10000, ""),
                               ({"a": 2}, 5000, "training budget (5000 steps)")):
        rows = claims.gain_over_dp(_tables(tmp_path, calibration=cal, table1_success_rates=t1
                                           .assign(knobs=json.dumps(knobs), train_steps=steps)))
        (row,) = (r for r in rows if r["setting"].startswith("fabric_fold"))
        assert (note in row["note"]) if note else row["note"] == "", (knobs, steps)


def test_several_training_seeds_give_hierarchical_intervals_and_per_seed_values(tmp_path):
    s = pd.concat([_hyb_vs_dp("a", h, 40, seed=seed) for seed, h in enumerate((90, 50, 20))])
    (row,) = claims.matches_16_step(_tables(tmp_path, success_vs_steps=s))
    pooled = stats.newcombe(160, 300, 120, 300)
    assert row["ci_high"] - row["ci_low"] > 2 * (pooled[2] - pooled[1])
    assert row["per_seed"] == "seed 0: 90% vs 40%; seed 1: 50% vs 40%; seed 2: 20% vs 40%"
    assert row["verdict"] == INC  # the seeds disagree: not evidence of non-inferiority
    (one,) = claims.matches_16_step(_tables(tmp_path, success_vs_steps=_hyb_vs_dp("a", 90, 40)))
    assert one["per_seed"] == ""


def test_multistep_meanflow_success_and_the_printed_update(tmp_path):
    n = 400
    mf = [("meanflow", "meanflow", 1, 100, n), ("meanflow", "meanflow", 2, 300, n),
          ("meanflow", "meanflow", 4, 102, n)]
    tables = _tables(tmp_path, success_vs_steps=_success("a", mf))
    rows = claims.multistep_meanflow(tables)
    # +50 pts at 2 steps is a significant gain (claim not reproduced); +0.5 pts at 4 is not
    assert _verdicts(rows) == {"a: success, 2 steps": NR, "a: success, 4 steps": R}
    assert [r["setting"] for r in rows if r["ours"] == "not run"][-1] == \
        "success, the paper's printed update"
    # the printed update, marked by the sampler name (2 steps) or by the update column (4)
    printed = pd.concat([
        _success("p", [("meanflow", "meanflow", 1, 500, 2000),
                       ("meanflow", "meanflow_printed", 2, 510, 2000)]),
        _success("p", [("meanflow", "meanflow", 4, 600, 2000)], update="printed")])
    v = _verdicts(claims.multistep_meanflow(_tables(tmp_path, success_vs_steps=printed)))
    # +0.5 pts: no gain (reproduced); +5 [+2.2, +7.8] pts: a gain and < +10 pts at once
    assert v["p: success, 2 steps, printed update"] == R
    assert v["p: success, 4 steps, printed update"] == INC
    assert "p: success, 4 steps" not in v  # the printed rows are not the correct update's
    assert "success, the paper's printed update" not in v


def test_alpha_optimum_uses_the_paired_differences(tmp_path):
    alphas = [0.05, 0.1, 0.15, 0.2, 0.3]

    def val(task, loss, se, seed=0):
        best = min(loss)
        return [dict(task=task, alpha=a, refine="reflow", seed=seed, val_loss=v,
                     val_loss_se=se, minus_best=v - best, minus_best_se=se)
                for a, v in zip(alphas, loss, strict=True)]

    rows = (val("in_range", [5, 3, 1, 2, 4], 0.1)          # best 0.15
            + val("outside", [1, 2, 3, 3, 4], 0.1)          # best 0.05, 0.15 clearly worse
            + val("unsure", [1.0, 1.05, 1.1, 2, 3], 0.1)    # best 0.05, 0.15 within noise
            + val("seeds", [5, 3, 1, 2, 4], 0.1) + val("seeds", [5, 3, 2, 1, 4], 0.1, seed=1))
    out = claims.alpha_optimum(_tables(tmp_path, alpha_ablation_val=pd.DataFrame(rows)))
    verdicts = {r["setting"].split(":")[0]: r["verdict"] for r in out}
    assert verdicts == {"in_range": R, "outside": NR, "unsure": INC, "seeds": R}
    assert [r["per_seed"] for r in out][-1] == "seed 0: alpha 0.15; seed 1: alpha 0.2"


@pytest.mark.parametrize("curve, verdict", [
    ((57, 67, 74, 76, 74, 74), INC),   # lift: 0.5 is not significantly worse than 0.2
    ((40, 70, 80, 78, 70, 40), R), ((40, 50, 50, 50, 70, 85), NR), ((1, 2, 3, 4, 2, 1), INC)])
def test_alpha_optimum_success(tmp_path, curve, verdict):
    succ = pd.DataFrame([dict(task="t", objective="meanflow", sampler="hybridflow", steps=2,
                              alpha=a, refine="reflow", seed=0, successes=k, episodes=100)
                         for a, k in zip((0.05, 0.1, 0.15, 0.2, 0.3, 0.5), curve, strict=True)])
    (row,) = [r for r in claims.alpha_optimum(_tables(tmp_path, alpha_ablation_success=succ))
              if r["ours"] != "not run"]
    assert row["verdict"] == verdict


def _latency(ratios_by_run):
    return pd.DataFrame([dict(obs="low-dim", backbone="mlp", hybridflow_p50_ms=3.0,
                              ddim16_p50_ms=3.0 * r, ratio_ddim16_over_hybridflow=r,
                              measured_utc=f"2026-01-01T0{i}:00:00Z")
                         for i, r in enumerate(ratios_by_run)]
                        + [dict(obs="paper", backbone="paper (A100)", hybridflow_p50_ms=19.0,
                                ddim16_p50_ms=152.0, ratio_ddim16_over_hybridflow=8.0)])


@pytest.mark.parametrize("runs, verdict, ci", [
    ((9.0,), INC, None), ((7.0, 9.0), INC, None), ((6.5, 7.0, 9.0), R, (6.5, 9.0)),
    ((4.4, 5.7, 6.3), NR, (4.4, 6.3)), ((4.4, 7.8, 5.7), INC, (4.4, 7.8))])
def test_speedup_needs_three_runs_and_uses_their_spread(tmp_path, runs, verdict, ci):
    (row,) = claims.speedup(_tables(tmp_path, latency_summary=_latency(runs)))
    assert row["verdict"] == verdict
    if ci is None:
        assert row["ci_low"] is None and f"{len(runs)} run(s)" in row["note"]
    else:
        assert (row["ci_low"], row["ci_high"]) == pytest.approx(ci)


@pytest.mark.parametrize("low, high, plateau, multistep", [
    (3.5, 5.0, R, R), (1.1, 2.0, NR, NR), (2.0, 4.0, INC, INC)])
def test_validation_loss_ratio_rules(tmp_path, low, high, plateau, multistep):
    # plateau: threshold 3; multi-step: the same interval divided by 3 against 0.9
    v = pd.DataFrame([dict(task="t", meanflow_1=0.03, plateau_reference=0.01,
                           plateau_ratio=(low + high) / 2, plateau_ratio_low=low,
                           plateau_ratio_high=high)
                      | {f"meanflow_{k}_over_1{s}": x / 3.3 for k in (2, 4)
                         for s, x in (("", (low + high) / 2), ("_low", low), ("_high", high))}])
    tables = _tables(tmp_path, validation_loss_claims=v)
    assert [r["verdict"] for r in claims.meanflow_plateau(tables)] == [plateau]
    assert {r["verdict"] for r in claims.multistep_meanflow(tables)} == {multistep}


@pytest.mark.parametrize("err, multistep, erratum", [
    ((1.0, 0.95, 3.0), R, R), ((1.0, 0.5, 0.5), NR, NR), ((1.0, 0.85, 1.0), INC, INC)])
def test_toy_point_estimate_rules(tmp_path, err, multistep, erratum):
    one, many, printed = err
    toy = pd.DataFrame([dict(network="trained", sampler=s, err=e) for s, e in (
        ("meanflow K=1", one), ("meanflow K=2", many), ("meanflow K=4", many),
        ("hybridflow refine=reflow", 1.0), ("hybridflow refine=printed", printed))])
    tables = _tables(tmp_path, toy_refine_erratum=toy)
    assert {r["verdict"] for r in claims.multistep_meanflow(tables)
            if r["ours"] != "not run"} == {multistep}
    assert [r["verdict"] for r in claims.erratum(tables)] == [erratum]


@pytest.mark.parametrize("printed, correct, val, verdict", [
    (2, 74, (1.3, 0.01), R), (90, 74, (0.7, 0.01), NR), (70, 74, (1.01, 0.05), INC)])
def test_erratum_success_and_validation_rules(tmp_path, printed, correct, val, verdict):
    succ = pd.DataFrame([dict(task="t", objective="meanflow", sampler="hybridflow", steps=2,
                              alpha=0.15, refine=r, seed=0, successes=k, episodes=100)
                         for r, k in (("printed", printed), ("reflow", correct))])
    loss = pd.DataFrame([dict(task="t", alpha=0.15, refine=r, seed=0, val_loss=v,
                              val_loss_se=v * val[1])
                         for r, v in (("printed", val[0]), ("reflow", 1.0))])
    rows = claims.erratum(_tables(tmp_path, alpha_ablation_success=succ, alpha_ablation_val=loss))
    assert [r["verdict"] for r in rows if r["ours"] != "not run"] == [verdict, verdict]



def test_erratum_validation_without_a_standard_error_is_a_point_estimate(tmp_path):
    """One held-out episode (the smoke profile) leaves val_loss_se NaN: no interval, so the
    row is the per-seed mean log ratio, inconclusive, with a note (not a crash)."""
    loss = pd.DataFrame([dict(task="t", alpha=0.15, refine=r, seed=s, val_loss=v * (1 + s),
                              val_loss_se=float("nan"))
                         for s in (0, 1) for r, v in (("printed", 2.0), ("reflow", 1.0))])
    (row,) = claims.erratum(_tables(tmp_path, alpha_ablation_val=loss))[-1:]
    assert (row["setting"], row["ours"], row["verdict"]) == (
        "t: validation loss at alpha 0.15", "2.00x", INC)
    assert row["ci_low"] is None and "standard error" in row["note"]

def test_provenance_columns(tmp_path):
    s = pd.concat([_hyb_vs_dp("a", 300, 300, n=400), _hyb_vs_dp("b", 300, 300, n=400)])
    s = s.assign(profile="full", git_sha="notebook", git_dirty=False)
    runs = pd.DataFrame([dict(task=t, objective=o, seed=0, train_git_sha=sha)
                         for t, o, sha in (("a", "meanflow", "s1"), ("a", "ddpm", "s1"),
                                           ("b", "meanflow", "s1"), ("b", "ddpm", "s2"))])
    _tables(tmp_path, success_vs_steps=s, train_runs=runs)
    table = claims.build(tmp_path).set_index("setting")
    a, b = (table.loc[f"{t}: vs Diffusion Policy DDIM-16 (75% vs 75%, n=400)"] for t in "ab")
    assert (a.profile, a.seeds, a.n_episodes, a.train_git_sha, a.provenance_flag) == (
        "full", "0", "400", "s1", "")
    assert (b.train_git_sha, b.provenance_flag) == ("s1;s2", "2 commits")
    _tables(tmp_path, success_vs_steps=s.assign(train_git_sha="t1", git_dirty=True))
    table = claims.build(tmp_path).query("ours != 'not run'")
    assert set(table["train_git_sha"]) == {"t1"}
    assert set(table["provenance_flag"]) == {"dirty tree"}
    # a baseline policy that calibration trained at a dirty tree (matched by its weights' sha)
    s = s.assign(policy_sha256=["hyb_a", "dp", "hyb_b", "dp_b"])
    cal = pd.DataFrame([dict(task="a", knobs="{}", policy_sha256="dp", git_dirty=True,
                             in_range=True, successes=60, episodes=100)])
    _tables(tmp_path, success_vs_steps=s, calibration=cal)
    flags = claims.build(tmp_path).set_index("setting")["provenance_flag"]
    assert flags.loc["a: vs Diffusion Policy DDIM-16 (75% vs 75%, n=400)"] == "dirty tree"
    assert flags.loc["b: vs Diffusion Policy DDIM-16 (75% vs 75%, n=400)"] == "2 commits"


def test_missing_tables_are_inconclusive_not_run(tmp_path):
    table = claims.build(tmp_path)
    assert set(table["verdict"]) == {INC}
    assert set(table["ours"]) == {"not run"}
    assert len(table) == len(claims.CLAIMS)  # one "not run" row per claim
    assert list(table.columns) == list(claims.COLUMNS)


def test_markdown_and_readme_block():
    table = pd.DataFrame([claims._row("c", "s", "1x", "2.00x", 1.5, 2.5, R, "rule", "e",
                                      note="why")])
    md = report.markdown(table.drop(columns="_src"))
    assert "| c | s | 1x | 2.00x | [1.5, 2.5] | **reproduced** | why |" in md
    assert "- *c*: rule" in md
    text = f"intro\n{report.README_BEGIN}\nold\n{report.README_END}\nrest\n"
    new = report.update_readme(text, md)
    assert "old" not in new and md in new and new.startswith("intro") and new.endswith("rest\n")
    with pytest.raises(ValueError, match="markers"):
        report.update_readme("no markers", md)


def test_write_uses_io(tmp_path, monkeypatch):
    monkeypatch.setenv("PAPER_REPRO_OUT", str(tmp_path))
    (tmp_path / "results").mkdir()
    readme = tmp_path / "README.md"
    readme.write_text(f"x\n{report.README_BEGIN}\n{report.README_END}\n"
                      f"{report.SUMMARY_BEGIN}\n{report.SUMMARY_END}\n")
    table = report.write(readme)
    assert (tmp_path / "results" / "claims.csv").is_file()
    assert (tmp_path / "results" / "claims.md").read_text().startswith("# Claims")
    text = readme.read_text()
    assert "Verdict rules" in text and len(table) == len(claims.CLAIMS)
    assert "Caveats:" in text.split(report.SUMMARY_BEGIN)[1]


def test_summary_fills_every_number_from_the_table():
    rows = [claims._row("speed", "low-dim", "8.0x", "7.41x", 7.3, 7.5, R, "rule", "e"),
            claims._row("speed", "image", "8.0x", "3.90x", 3.8, 4.0, NR, "rule", "e"),
            claims._row("gain", "lift", "+20 pts", "-6 pts", -0.17, 0.06, INC, "rule", "e")]
    table = pd.DataFrame(rows).drop(columns="_src").assign(
        train_git_sha=["a" * 40, "", "b" * 40 + ";" + "a" * 40])
    text = report.summary(table, "c" * 40)
    assert ("- **speed** (paper: 8.0x): reproduced in 1, not reproduced in 1 of 2 settings."
            in text)
    assert "  - reproduced: low-dim: 7.41x." in text and "  - not reproduced: image: 3.90x." in text
    assert "- **gain** (paper: +20 pts): inconclusive in 1 of 1 settings." in text
    assert "Trainings at aaaaaaaaaa, bbbbbbbbbb; table made at cccccccccc." in text
    assert all(c in text for c in report.CAVEATS)


def test_readme_summary_is_generated_from_the_committed_claims_table():
    """README's "What reproduced" block is `report.summary` of results/claims.csv: no number
    in it was typed by hand."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    table = pd.read_csv(root / "results" / "claims.csv", dtype={"train_git_sha": str})
    block = (root / "README.md").read_text().split(report.SUMMARY_BEGIN)[1].split(
        report.SUMMARY_END)[0]
    assert block == "\n" + report.summary(table, table["git_sha"].iloc[0])


def test_readme_table1_is_generated_from_the_committed_table():
    """README's Table 1 block is `report.table1_block` of results/table1_real_robot.csv."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    block = (root / "README.md").read_text().split(report.TABLE1_BEGIN)[1].split(
        report.TABLE1_END)[0]
    assert block == "\n" + report.table1_block(root / "results")


def test_table1_block_renders_every_row_and_names_its_commit(tmp_path):
    pd.DataFrame({"task": ["Pick", "Fold"], "condition": ["ID", "Success"],
                  "HybridFlow": ["5/10", "6/10"], "Diffusion Policy": ["4/10", "7/10"],
                  "git_sha": ["c" * 40] * 2, "seeds": ["[0, 1, 2]"] * 2,
                  "date_utc": ["2026-12-18T00:00:00Z"] * 2}
                 ).to_csv(tmp_path / "table1_real_robot.csv", index=False)
    block = report.table1_block(tmp_path).splitlines()
    assert block[:4] == ["| task | condition | HybridFlow | Diffusion Policy |",
                         "|---|---|---|---|", "| Pick | ID | 5/10 | 4/10 |",
                         "| Fold | Success | 6/10 | 7/10 |"]
    assert "notebook 05 at cccccccccc, training seeds [0, 1, 2]" in block[-1]
    assert report.table1_block(tmp_path / "nowhere") is None


def test_committed_claims_table_is_the_rebuild_of_the_committed_results():
    """results/claims.csv is what `paper-repro claims` makes of the committed results/ today:
    no verdict or interval in it was edited by hand or left behind by older rules."""
    import io as _io
    from pathlib import Path

    results = Path(__file__).resolve().parents[1] / "results"
    rebuilt = claims.build(results)
    rebuilt = pd.read_csv(_io.StringIO(rebuilt.to_csv(index=False)))
    committed = pd.read_csv(results / "claims.csv")[list(rebuilt.columns)]
    pd.testing.assert_frame_equal(committed, rebuilt)


def test_versus_best_baseline_takes_the_best_of_8_or_16_steps_seed_means():
    """Notebook 04's comparison: each baseline's best step count among 8 and 16 (its other
    counts only when it ran neither), rates and intervals averaged over seeds first."""
    def point(task, sampler, steps, seed, rate, low, high):
        return dict(task=task, sampler=sampler, steps=steps, seed=seed, success_rate=rate,
                    ci_low=low, ci_high=high)

    results = pd.DataFrame([
        point("lift", "hybridflow", 2, 0, 0.6, 0.5, 0.7),
        point("lift", "hybridflow", 2, 1, 0.8, 0.7, 0.9),  # seed mean 0.7 in [0.6, 0.8]
        point("lift", "ddim", 4, 0, 0.95, 0.9, 1.0),  # the best rate, but at 4 steps
        point("lift", "ddim", 8, 0, 0.5, 0.4, 0.6),
        point("lift", "ddim", 16, 0, 0.75, 0.65, 0.85),
        point("lift", "euler", 1, 0, 0.2, 0.1, 0.3),  # no 8 or 16: every count counts
        point("lift", "euler", 4, 0, 0.4, 0.3, 0.5)])
    got = evidence.versus_best_baseline(results, ("lift",), {"ddim": "DP", "euler": "ReFlow"})
    assert got[["baseline", "baseline_steps"]].values.tolist() == [["DP", 16], ["ReFlow", 4]]
    assert got["baseline_rate"].tolist() == [0.75, 0.4]
    assert got["hybridflow_rate"].tolist() == pytest.approx([0.7, 0.7])
    assert got["difference"].tolist() == pytest.approx([-0.05, 0.3])
    assert got["intervals_overlap"].tolist() == [True, False]  # [0.6, 0.8] vs [0.3, 0.5]
    assert got["hybridflow_at_least_as_high"].tolist() == [False, True]
