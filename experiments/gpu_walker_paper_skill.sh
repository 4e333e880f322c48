#!/usr/bin/env bash
# One ~10-minute GPU call: Walker skill pre-training at Table 3's schedule (`paper_parallel`:
# 10M samples, 500k updates of batch 256, 1024-unit networks), stopped by a time budget if it
# runs long. Its metrics, final per-goal-space evaluation and exported skill come back.
#   bash experiments/gpu_walker_paper_skill.sh OUT_DIR [BUDGET_MIN]
set -u
out=${1:?usage: gpu_walker_paper_skill.sh OUT_DIR [BUDGET_MIN]}
budget=${2:-8.3}
run=${RUN_DIR:-/tmp/walker-paper}
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"
timeout $(python3 -c "print(int($budget * 60 + 60))") python3 -m hsdjax.cli pretrain \
  --robot walker --preset paper_parallel --out "$run" --checkpoint-every 0 --eval-every 1000 \
  --time-budget-min "$budget" > "$out/pretrain.log" 2>&1
echo "exit $?"; tail -n 3 "$out/pretrain.log"
cp "$run"/metrics.jsonl "$run"/config.json "$run"/final_evaluation.json "$out"/ 2>/dev/null
mkdir -p "$out/skill" && cp "$run"/skill/* "$out/skill/" 2>/dev/null
ls -la "$out" "$out/skill"
