#!/usr/bin/env bash
# The GPU lane (issue 44): what can only be checked on a lent CUDA device, in one short run
# that fits 10 minutes of device time. From the repository root:
#
#     scripts/gpu_check.sh                 # on the lent machine: DEVICE=cuda, writes results/gpu/
#     scripts/gpu_check.sh --dry-run       # print the steps, run nothing
#     DEVICE=cpu OUT=/tmp/g scripts/gpu_check.sh   # the same steps on the CPU (a rehearsal)
#
# Steps (each runs even if one before it failed; its exit status is recorded):
#   1. cuda_tests: the CUDA tests (pytest -k cuda: Policy on CUDA, a recorded rollout, every
#      objective's training on CUDA, the GPU bench), skipped on a machine without CUDA;
#   2. latency: whole-policy latency at batch 1 of every objective's untrained `full`
#      policy on lift's shapes (`paper-repro bench --device $DEVICE`), HybridFlow vs DDIM-16
#      in ms, each chunk timed until it is back on the host: the paper's measure, whose
#      absolute times hold only on a GPU;
#   3. repro: one low-dim task (lift), every method, one seed (0) through
#      `paper-repro repro --profile smoke --stage eval --device $DEVICE` (train on the
#      device, evaluate, validate, film), in a scratch output root, so the training path
#      runs end to end on the device.
# Writes under $OUT (default results/gpu): provenance.json (git sha, torch, CUDA, the GPU,
# date, each step's status and seconds), <step>.log, latency.csv (bench's CSV, provenance
# columns included), repro_train_runs.csv and repro_success_rates.csv (the smoke run's
# tables). Exit status: 0 when every step passed.
#
# Budget (an H100 is far faster than this CPU for these sizes; device time also counts the
# machine's start): tests ~1-2 min, latency ~1 min, repro ~3-4 min. TIMEOUT_S caps each step
# (default 170 s: 3 x 170 s < 10 min).
set -u
cd "$(dirname "$0")/.."
DEVICE=${DEVICE:-cuda}
OUT=${OUT:-results/gpu}
PY=${PY:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python)}
REPEATS=${REPEATS:-100}
TIMEOUT_S=${TIMEOUT_S:-170}
DRY=0
[ "${1:-}" = "--dry-run" ] && DRY=1
if [ -z "${SCRATCH:-}" ]; then SCRATCH=$(mktemp -d); trap 'rm -rf "$SCRATCH"' EXIT; fi
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # this checkout's code, as provenance says

steps=(cuda_tests latency repro)
cmd_cuda_tests="$PY -m pytest -q -p no:cacheprovider -k cuda tests/test_policy.py tests/test_viz_rerun.py tests/test_train.py tests/test_bench.py"
cmd_latency="$PY -m paper_repro.cli demos --task lift --episodes 3 --out $SCRATCH/lift.hdf5 && $PY -m paper_repro.cli bench --dataset $SCRATCH/lift.hdf5 --preset full --steps 2 16 --repeats $REPEATS --device $DEVICE --out $OUT/latency.csv"
cmd_repro="PAPER_REPRO_OUT=$SCRATCH/out $PY -m paper_repro.cli repro --profile smoke --stage eval --tasks lift --seeds 0 --workers 1 --device $DEVICE --quiet && cp $SCRATCH/out/results/train_runs_smoke.csv $OUT/repro_train_runs.csv && cp $SCRATCH/out/results/success_rates_smoke.csv $OUT/repro_success_rates.csv"

if [ $DRY = 1 ]; then
    echo "gpu_check (dry run): DEVICE=$DEVICE OUT=$OUT, each step at most ${TIMEOUT_S} s"
    for s in "${steps[@]}"; do v="cmd_$s"; echo "$s: ${!v}"; done
    exit 0
fi

mkdir -p "$OUT"
status=()
for s in "${steps[@]}"; do
    v="cmd_$s"
    t0=$(date +%s)
    timeout "$TIMEOUT_S" bash -c "${!v}" > "$OUT/$s.log" 2>&1
    rc=$?
    status+=("\"$s\": {\"exit\": $rc, \"seconds\": $(( $(date +%s) - t0 ))}")
    echo "gpu_check $s: exit $rc ($(( $(date +%s) - t0 )) s; $OUT/$s.log)"
done

STEPS_JSON="{$(IFS=,; echo "${status[*]}")}" DEVICE=$DEVICE OUT=$OUT "$PY" - <<'EOF'
import json, os, subprocess
import torch
from paper_repro.core import provenance
gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
smi = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                      "--format=csv,noheader"], capture_output=True, text=True) \
    if gpu else None
record = provenance.collect(device=os.environ["DEVICE"], cuda=torch.version.cuda, gpu=gpu,
                            nvidia_smi=smi.stdout.strip() if smi else None,
                            steps=json.loads(os.environ["STEPS_JSON"]))
path = os.path.join(os.environ["OUT"], "provenance.json")
with open(path, "w") as f:
    json.dump(record, f, indent=2)
    f.write("\n")
print(f"gpu_check: wrote {path}")
EOF
for s in "${status[@]}"; do case "$s" in *'"exit": 0,'*) ;; *) exit 1 ;; esac; done
