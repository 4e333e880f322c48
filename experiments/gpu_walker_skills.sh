#!/usr/bin/env bash
# Walker skills on one GPU, as one background job: the A/B of Table 3's values against the
# published code's, then Table 3's schedule to its end with the published values.
#   ab_appendix   zeta 0.01, learning rates 1e-3 (Table 3)
#   ab_zeta       zeta 0.001 (published), learning rates 1e-3
#   ab_published  zeta 0.001, learning rates 1e-4 (published; the presets' defaults)
#   full          `paper_parallel` (10M samples, 500k updates of batch 256) with the published
#                 values, evaluated every EVAL_EVERY iterations at 50 goals per goal space
# The A/B runs get AB_MIN minutes each (compilation included, the same for all three), one after
# the other on the same card; `full` gets what is left of DEADLINE_MIN for the whole job, less a
# minute for its last evaluation and export. Each run's directory lands in OUT as it goes.
#   bash experiments/gpu_walker_skills.sh OUT
# Start it with `setsid ... &` and pack OUT every 30 s (experiments/README.md has the command).
# A CPU check: PRESET=smoke AB_MIN=0.2 DEADLINE_MIN=2 EVAL_EVERY=3 bash experiments/... /tmp/x
set -u
out=${1:?usage: gpu_walker_skills.sh OUT}
ab_min=${AB_MIN:-3}
deadline_min=${DEADLINE_MIN:-27}
preset=${PRESET:-paper_parallel}
eval_every=${EVAL_EVERY:-1000}
mkdir -p "$out"
start=$(date +%s)
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$out/gpu.txt" \
  2>/dev/null || echo "no GPU" > "$out/gpu.txt"
git rev-parse HEAD > "$out/commit.txt" 2>/dev/null

table3_lr="--actor-lr 1e-3 --critic-lr 1e-3 --alpha-lr 1e-3 --reach-lr 1e-3"
pretrain() {  # pretrain NAME BUDGET_MIN ARGS...
  local name=$1 budget=$2; shift 2
  echo "== $(date +%T) $name (budget $budget min): $*"
  python3 -m hsdjax.cli pretrain --robot walker --preset "$preset" --out "$out/$name" \
    --checkpoint-every 0 --eval-every "$eval_every" --time-budget-min "$budget" "$@" \
    > "$out/$name.log" 2>&1
  echo "== $(date +%T) $name exit $?: $(tail -n 1 "$out/$name.log")"
}

pretrain ab_appendix "$ab_min" --env ctrl_cost=0.01 $table3_lr
pretrain ab_zeta "$ab_min" $table3_lr
pretrain ab_published "$ab_min"
left=$(python3 -c "print(round(max(0.5, $deadline_min - ($(date +%s) - $start) / 60 - 1), 2))")
pretrain full "$left"
echo "== $(date +%T) all done"
