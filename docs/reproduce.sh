#!/usr/bin/env bash
# The full reproduction (docs/results.md) with every command at its defaults, which are the
# recipe: 30 simulated demonstrations, the RCM-ACT recipe trained on each of the five splits, the
# run with the lowest held-out grasp deviation selected (the paper's model selection), 20
# closed-loop trials with each runtime (rcmact, paper) on two scene sets, failure analysis, report.
# Usage: bash docs/reproduce.sh [WORKDIR] (default: repro/). EPISODES sets the number of
# demonstrations (default 30), FOLDS how many splits are trained (default 5), JOBS how many at once.
set -euo pipefail
W=${1:-repro}
RCMACT=${RCMACT:-rcmact}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$W" && cd "$W"
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
stamp simulate;  $RCMACT simulate demos --episodes "${EPISODES:-30}" --out raw --workers 2
stamp ingest;    $RCMACT ingest raw --out ingested --strict
stamp sync;      $RCMACT sync ingested --out synced
stamp calibrate; $RCMACT calibrate synced --out calibrated
JOBS=${JOBS:-2}
THREADS=$(( $(nproc) / JOBS > 0 ? $(nproc) / JOBS : 1 ))
stamp "train folds 1-${FOLDS:-5} ($JOBS at a time)"
mkdir -p runs
seq 1 "${FOLDS:-5}" | xargs -P "$JOBS" -I{} sh -c "$RCMACT train calibrated --out runs/fold{} --split {}/5 \
    --threads $THREADS > runs/fold{}.train.log 2>&1 || { tail -3 runs/fold{}.train.log; exit 255; }"
stamp evaluate
for K in $(seq 1 "${FOLDS:-5}"); do $RCMACT evaluate runs/fold$K --episodes calibrated; done
stamp select;    $RCMACT select $(seq -f runs/fold%g 1 "${FOLDS:-5}") --link runs/rcm-act --out runs/select.json
for RT in rcmact paper; do
  for SEED in 1000 2000; do
    R=rollouts-$RT-s$SEED
    stamp "rollout $RT seed $SEED"
    $RCMACT simulate rollout runs/rcm-act --runtime $RT --seed $SEED --out $R --workers 2
    $RCMACT evaluate runs/rcm-act --rollouts $R
    $RCMACT failure-classify $R --out $R/failures.json
  done
done
stamp report;    $RCMACT report runs/rcm-act --out report --selection runs/select.json
stamp done
