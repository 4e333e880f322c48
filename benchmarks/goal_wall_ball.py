"""GoalWall with our ball contacts against the published ones: control steps/s, same process.

    python benchmarks/goal_wall_ball.py --envs 64                  # CPU
    python benchmarks/goal_wall_ball.py --envs 4096 --out OUT      # GPU

The published ball has condim 6 and priority 1, so all its contacts (robot geoms, floor, wall)
get 6 dimensions; ours keeps condim 6 for the ball-floor pair only (`hsdjax/envs/tasks/
goal_wall.py`). Both environments are the same task code on the two models
(`goal_wall.scene_model`); each runs `--steps` control steps of random actions per compiled call
(the cached-reset refresh included, as `task_throughput.py` runs them), and the calls of the two
alternate `--repeats` times after compilation, so that both see the same machine load.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, write_rows  # noqa: E402
from task_throughput import compiled_rollout, with_model  # noqa: E402

from hsdjax import envs  # noqa: E402
from hsdjax.envs.tasks.goal_wall import scene_model  # noqa: E402


def bench(robot: str, n: int, steps: int, repeats: int) -> list[dict]:
    env = envs.make(robot, "goal_wall")
    variants = {"ours": env, "published": with_model(env, scene_model(env, 6))}
    programs = {}
    for name, e in variants.items():
        compiled, args, compile_s = compiled_rollout(e, n, steps)
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))  # the first call, counted with the compile
        programs[name] = (compiled, args, compile_s + time.perf_counter() - t0, [])
    for _ in range(repeats):
        for compiled, args, _, times in programs.values():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times.append(time.perf_counter() - t0)
    rows = []
    for name, (_, _, compile_s, times) in programs.items():
        e = variants[name]
        rows.append({
            "robot": robot, "ball_contacts": name, "envs": n, "steps_per_call": steps,
            "repeats": repeats, "candidate_contacts": int(e._template._impl.ncon),
            "constraint_rows": int(e._template._impl.efc_J.shape[0]),
            "compile_s": round(compile_s, 1),
            "steps_per_s": round(n * steps / statistics.median(times), 1),
        })  # fmt: skip
    rows[0]["vs_published"] = round(rows[0]["steps_per_s"] / rows[1]["steps_per_s"], 3)
    return rows


def main(argv=None) -> None:
    gpu = jax.default_backend() == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robots", nargs="+", default=list(envs.ROBOTS), choices=envs.ROBOTS)
    p.add_argument("--envs", type=int, default=4096 if gpu else 64)
    p.add_argument("--steps", type=int, default=50 if gpu else 20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None)
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)
    facts, rows = device_facts(), []
    for robot in args.robots:
        for row in bench(robot, args.envs, args.steps, args.repeats):
            print(row, flush=True)
            rows.append(row)
        path = write_rows("goal_wall_ball", facts, rows, args)
    print("wrote", path)


if __name__ == "__main__":
    main()
