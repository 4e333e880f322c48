#!/usr/bin/env bash
# One ~10-minute GPU call: the pre-training loop's speed at Table 3's schedule, a 3.5-minute `fast`
# Walker pre-training run (curves, per-goal-space success, the skill), then high-level training
# throughput with 1, 3 and 9 vmapped HSD-3 seeds using that skill.
#   bash experiments/gpu_walker_evidence.sh OUT_DIR
# Each stage has its own time limit, so a slow stage cannot take the others' results with it.
set -u
out=${1:?usage: gpu_walker_evidence.sh OUT_DIR}
run=${RUN_DIR:-/tmp/walker-fast}
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
echo "== pre-training throughput (paper_parallel)"
timeout 100 python3 benchmarks/pretrain_throughput.py --runs walker:paper_parallel \
  --iterations 40 --out "$out" --name pretrain_throughput_walker_gpu 2>&1 | grep -v Warning
echo "== fast pre-training, 3.5 minutes"
timeout 300 python3 -m hsdjax.cli pretrain --robot walker --preset fast --out "$run" \
  --checkpoint-every 0 --eval-every 200 --time-budget-min 3.5 > "$run.log" 2>&1
tail -n 4 "$run.log"
# 7 files in all come back (the device tool returns at most 8): the run's records and its skill.
cp "$run"/metrics.jsonl "$run"/config.json "$run"/final_evaluation.json "$out"/ 2>/dev/null
mkdir -p "$out/skill" && cp "$run"/skill/* "$out/skill/" 2>/dev/null
echo "== high-level throughput (1, 3, 9 seeds)"
timeout 150 python3 benchmarks/highlevel_throughput.py --skill "$run/skill" --iterations 50 \
  --out "$out" --name highlevel_throughput_walker_gpu 2>&1 | grep -v Warning
ls -la "$out"
