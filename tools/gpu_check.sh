#!/usr/bin/env bash
# The GPU check of issues 10 and 31, for the device machine: run from the repository root,
#   OUT=/some/folder tools/gpu_check.sh            (on the device; OUT defaults to ./out/gpu_check)
#   OUT="$(mktemp -d)" tools/gpu_check.sh --tiny        (a dry run with tiny sizes, on any machine)
# Installs the project (no network: --no-build-isolation --no-deps), records the GPU, then runs the
# steps of `python -m jaxsparse.benchmarks.gpu` in order of importance, each in its own process under
# its own time limit (a kernel that crashes its process costs only its own step), all together under
# TOTAL_SECONDS (default 285, under 5 minutes) of which the last 15 are kept for the tables (summary
# step: $OUT/summary.md, and summary.json's "summary", whatever ran).
# Every step writes $OUT/<step>[-<kernel|config>].json as it goes; $OUT/steps.txt logs each step's exit
# status and seconds.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-out/gpu_check}"
TOTAL_SECONDS="${TOTAL_SECONDS:-285}"
SUMMARY_SECONDS=15  # the summary step's limit (below)
PYTHON="${PYTHON:-python}"
TINY=()
if [ "${1:-}" = "--tiny" ]; then TINY=(--tiny); fi
mkdir -p "$OUT"
start=$(date +%s)
end=$((start + TOTAL_SECONDS - SUMMARY_SECONDS))  # the steps' deadline; the summary's comes after

remaining() { echo $((end - $(date +%s))); }

# run_step NAME LIMIT COMMAND...: the command under min(LIMIT, what is left of the total).
run_step() {
  local name=$1 limit=$2
  shift 2
  local left
  left=$(remaining)
  if [ "$left" -lt 10 ]; then
    echo "$name skipped: total time limit reached" | tee -a "$OUT/steps.txt"
    return
  fi
  [ "$limit" -gt "$left" ] && limit=$left
  local t0 status
  t0=$(date +%s)
  timeout --signal=TERM --kill-after=5 "$limit" "$@" >"$OUT/$name.log" 2>&1
  status=$?
  echo "$name exit=$status seconds=$(($(date +%s) - t0)) limit=$limit" | tee -a "$OUT/steps.txt"
}

# gpu STEP LIMIT [--kernel K | --config C]: a step of the Python check; --budget tells it when to stop
# starting new cases; the log is named like the step's JSON.
gpu() {
  local step=$1 limit=$2 name=$1
  shift 2
  [ $# -ge 2 ] && name="$step-$2"
  run_step "$name" "$limit" "$PYTHON" -m jaxsparse.benchmarks.gpu "$step" --out "$OUT" \
    --budget $((limit * 3 / 4)) "${TINY[@]}" "$@"
}

: >"$OUT/steps.txt"
{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv 2>&1 || true; } >"$OUT/gpu.txt"
# install this checkout unless the Python already imports jaxsparse from it (an editable install)
if ! "$PYTHON" -c "import jaxsparse, pathlib, sys; sys.exit(pathlib.Path.cwd().resolve() not in pathlib.Path(jaxsparse.__file__).resolve().parents)" 2>/dev/null; then
  run_step install 45 "$PYTHON" -m pip install --no-build-isolation --no-deps -e .
fi
gpu info 20
gpu auto 30
gpu correctness 30 --kernel mosaic_gpu
gpu correctness 30 --kernel pallas
gpu kernel 40 --kernel mosaic_gpu
gpu kernel 40 --kernel pallas
gpu model 70 --config dense
gpu model 60 --config sparse
gpu sweep 40
end=$((start + TOTAL_SECONDS))
gpu summary 15
echo "total seconds=$(($(date +%s) - start))" | tee -a "$OUT/steps.txt"
