#!/usr/bin/env bash
# Appendix F.2: a skill pre-trained on the single goal space of all features (256-unit networks,
# as F.2 says) against the multi-task skill of all 31 goal spaces, each used by SD (the full goal
# space) on the Walker tasks; the report puts both skills' rows side by side (Figure 7).
#   bash experiments/f2_single_vs_multi.sh OUT            # GPU: PRESET=paper_parallel, parallel
# Variables: PRETRAIN_PRESET (default paper_parallel), TRAIN_PRESET (parallel), TASKS (hurdles
# stairs goal_wall), SEEDS (3), PRETRAIN_MIN / TRAIN_MIN (time budgets per run, 0 = none),
# MULTI=DIR to reuse a trained multi-task skill (e.g. the shipped one: hsdjax/_skills/walker).
# A CPU check: PRETRAIN_PRESET=smoke TRAIN_PRESET=smoke TASKS=hurdles SEEDS=1 bash ... /tmp/f2
set -eu
hsdjax=${HSDJAX:-"python3 -m hsdjax.cli"}
out=${1:?usage: f2_single_vs_multi.sh OUT}
pre=${PRETRAIN_PRESET:-paper_parallel}
mkdir -p "$out"
full=30  # the Walker's goal space of all five primitives (height+x+pitch+left_foot+right_foot)
pretrain() {  # pretrain NAME ARGS...
  local name=$1; shift
  [ -f "$out/$name/skill/skill.json" ] && return 0
  rm -rf "$out/$name"
  $hsdjax pretrain --robot walker --preset "$pre" --out "$out/$name" --checkpoint-every 0 \
    --time-budget-min "${PRETRAIN_MIN:-0}" "$@" > "$out/$name.log" 2>&1
}
pretrain single --env "subsets=($full,)" --hidden 256
multi=${MULTI:-$out/multi}
[ -n "${MULTI:-}" ] || pretrain multi
for task in ${TASKS:-hurdles stairs goal_wall}; do
  for skill in single multi; do
    dir=$out/sd-$task-$skill
    [ -f "$dir/final_evaluation.json" ] && continue
    rm -rf "$dir"
    src=$out/single; [ "$skill" = multi ] && src=$multi
    $hsdjax train --robot walker --task "$task" --method sd --skills "$src" \
      --seeds "${SEEDS:-3}" --preset "${TRAIN_PRESET:-parallel}" --out "$dir" \
      --time-budget-min "${TRAIN_MIN:-0}" ${TRAIN_ARGS:-} > "$dir.log" 2>&1
  done
done
$hsdjax report "$out"/sd-* --out "$out/report" --by-skill --equal-samples
