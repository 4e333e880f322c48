#!/usr/bin/env bash
# Every GPU measurement of benchmarks/, in priority order, for one call of the device tool:
#   bash benchmarks/gpu_suite.sh OUT_DIR [quick]
# Each script writes its JSON after every row, so a run cut off by the call's time limit keeps
# what it measured. `quick` drops the 1k-environment rows and the Humanoid physics sweep.
set -u
out=${1:?usage: gpu_suite.sh OUT_DIR [quick]}
quick=${2:-}
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"
sizes="1024 4096 16384"; [ "$quick" = quick ] && sizes="4096 16384"
run() { echo "== $*"; python3 "$@" --out "$out" 2>&1; }
run benchmarks/env_throughput.py --robots walker --envs $sizes --name env_throughput_walker_gpu
run benchmarks/env_throughput.py --robots humanoid --envs $sizes --name env_throughput_humanoid_gpu
# One robot per command, 8 programs compiling at once (16 at once did not finish in 200 s).
for robot in walker humanoid; do
  run benchmarks/task_throughput.py --robots "$robot" --envs 4096 --jobs 8 \
    --name "task_throughput_${robot}_gpu"
done
run benchmarks/goal_wall_ball.py --name goal_wall_ball_gpu
run benchmarks/pretrain_throughput.py --runs walker:paper_parallel walker:fast \
  walker:paper_parallel:bfloat16 humanoid:paper_parallel --name pretrain_throughput_gpu
run benchmarks/hsd3_update.py --name hsd3_update_gpu
run benchmarks/profile_hsd3_update.py --name profile_hsd3_update_gpu
run benchmarks/highlevel_throughput.py --seeds 1 3 9 --name highlevel_throughput_walker_gpu
run benchmarks/physics_settings.py --no-fidelity --robots walker --name physics_speed_walker_gpu
[ "$quick" = quick ] || run benchmarks/physics_settings.py --no-fidelity --robots humanoid \
  --variants 0 2 3 6 --name physics_speed_humanoid_gpu
