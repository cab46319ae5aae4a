"""Fixed-seed hashes of what a refactor must not change: demos, trainings, evaluations.

    python scripts/fixed_seed_hashes.py OUT_DIR [TRAIN_STEPS_FLAG]   # prints a JSON of hashes

It drives the command line (so it runs unchanged across refactors of the Python API): 6 lift
demos, a 60-step smoke training of each objective, six small evaluations (default samplers,
HybridFlow alpha 0.3 with the printed refine, 2-step MeanFlow, DDIM-4, shortcut-2), and
prints the sha256 of the demo file, of each policy's weights, of each metrics.csv without its
timing column and of each evaluation CSV without its provenance and timing columns. Run it at
two commits and compare the outputs (the train flag was ``--steps`` before the
``train_steps`` rename, ``--train-steps`` since). About a minute on one thread.
"""

import csv
import hashlib
import json
import subprocess
import sys
from pathlib import Path

OBJECTIVES = ("meanflow", "ddpm", "flow_matching", "shortcut")
EVALS = (("meanflow", []), ("meanflow", ["--alpha", "0.3", "--refine", "printed"]),
         ("meanflow", ["--sampler", "meanflow", "--steps", "2"]), ("ddpm", ["--steps", "4"]),
         ("flow_matching", []), ("shortcut", ["--steps", "2"]))
# provenance and timing columns: they differ between two runs of the same code
VOLATILE = {"git_sha", "git_dirty", "git_sha_at_write", "date_utc", "python", "torch",
            "mujoco", "package_version", "platform", "cpu", "cpu_capability", "cores",
            "torch_threads", "wall_time_s", "policy_ms_per_call"}


def run(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "paper_repro.cli", *args], check=True,
                   stdout=subprocess.DEVNULL)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def csv_sha(path: Path, drop: set[str]) -> str:
    rows = list(csv.DictReader(open(path)))
    keep = [k for k in rows[0] if k not in drop]
    table = json.dumps([[r[k] for k in keep] for r in rows])
    return hashlib.sha256(table.encode()).hexdigest()[:16]


def main(out: Path, steps_flag: str) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    ds = out / "lift.hdf5"
    if not ds.exists():
        run("demos", "--task", "lift", "--episodes", "6", "--out", str(ds))
    res = {"demos": sha(ds)}
    for obj in OBJECTIVES:
        d = out / obj
        run("train", "--preset", "smoke", "--dataset", str(ds), "--task", "lift", "--objective",
            obj, steps_flag, "60", "--set", "log_every=20", "--set", "val_every=20", "--set",
            "ckpt_every=40", "--out", str(d), "--quiet", "--threads", "1")
        res[f"{obj}.weights"] = sha(d / "policy" / "model.safetensors")
        res[f"{obj}.metrics"] = csv_sha(d / "metrics.csv", {"step_time_s"})
    for obj, extra in EVALS:
        path = out / f"eval-{obj}-{'_'.join(extra)}.csv"
        path.unlink(missing_ok=True)
        run("eval", "--policy", str(out / obj), "--episodes", "4", "--batch-size", "2", "--out",
            str(path), "--quiet", *extra)
        res[f"eval.{obj}.{'_'.join(extra)}"] = csv_sha(path, VOLATILE)
    return res


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2
                          else "--train-steps"), indent=1))
