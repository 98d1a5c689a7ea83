#!/usr/bin/env bash
# The reproduction's Table I (docs/results.md): the experiment workflow (docs/reproduce.md) on the
# paper's grid, one experiment at a time. Every command at its defaults, which are the recipe:
# 30 simulated demonstrations, the recipe trained on each of the five splits at three seeds, the
# fold with the lowest held-out grasp deviation deployed for 20 trials on three scene sets under
# both runtimes, failure analysis, one record per cell in results/paper/.
# Usage: bash docs/reproduce.sh [SNAKEMAKE OPTIONS]   (ONLY=table1 by default; ONLY=all for the
# whole grid; CORES=N, default all). Finished cells are never recomputed; rerun to continue.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
only=()
[ "${ONLY:-table1}" = all ] || only=(--config "only=${ONLY:-table1}")
snakemake -s workflow/Snakefile --configfile workflow/config/paper.yaml --cores "${CORES:-$(nproc)}" \
    "${only[@]}" "$@"
rcmact report --results results --format markdown --out docs/tables
