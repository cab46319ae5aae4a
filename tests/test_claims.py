"""The claims table: the interval arithmetic against published values, and each verdict rule
on synthetic result tables built to land on one side of it."""

import pandas as pd
import pytest

from paper_repro import claims


def test_newcombe_matches_the_published_example():
    # Newcombe (1998), Stat. Med. 17:873, Table II example (method 10): 56/70 vs 48/80
    d, low, high = claims.newcombe(56, 70, 48, 80)
    assert d == pytest.approx(0.2)
    assert (low, high) == pytest.approx((0.0524, 0.3339), abs=5e-5)


def _success(task, rows):
    return pd.DataFrame([dict(task=task, objective=o, sampler=s, steps=k, alpha=0.15,
                              refine="reflow", seed=0, successes=n_ok, episodes=n)
                         for o, s, k, n_ok, n in rows])


def _table(tmp_path, name, df):
    df.to_csv(tmp_path / f"{name}.csv", index=False)


def by_setting(table, claim_fn):
    rows = pd.DataFrame(claim_fn(claims.load_tables(table)))
    return rows.set_index("setting")["verdict"].to_dict() if len(rows) else {}


def test_success_verdicts_follow_the_intervals(tmp_path):
    n = 400
    s = pd.concat([
        # a: HybridFlow equal to every baseline (non-inferior); b: far below DDIM
        _success("a", [("meanflow", "hybridflow", 2, 300, n), ("ddpm", "ddim", 16, 300, n),
                       ("flow_matching", "euler", 16, 300, n),
                       ("shortcut", "shortcut", 16, 300, n),
                       ("meanflow", "meanflow", 1, 100, n), ("meanflow", "meanflow", 2, 300, n),
                       ("meanflow", "meanflow", 4, 102, n)]),
        _success("b", [("meanflow", "hybridflow", 2, 100, n), ("ddpm", "ddim", 16, 300, n)]),
        # c: neither solves the task: nothing to conclude, however tight the interval
        _success("c", [("meanflow", "hybridflow", 2, 0, n), ("ddpm", "ddim", 16, 1, n)]),
    ])
    _table(tmp_path, "success_vs_steps", s)
    tables = claims.load_tables(tmp_path)
    match = {r["setting"].split(" (")[0]: r["verdict"] for r in claims.matches_16_step(tables)}
    assert match["a: vs Diffusion Policy DDIM-16"] == claims.REPRODUCED
    assert match["b: vs Diffusion Policy DDIM-16"] == claims.NOT_REPRODUCED
    assert match["c: vs Diffusion Policy DDIM-16"] == claims.INCONCLUSIVE
    gain = {r["setting"].split(" (")[0]: r["verdict"] for r in claims.gain_over_dp(tables)
            if r["ours"] != "not run"}
    assert gain == {"a": claims.NOT_REPRODUCED, "b": claims.NOT_REPRODUCED,
                    "c": claims.INCONCLUSIVE}
    multi = {r["setting"].split(" (")[0]: r["verdict"] for r in claims.multistep_meanflow(tables)
             if r["ours"] != "not run"}
    # +50 pts at 2 steps is a significant gain (claim not reproduced); +0.5 pts at 4 steps is not
    assert multi == {"a: success, 2 steps": claims.NOT_REPRODUCED,
                     "a: success, 4 steps": claims.REPRODUCED}


def test_missing_tables_are_inconclusive_not_run(tmp_path):
    table = claims.build(tmp_path)
    assert set(table["verdict"]) == {claims.INCONCLUSIVE}
    assert set(table["ours"]) == {"not run"}
    assert len(table) == len(claims.CLAIMS)  # one "not run" row per claim


def test_alpha_optimum_uses_the_paired_differences(tmp_path):
    alphas = [0.05, 0.1, 0.15, 0.2, 0.3]

    def val(task, loss, se):
        best = min(loss)
        return [dict(task=task, alpha=a, refine="reflow", seed=0, val_loss=v,
                     val_loss_se=se, minus_best=v - best, minus_best_se=se)
                for a, v in zip(alphas, loss, strict=True)]

    rows = (val("in_range", [5, 3, 1, 2, 4], 0.1)          # best 0.15
            + val("outside", [1, 2, 3, 3, 4], 0.1)          # best 0.05, 0.15 clearly worse
            + val("unsure", [1.0, 1.05, 1.1, 2, 3], 0.1))   # best 0.05, 0.15 within noise
    _table(tmp_path, "alpha_ablation_val", pd.DataFrame(rows))
    verdicts = {r["setting"].split(":")[0]: r["verdict"]
                for r in claims.alpha_optimum(claims.load_tables(tmp_path))}
    assert verdicts == {"in_range": claims.REPRODUCED, "outside": claims.NOT_REPRODUCED,
                        "unsure": claims.INCONCLUSIVE}


def test_markdown_and_readme_block():
    table = pd.DataFrame([claims._row("c", "s", "1x", "2.00x", 1.5, 2.5, claims.REPRODUCED,
                                      "rule", "e")])
    md = claims.markdown(table)
    assert "| c | s | 1x | 2.00x | [1.5, 2.5] | **reproduced** |" in md and "- *c*: rule" in md
    text = f"intro\n{claims.README_BEGIN}\nold\n{claims.README_END}\nrest\n"
    new = claims.update_readme(text, md)
    assert "old" not in new and md in new and new.startswith("intro") and new.endswith("rest\n")
    with pytest.raises(ValueError, match="markers"):
        claims.update_readme("no markers", md)
