"""Tests of scripts/gpu_check.sh (issue 44): the GPU lane, rehearsed on the CPU."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "scripts" / "gpu_check.sh"


def run(tmp_path, *args, **env):
    env = os.environ | {"PY": sys.executable, "OUT": str(tmp_path / "gpu")} | env
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=600)


def test_dry_run_lists_the_three_steps_on_cuda_and_writes_nothing(tmp_path):
    done = run(tmp_path, "--dry-run", DEVICE="cuda")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("gpu_check (dry run): DEVICE=cuda")
    steps = {line.split(":", 1)[0]: line for line in lines[1:]}
    assert list(steps) == ["cuda_tests", "latency", "repro"]
    assert "-k cuda" in steps["cuda_tests"]
    assert "bench" in steps["latency"] and "--steps 2 16" in steps["latency"]
    assert "--device cuda" in steps["latency"] and "--device cuda" in steps["repro"]
    assert "--tasks lift --seeds 0" in steps["repro"] and "--stage eval" in steps["repro"]
    assert not (tmp_path / "gpu").exists()


@pytest.mark.slow
def test_cpu_rehearsal_writes_every_result_with_provenance(tmp_path):
    done = run(tmp_path, DEVICE="cpu", REPEATS="2")
    assert done.returncode == 0, done.stdout + done.stderr
    out = tmp_path / "gpu"
    record = json.loads((out / "provenance.json").read_text())
    assert record["device"] == "cpu" and record["git_sha"] and record["torch"]
    assert {s: v["exit"] for s, v in record["steps"].items()} == {
        "cuda_tests": 0, "latency": 0, "repro": 0}
    rows = list(csv.DictReader(open(out / "latency.csv")))
    assert {r["device"] for r in rows} == {"cpu"} and {r["batch_size"] for r in rows} == {"1"}
    assert {("hybridflow", "2"), ("ddim", "16")} <= {(r["sampler"], r["steps"]) for r in rows}
    runs = list(csv.DictReader(open(out / "repro_train_runs.csv")))
    assert sorted(r["objective"] for r in runs) == ["ddpm", "flow_matching", "meanflow",
                                                     "shortcut"]
    assert {(r["task"], r["seed"]) for r in runs} == {("lift", "0")}
    assert (out / "repro_success_rates.csv").is_file()


@pytest.mark.slow
def test_a_failing_step_is_recorded_and_fails_the_script(tmp_path):
    """A step that fails (here: an unknown device) does not stop the others; its status is
    in provenance.json and the script exits 1."""
    done = run(tmp_path, DEVICE="tpu", REPEATS="2", TIMEOUT_S="120")
    assert done.returncode == 1
    steps = json.loads((tmp_path / "gpu" / "provenance.json").read_text())["steps"]
    assert steps["cuda_tests"]["exit"] == 0  # skipped without CUDA
    assert steps["latency"]["exit"] != 0 and steps["repro"]["exit"] != 0
    assert "unknown device 'tpu'" in (tmp_path / "gpu" / "latency.log").read_text()
