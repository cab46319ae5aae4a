"""Every notebook runs top to bottom in the smoke profile and writes its outputs.

Outputs go to one temporary directory (``--out``), shared as ``make repro PROFILE=smoke``
shares ``out/smoke/``, never over the committed full-profile figures and results: the run
leaves every tracked file unchanged (and the default output root of the smoke profile is
the git-ignored ``out/smoke/``, ``tests/test_cli.py``). The executed copies record the
parameters they ran with, and the claims table builds from what they wrote.
"""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from paper_repro.experiments import claims, report

pytestmark = pytest.mark.slow  # minutes: every notebook runs in a kernel (make test-fast skips)

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))

# the files each notebook must produce (figures/ and results/ relative to the output root)
EXPECTED = {
    "00": ["figures/quickstart_training.png", "figures/quickstart_rollout.png",
           "results/quickstart_eval.csv", "runs/quickstart_rollout.rrd",
           "figures/quickstart_rollout_video.gif", "figures/quickstart_rollout_video.json"],
    "01": ["figures/toy_error_accumulation.png", "figures/toy_hybridflow_stages.png",
           "figures/toy_kl_shift.png", "figures/toy_lipschitz.png",
           "results/toy_error_accumulation.csv", "results/toy_refine_erratum.csv",
           "results/toy_renoise_variance.csv", "results/toy_kl_shift.csv"],
    "02": ["figures/fig1_validation_loss.png", "results/validation_loss.csv",
           "results/validation_loss_claims.csv"],
    "03": ["figures/fig4_alpha_ablation.png", "results/alpha_ablation_val.csv",
           "results/alpha_ablation_success.csv"],
    "04": ["figures/fig5_success_vs_steps.png", "results/success_vs_steps.csv",
           "results/success_vs_steps_claim.csv",
           "figures/fig5_videos/lift_hybridflow2_seed0/episode_000.gif",
           "figures/fig5_videos/lift_ddim16_seed0/videos.json"],
    "05": ["figures/fig6_pick_place_filmstrip.png", "figures/fig7_fabric_filmstrip.png",
           "results/table1_real_robot.csv", "results/table1_real_robot.md"],
    "06": ["figures/latency_vs_nfe.png", "figures/latency_encoder_split.png",
           "results/latency.csv", "results/latency_split.csv", "results/latency_summary.csv"],
    "07": ["figures/fig_training_budget.png", "results/budget.csv", "results/tuning.csv"],
}


def _tracked() -> dict[str, str]:
    """sha256 of every tracked file a notebook run could write (code and notebooks, which
    other work may edit meanwhile, are left out)."""
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.splitlines()
    return {n: hashlib.sha256((ROOT / n).read_bytes()).hexdigest() for n in names
            if (ROOT / n).is_file() and not n.endswith((".py", ".ipynb"))}


@pytest.fixture(scope="module", autouse=True)
def _tracked_files_unchanged():
    before = _tracked()
    yield
    after = _tracked()
    changed = sorted(n for n in before if after.get(n) != before[n])
    assert not changed, f"a smoke notebook run changed tracked files: {changed}"


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    """The output root every notebook of this module writes to."""
    return tmp_path_factory.mktemp("smoke")


@pytest.mark.parametrize("nb", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_smoke_profile(nb, out):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "notebooks" / "run.py"), "--profile", "smoke",
         "--only", nb.name[:2], "--out", str(out)],
        capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for rel in EXPECTED.get(nb.name[:2], []):
        assert (out / rel).exists(), f"{nb.name} did not write {rel}"
    for png in (out / "figures").glob("*.png"):
        meta = json.loads(png.with_suffix(".json").read_text())
        assert meta["profile"] == "smoke" and meta["git_sha"]
    executed = nbformat.read(out / "runs" / "notebooks" / nb.name, as_version=4)
    record = executed.metadata["paper_repro"]
    assert record["parameters"] == {"PROFILE": "smoke", "RECOMPUTE": False,
                                    "OUT_ROOT": str(out.resolve()), "CACHE_ROOT": None}
    assert record["git_sha"] and record["cells"] and record["duration_s"] > 0
    injected = [c for c in executed.cells if "injected-parameters" in c.metadata.get("tags", [])]
    assert len(injected) == 1 and "PROFILE = 'smoke'" in injected[0].source
    assert f"[smoke {nb.stem}] cell" in proc.stdout  # per-cell progress
    import pandas as pd  # its wall time, as a stage_times row

    times = pd.read_csv(out / "results" / "stage_times_smoke.csv")
    row = times[(times["stage"] == "notebooks") & (times["phase"] == nb.stem)]
    assert len(row) == 1 and row["finished"].item() == 1 and row["wall_s"].item() > 0
    assert abs(row["wall_s"].item() - record["duration_s"]) < 30


def test_claims_build_from_the_smoke_outputs(out):
    """``make repro``'s last step, ``paper-repro claims``, on the notebooks' smoke outputs
    (one held-out episode, two seeds: degenerate intervals must not crash it)."""
    table = claims.build(out / "results")
    assert len(table) and set(table["verdict"]) <= {
        claims.REPRODUCED, claims.NOT_REPRODUCED, claims.INCONCLUSIVE, claims.EXCEEDED}
    assert report.markdown(table).startswith("|")
