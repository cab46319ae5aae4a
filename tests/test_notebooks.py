"""Every notebook runs top to bottom in the smoke profile and writes its outputs.

Outputs go to a temporary directory (``PAPER_REPRO_OUT``), never over the committed
full-profile figures and results.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))

# the files each notebook must produce (figures/ and results/ relative to the output root)
EXPECTED = {
    "00": ["figures/quickstart_training.png", "figures/quickstart_rollout.png",
           "results/quickstart_eval.csv", "runs/quickstart_rollout.rrd"],
    "01": ["figures/toy_error_accumulation.png", "figures/toy_hybridflow_stages.png",
           "figures/toy_kl_shift.png", "figures/toy_lipschitz.png",
           "results/toy_error_accumulation.csv", "results/toy_refine_erratum.csv",
           "results/toy_renoise_variance.csv", "results/toy_kl_shift.csv"],
    "02": ["figures/fig1_validation_loss.png", "results/validation_loss.csv",
           "results/validation_loss_claims.csv"],
    "03": ["figures/fig4_alpha_ablation.png", "results/alpha_ablation_val.csv",
           "results/alpha_ablation_success.csv"],
    "04": ["figures/fig5_success_vs_steps.png", "results/success_vs_steps.csv",
           "results/success_vs_steps_claim.csv"],
    "05": ["figures/fig6_pick_place_filmstrip.png", "figures/fig7_fabric_filmstrip.png",
           "results/table1_real_robot.csv", "results/table1_real_robot.md"],
    "06": ["figures/latency_vs_nfe.png", "figures/latency_encoder_split.png",
           "results/latency.csv", "results/latency_split.csv", "results/latency_summary.csv"],
}


@pytest.mark.parametrize("nb", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_smoke_profile(nb, tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "notebooks" / "run.py"), "--profile", "smoke",
         "--only", nb.name[:2], "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for rel in EXPECTED.get(nb.name[:2], []):
        assert (tmp_path / rel).exists(), f"{nb.name} did not write {rel}"
    for png in (tmp_path / "figures").glob("*.png"):
        meta = json.loads(png.with_suffix(".json").read_text())
        assert meta["profile"] == "smoke" and meta["git_sha"]
