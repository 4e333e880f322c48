#!/usr/bin/env bash
# Walker skills on one GPU, as one background job: Table 3's schedule with the published values,
# then the A/B of Table 3's values against the published code's.
#   full          `paper_parallel` (10M samples, 500k updates of batch 256) with the published
#                 values, evaluated every EVAL_EVERY iterations at 50 goals per goal space, for
#                 at most FULL_MIN minutes
#   ab_appendix   zeta 0.01, learning rates 1e-3 (Table 3)
#   ab_zeta       zeta 0.001 (published), learning rates 1e-3
#   ab_published  zeta 0.001, learning rates 1e-4 (published; the presets' defaults)
#   ab_next_goal  as ab_published, bootstrapping goal switches from the next goal's input
#                 (--bootstrap-goal next, as the published code)
# ARMS picks the A/B arms (default all four; ARMS=none for none).
# STUDY_MIN > 0 then runs HSD-3 against SAC with the `full` skill for that many minutes per run
# (experiments/gpu_walker_short_study.sh, tasks STUDY_TASKS, default hurdles stairs) into OUT/study.
# The A/B runs get AB_MIN minutes each (compilation included, the same for every arm), one after
# the other on the same card, shortened so that all of them end within DEADLINE_MIN of the job's
# start (each run costs about AB_OVERHEAD_MIN more: start-up, last evaluation, export). Each
# run's directory lands in OUT as it goes.
#   bash experiments/gpu_walker_skills.sh OUT
# Start it with `setsid ... &` and pack OUT every 30 s (experiments/README.md has the command).
# A CPU check: PRESET=smoke FULL_MIN=0.2 AB_MIN=0.6 DEADLINE_MIN=4 EVAL_EVERY=3 bash ...
set -u
out=${1:?usage: gpu_walker_skills.sh OUT}
full_min=${FULL_MIN:-13}
ab_min=${AB_MIN:-3}
deadline_min=${DEADLINE_MIN:-28}
overhead_min=${AB_OVERHEAD_MIN:-1.2}
preset=${PRESET:-paper_parallel}
eval_every=${EVAL_EVERY:-1000}
AB_ARGS=${AB_ARGS:-}  # e.g. "--buffer-size 1000000": a smaller final checkpoint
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

[ "$full_min" != 0 ] && pretrain full "$full_min"
arms=${ARMS:-ab_appendix ab_zeta ab_published ab_next_goal}
[ "$arms" = none ] && arms=""
runs=$(echo $arms | wc -w)
[ "$runs" = 0 ] && runs=1
[ "${AB_CONCURRENT:-0}" = 1 ] && runs=1  # all arms share the card for the same wall clock
ab=$(python3 -c "
left = $deadline_min - ($(date +%s) - $start) / 60
print(round(min($ab_min, left / $runs - $overhead_min), 2))")
if [ -z "$arms" ]; then
  :
elif python3 -c "import sys; sys.exit(not $ab >= 0.5)"; then
  amp=""; [ "${AB_CONCURRENT:-0}" = 1 ] && amp="&"
  for arm in $arms; do
    case $arm in
      ab_appendix) extra="--env ctrl_cost=0.01 $table3_lr" ;;
      ab_zeta) extra=$table3_lr ;;
      ab_published) extra="" ;;
      ab_next_goal) extra="--bootstrap-goal next" ;;
      *) echo "unknown arm $arm"; continue ;;
    esac
    eval pretrain "$arm" "$ab" $extra $AB_ARGS "$amp"
  done
  wait
else
  echo "== $(date +%T) no time left for the A/B ($ab min per run)"
fi
study_min=${STUDY_MIN:-0}
if [ "$study_min" != 0 ] && [ -f "$out/full/skill/skill.json" ]; then
  echo "== $(date +%T) study (${study_min} min per run) with the full skill"
  SKILLS="$out/full" TASKS=${STUDY_TASKS:-"hurdles stairs"} \
    TRAIN_ARGS=${TRAIN_ARGS:-"--eval-every 250"} \
    bash experiments/gpu_walker_short_study.sh "$out/study" "$study_min" > "$out/study.log" 2>&1
  echo "== $(date +%T) study exit $?"
fi
echo "== $(date +%T) all done"
