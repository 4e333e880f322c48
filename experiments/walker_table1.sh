#!/usr/bin/env bash
# The Walker study of Table 1: skills (Table 3), every method on every task (Table 5, appendix E),
# with the paper's 9 seeds unless SEEDS says otherwise, then curves and the table. Stopped runs
# continue from where they were when started again (with the same SEEDS).
#   bash experiments/walker_table1.sh runs/walker-table1 [SEEDS]
set -euo pipefail
out=${1:?usage: walker_table1.sh OUT_DIR [SEEDS]}
hsdjax pipeline --robot walker --preset paper ${2:+--seeds "$2"} --out "$out"
