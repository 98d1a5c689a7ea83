#!/usr/bin/env bash
# The full reproduction (docs/results.md): 30 simulated demonstrations, RCM-ACT with chunk 90
# on split 1/5, offline evaluation on the held-out episodes, 20 closed-loop trials.
# The recipe (DART noise in the demos, relative-xy targets, shared image shift) is the one
# docs/results.md arrived at; the paper's plain ACT targets are `--action-mode absolute`.
# Usage: bash docs/reproduce.sh [WORKDIR] (default: repro/). `rcmact demo --preset full` runs the
# same chain up to the first report (without the binary-gripper deployment).
set -euo pipefail
W=${1:-repro}
RCMACT=${RCMACT:-rcmact}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$W"
cd "$W"
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
stamp simulate;  $RCMACT simulate demos --episodes 30 --seed 0 --out raw --workers 2 --dart-noise 0.3
stamp ingest;    $RCMACT ingest raw --out ingested --strict
stamp sync;      $RCMACT sync ingested --out synced
stamp calibrate; $RCMACT calibrate synced --out calibrated
stamp train;     $RCMACT train calibrated --out runs/rcm-act --chunk 90 --split 1/5 --steps 3500 \
                   --action-mode relative-xy --image-shift 3 ${TRAIN_ARGS:-}
stamp evaluate;  $RCMACT evaluate runs/rcm-act --episodes calibrated
stamp rollout;   $RCMACT simulate rollout runs/rcm-act --trials 20 --out rollouts --workers 2
stamp score;     $RCMACT evaluate runs/rcm-act --rollouts rollouts
stamp failures;  $RCMACT failure-classify rollouts --out rollouts/failures.json
# The same policy deployed with a binary gripper (early close, armed release) and ACT-style
# ensembling over every covering chunk: scored as a second run directory holding the same
# checkpoints, so the report shows both rows (docs/results.md).
stamp rollout-binary
$RCMACT simulate rollout runs/rcm-act --trials 20 --out rollouts-binary --workers 2 \
  --gripper binary --close-above 0.15 --open-below 0.5 --weighting act --buffer-n 15
mkdir -p runs/rcm-act-binary
cp -r runs/rcm-act/config.json runs/rcm-act/checkpoints runs/rcm-act-binary/
$RCMACT evaluate runs/rcm-act-binary --episodes calibrated
$RCMACT evaluate runs/rcm-act-binary --rollouts rollouts-binary
stamp report;    $RCMACT report runs/rcm-act runs/rcm-act-binary --out report
stamp done
