#!/usr/bin/env bash
# The Walker study of Table 1: skills (Table 3), every method on every task (Table 5, appendix E),
# then curves and the table. Stopped runs continue from where they were when started again.
#   bash experiments/walker_table1.sh runs/walker-table1 [SEEDS]
set -euo pipefail
out=${1:?usage: walker_table1.sh OUT_DIR [SEEDS]}
seeds=${2:-3}
hsdjax pipeline --robot walker --preset paper --seeds "$seeds" --out "$out"
