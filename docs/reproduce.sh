#!/usr/bin/env bash
# The full reproduction (docs/results.md): 30 simulated demonstrations, RCM-ACT with chunk 90
# trained on each of the five splits, the one with the lowest held-out grasp deviation
# selected (the paper's model selection), 20 closed-loop trials.
# The recipe (DART noise in the demos, relative-xy targets, shared image shift read as a move of
# the scene at 0.126 mm per px) is the one docs/results.md arrived at. On other cameras use
# `--shift-scene auto`, which reads the scale from the recordings' camera matrices (0.1263 for
# the simulated ones; docs/policy.md); the paper's plain ACT targets are `--action-mode absolute`.
# Usage: bash docs/reproduce.sh [WORKDIR] (default: repro/). `rcmact demo --preset full` runs the
# same chain up to the first report (without the binary-gripper deployment).
# EPISODES=100 bash docs/reproduce.sh DIR simulates 100 demonstrations instead of the paper's 30
# (docs/results.md, "more scenes"); TRAIN_ARGS adds options to `rcmact train`; FOLDS, JOBS and
# THREADS set how many splits are trained, how many at once, and each one's torch threads.
set -euo pipefail
W=${1:-repro}
RCMACT=${RCMACT:-rcmact}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$W"
cd "$W"
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }
stamp simulate;  $RCMACT simulate demos --episodes "${EPISODES:-30}" --seed 0 --out raw --workers 2 --dart-noise 0.3
stamp ingest;    $RCMACT ingest raw --out ingested --strict
stamp sync;      $RCMACT sync ingested --out synced
stamp calibrate; $RCMACT calibrate synced --out calibrated
# The paper's model selection (Sec. IV-A, docs/evaluation.md): the recipe trained on each of the
# five train/test splits, two trainings at a time with one thread each (JOBS, THREADS), each
# evaluated on its own held-out fold; `rcmact select` links runs/rcm-act to the run with the
# lowest held-out grasp deviation, and that run is deployed. FOLDS=1 trains split 1/5 alone.
JOBS=${JOBS:-2}
THREADS=${THREADS:-$(( $(nproc) / JOBS > 0 ? $(nproc) / JOBS : 1 ))}
stamp "train folds 1-${FOLDS:-5} ($JOBS at a time)"
mkdir -p runs
seq 1 "${FOLDS:-5}" | xargs -P "$JOBS" -I{} sh -c "$RCMACT train calibrated --out runs/fold{} \
    --chunk 90 --split {}/5 --steps 3500 --action-mode relative-xy --image-shift 3 --shift-scene 0.126 \
    --threads $THREADS ${TRAIN_ARGS:-} > runs/fold{}.train.log 2>&1 || { tail -3 runs/fold{}.train.log; exit 255; }"
stamp evaluate
for K in $(seq 1 "${FOLDS:-5}"); do $RCMACT evaluate runs/fold$K --episodes calibrated; done
stamp select;    $RCMACT select runs/fold[1-5] --link runs/rcm-act --out runs/select.json
stamp rollout;   $RCMACT simulate rollout runs/rcm-act --trials 20 --out rollouts --workers 2
stamp score;     $RCMACT evaluate runs/rcm-act --rollouts rollouts
stamp failures;  $RCMACT failure-classify rollouts --out rollouts/failures.json
# The same policy deployed with a binary gripper (early close, armed release) and ACT-style
# ensembling over every covering chunk: scored as a second run directory holding the same
# checkpoints, so the report shows both rows (docs/results.md).
BINARY="--gripper binary --close-above 0.15 --open-below 0.5 --weighting act --buffer-n 15"
for SEED in 1000 2000; do  # 2000: 20 fresh scenes, a check on the settings chosen on seed 1000
  R=runs/rcm-act-binary; [ "$SEED" = 1000 ] || R=runs/rcm-act-binary-s$SEED
  stamp "rollout-binary seed $SEED"
  $RCMACT simulate rollout runs/rcm-act --trials 20 --seed $SEED --out rollouts-binary-s$SEED --workers 2 $BINARY
  mkdir -p $R
  cp -r runs/rcm-act/config.json runs/rcm-act/checkpoints $R/
  $RCMACT evaluate $R --episodes calibrated
  $RCMACT evaluate $R --rollouts rollouts-binary-s$SEED
  $RCMACT failure-classify rollouts-binary-s$SEED --out rollouts-binary-s$SEED/failures.json
done
stamp report;    $RCMACT report runs/rcm-act runs/rcm-act-binary runs/rcm-act-binary-s2000 --out report \
                   --selection runs/select.json
stamp done
