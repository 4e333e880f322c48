#!/usr/bin/env bash
# GPU measurements of the open issues as one background job, so that one machine start serves
# the whole device session (a start that fails costs minutes of the session's 30).
# The same device command serves every call (after the usual pip/PYTHONPATH line): it starts the
# job unless this machine already runs it, then packs what the job has written every 30 s, so a
# call cut short by its time limit still brings back the latest complete tarball; chain calls
# within the 30 s the machine stays warm:
#   [ -f /tmp/open_work.log ] || (setsid bash experiments/gpu_open_work.sh /tmp/open_work \
#     > /tmp/open_work.log 2>&1 &); while sleep 30; do tar czf $OUT/t.tgz -C /tmp \
#     --exclude=checkpoints --exclude=skill open_work open_work.log && \
#     mv $OUT/t.tgz $OUT/open_work.tgz; grep -q "all done" /tmp/open_work.log && break; done
# (a call returns files of 16 MiB at most: skills' weights travel apart, experiments/README.md)
# Steps, each written to OUT_DIR as soon as it is measured (a job cut off keeps what it has):
#   skill: Walker pre-training at Table 3's schedule (`paper_parallel`, projected 12 minutes on an
#      H100, never run to its end), stopped after SKILL_MIN (default 14) minutes (skill_run/; its
#      exported skill/ comes back in the tarball, its checkpoints do not).
#   study: HSD-3 against SAC on Walker Hurdles, Stairs and PoleBalance, 3 seeds each, STUDY_MIN
#      (default 7) minutes per run, all six at once (study/), with SKILLS, else the skill of
#      `skill` if it ran, else the committed CPU skill; 7-minute runs reached 32k-96k samples per
#      seed and about 9.5 minutes with compilation and the report.
#   retime: the tasks at 4,096 environments (RETIME_ENVS) for RETIME_ROBOTS (default humanoid,
#      whose 4,096 row predates the current task code), ~5 min.
#   rows: every task against floor-only at 1,024 and 16,384 environments (ENVS), one robot at
#      one batch size per command (8 programs compiling at once: 16 did not finish in 200 s),
#      ~2-4.5 min per row (bench/).
#   highlevel: high-level samples/s with 1, 3 and 9 vmapped seeds at Table 5's one update per
#      sample, and 9 seeds at a quarter of that (bench/), ~5 min.
# PARTS picks and orders them (default "skill study retime"), e.g. PARTS="rows highlevel" to
# repeat those measurements on another card.
# Environment variables shrink it for a check on a CPU, e.g. STUDY_MIN=1 SKILL_MIN=1
# SKILL_PRESET=smoke TRAIN_PRESET=smoke TRAIN_ARGS="--eval-every 3"
# HL_ARGS="--preset smoke --iterations 2 --skill-hidden 32" ROBOTS=walker RETIME_ROBOTS=walker
# ENVS=8 RETIME_ENVS=8 TASK_ARGS="--tasks hurdles --jobs 2 --steps 4 --repeats 1".
set -u
out=${1:?usage: gpu_open_work.sh OUT_DIR}
mkdir -p "$out/bench"
step() { echo "== $(date +%T) $*"; "$@"; local rc=$?; echo "== $(date +%T) exit $rc"; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"

task_rows() {  # task_rows ROBOTS ENVS...
  local robots=$1; shift
  for envs in "$@"; do
    for robot in $robots; do
      step python3 benchmarks/task_throughput.py --robots "$robot" --envs "$envs" \
        ${TASK_ARGS:---jobs 8 --steps 50 --repeats 2} --out "$out/bench" \
        --name "task_throughput_${robot}_gpu_${envs}"
    done
  done
}
skill() {
  # --eval-every 0: only the final evaluation (8 goals per goal space), so the budget goes to
  # the schedule's updates; a budget that stops the run still evaluates and exports.
  step python3 -m hsdjax.cli pretrain --robot walker --preset "${SKILL_PRESET:-paper_parallel}" \
    --out "$out/skill_run" --checkpoint-every 0 --eval-every 0 \
    --time-budget-min "${SKILL_MIN:-14}"
}
study() {
  local skills=${SKILLS:-docs/results/walker_cpu_skill}
  [ -z "${SKILLS:-}" ] && [ -f "$out/skill_run/skill/skill.json" ] && skills=$out/skill_run
  SKILLS=$skills TRAIN_ARGS=${TRAIN_ARGS:-"--eval-every 250"} \
    step bash experiments/gpu_walker_short_study.sh "$out/study" "${STUDY_MIN:-7}"
}
hl() {
  step python3 benchmarks/highlevel_throughput.py ${HL_ARGS:---iterations 40} \
    --out "$out/bench" "$@"
}
highlevel() {
  hl --seeds 1 3 9 --name highlevel_throughput_walker_gpu_factorized
  hl --seeds 9 --updates-per-iter 16 --name highlevel_throughput_walker_gpu_quarter_updates
}

rows() { task_rows "${ROBOTS:-walker humanoid}" ${ENVS:-1024 16384}; }
retime() { task_rows "${RETIME_ROBOTS:-humanoid}" ${RETIME_ENVS:-4096}; }
for part in ${PARTS:-skill study retime}; do "$part"; done
echo "== $(date +%T) all done"
