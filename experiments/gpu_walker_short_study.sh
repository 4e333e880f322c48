#!/usr/bin/env bash
# A short Walker study for one GPU session: skills, then HSD-3 and SAC on Hurdles, Stairs and
# PoleBalance with 3 vmapped seeds each, all six runs at once (one process per task and method:
# their compilations overlap on the host's cores and their kernels share the GPU), then the report.
#   setsid bash experiments/gpu_walker_short_study.sh OUT_DIR [TRAIN_MIN] > OUT_DIR.log 2>&1 &
# TRAIN_MIN (default 12) is each run's wall-clock budget, compilation included; a stopped run
# continues with `hsdjax train ... --resume`. Skills come from SKILLS=DIR if given (the committed
# CPU skill: SKILLS=docs/results/walker_cpu_skill, no pre-training call needed), else from a
# PRETRAIN_PRESET (default fast) run of PRETRAIN_MIN (default 5) minutes. TRAIN_PRESET (default
# parallel) and TASKS can be changed, e.g. PRETRAIN_PRESET=smoke TRAIN_PRESET=smoke on a CPU, and
# TRAIN_ARGS is added to every `hsdjax train`, e.g. TRAIN_ARGS="--eval-every 250" for runs too
# short to reach the preset's first evaluation.
set -u
hsdjax=${HSDJAX:-"python3 -m hsdjax.cli"}  # the GPU image runs from a checkout, not installed
out=${1:?usage: gpu_walker_short_study.sh OUT_DIR [TRAIN_MIN]}
train_min=${2:-12}
tasks=${TASKS:-"hurdles stairs pole_balance"}
mkdir -p "$out"
skills=${SKILLS:-}
if [ -z "$skills" ]; then
  skills="$out/skills"
  if [ ! -f "$skills/skill/skill.json" ]; then
    echo "== pre-training skills (${PRETRAIN_PRESET:-fast}, ${PRETRAIN_MIN:-5} min)"
    rm -rf "$skills"  # an unfinished earlier attempt: start over
    $hsdjax pretrain --robot walker --preset "${PRETRAIN_PRESET:-fast}" --out "$skills" \
      --checkpoint-every 0 --time-budget-min "${PRETRAIN_MIN:-5}" > "$out/pretrain.log" 2>&1 \
      || { tail -n 20 "$out/pretrain.log"; exit 1; }
  fi
fi
echo "== training, ${train_min} min per run: $tasks x {hsd3, sac}"
pids=()
for task in $tasks; do
  for method in hsd3 sac; do
    run="$out/$task-$method"
    # Resume from a checkpoint; a run stopped before its first one starts over (a new run
    # refuses a directory that holds one).
    resume=()
    if ls "$run/checkpoints" 2>/dev/null | grep -qx '[0-9]*'; then resume=(--resume); else rm -rf "$run"; fi
    skill=(); [ "$method" = hsd3 ] && skill=(--skills "$skills")
    $hsdjax train --robot walker --task "$task" --method "$method" "${skill[@]}" --seeds 3 \
      --preset "${TRAIN_PRESET:-parallel}" --time-budget-min "$train_min" --out "$run" \
      ${TRAIN_ARGS:-} "${resume[@]}" > "$out/$task-$method.log" 2>&1 &
    pids+=($!)
  done
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
for log in "$out"/*-hsd3.log "$out"/*-sac.log; do echo "-- $log"; tail -n 2 "$log"; done
$hsdjax report "$out"/*-hsd3 "$out"/*-sac --out "$out/report" || status=1
# The time budgets stop the methods at different samples: each task at the samples all reached.
$hsdjax report "$out"/*-hsd3 "$out"/*-sac --out "$out/report_equal_samples" --equal-samples \
  > /dev/null || status=1
exit $status
