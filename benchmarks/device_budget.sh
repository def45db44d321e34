#!/usr/bin/env bash
# One GPU call of at most BUDGET seconds (default 570, under the device tool's 600 s a call): the
# device_run.sh runs below, most important first, each cut at its own limit or at what is left of
# the budget, and skipped when under 40 s are left. A run cut short still leaves its earlier files
# in $OUT; $OUT/times.txt says when each ended and its status (124: cut at its limit).
#   BUDGET=400 bash benchmarks/device_budget.sh [run names...]
# Runs: tests, head, head_mps, base, multiproc, mps8, floors, p5c5, p7mps, p8mps, p9mps, contention, p6mps, p5nocopy, ab, hostab (default: the first five; the CUDA
# tests first, since session 10 changed the surface kernel, untested on CUDA). "base" needs
# a copy of an earlier tree in out/base (git archive C | tar -x -C out/base), carried (else rc=1).
set -uo pipefail
T0=$(date +%s); END=$((T0 + ${BUDGET:-570}))
RUN=${DEVICE_RUN:-benchmarks/device_run.sh}
mark() { echo "$1 $(date +%T) +$(( $(date +%s) - T0 ))s${2:+ $2}" >> "$OUT/times.txt"; }
step() {  # step LIMIT_S NAME command...
  local max=$1 name=$2 left=$((END - $(date +%s))); shift 2
  if [ "$left" -lt 40 ]; then mark "$name" "skipped ($left s left)"; return; fi
  [ "$max" -gt "$left" ] && max=$left
  # SIGINT first, so that a load test's finally stops the server it spawned.
  timeout -s INT -k 10 "$max" "$@"; mark "$name" "rc=$?"
  # A run cut inside an MPS step may leave its daemon: later runs are timed without one.
  pkill -f nvidia-cuda-mps 2>/dev/null || true
}
mark start
lscpu | grep -E "^(Thread|Core|Socket|Model name|CPU\(s\)|NUMA node\(s\))" > "$OUT/lscpu.txt" 2>/dev/null
LT=(HTTP_WORKERS=6 CLIENT_PROCS=3 LEVELS=${LEVELS:-24,32,48} LT_SECONDS=${LT_SECONDS:-4})
for run in "${@:-tests head head_mps base multiproc}"; do for r in $run; do case $r in
  head) step 130 head env "${LT[@]}" PIPELINE_WORKERS=5 TAG=_head bash "$RUN" loadtest-mp;;
  head_mps) step 130 head_mps env "${LT[@]}" PIPELINE_WORKERS=5 SERVER_ARGS=--cuda-mps TAG=_head_mps bash "$RUN" loadtest-mp;;
  base) step 120 base env "${LT[@]}" PIPELINE_WORKERS=5 TAG=_base bash "$RUN" loadtest-base;;
  multiproc) step 150 multiproc env PROCS=16 MP_OUT=device BATCH=64 MP_SECONDS=3 bash "$RUN" multiproc,multiproc-mps;;
  tests) step 120 tests bash "$RUN" tests;;
  mps8) step 130 mps8 env "${LT[@]}" PIPELINE_WORKERS=8 SERVER_ARGS=--cuda-mps TAG=_head_mps8 bash "$RUN" loadtest-mp;;
  # Session 15's layouts, with 5 load processes: 5 pipeline workers, and 7 under MPS (8-16 % more on one H200 host).
  p5c5) step 130 p5c5 env "${LT[@]}" PIPELINE_WORKERS=5 CLIENT_PROCS=5 TAG=_p5c5 bash "$RUN" loadtest-mp;;
  p7mps) step 130 p7mps env "${LT[@]}" PIPELINE_WORKERS=7 CLIENT_PROCS=5 SERVER_ARGS=--cuda-mps TAG=_p7mps bash "$RUN" loadtest-mp;;
  # More workers under MPS (session 16): the cores were there (9.7-12.7 of 16 busy with 5-7 workers).
  p8mps) step 130 p8mps env "${LT[@]}" PIPELINE_WORKERS=8 CLIENT_PROCS=5 SERVER_ARGS=--cuda-mps TAG=_p8mps bash "$RUN" loadtest-mp;;
  p9mps) step 130 p9mps env "${LT[@]}" HTTP_WORKERS=5 PIPELINE_WORKERS=9 CLIENT_PROCS=5 SERVER_ARGS=--cuda-mps TAG=_p9mps bash "$RUN" loadtest-mp;;
  contention) step 200 contention bash "$RUN" contention;;
  # Session 16's best layout (6 workers under MPS), and P=5 without the copy thread (its A/B).
  p6mps) step 130 p6mps env "${LT[@]}" PIPELINE_WORKERS=6 CLIENT_PROCS=5 SERVER_ARGS=--cuda-mps TAG=_p6mps bash "$RUN" loadtest-mp;;
  p5nocopy) step 130 p5nocopy env "${LT[@]}" PIPELINE_WORKERS=5 CLIENT_PROCS=5 SERVER_ARGS=--no-body-copy-thread TAG=_p5nocopy bash "$RUN" loadtest-mp;;
  # This tree against out/base (carried), alternately on one machine, in session 16's P=5 layout.
  ab) step ${AB_LIMIT:-300} ab env "${LT[@]}" PIPELINE_WORKERS=5 CLIENT_PROCS=5 AB_ROUNDS="${AB_ROUNDS:-1 2}" bash "$RUN" loadtest-ab;;
  # The host time of a small batch (profile_host.py's unprofiled ms a call), this tree then out/base.
  hostab) step 150 hostab bash -c 'export HOST_BATCHES=${HOST_BATCHES:-1,3,5} HOST_CALLS=${HOST_CALLS:-60} HOST_TOP=${HOST_TOP:-30}
    TAG=_head bash "$0" host && cd out/base && ln -sfn "$OLDPWD/.whl" .whl && TAG=_base bash benchmarks/device_run.sh host' "$RUN";;
  floors) step 150 floors env CONNECTIONS=1,2,4,8 BATCHES=1,5,16 bash "$RUN" floors,count,host;;
  *) mark "$r" "unknown run";;
esac; done; done
