"""Control steps per second of every benchmark task relative to the floor-only environment.

    python benchmarks/task_throughput.py                          # GPU: 1k, 4k, 16k envs
    python benchmarks/task_throughput.py --robots walker --envs 4096 --tasks hurdles stairs
    python benchmarks/task_throughput.py --envs 4096 --jobs 8     # compile 8 programs at once

For each robot and batch size, `--steps` control steps of random actions in [-1, 1] run inside
one `lax.scan`, as the training loops run them (with their cached-reset refresh), for
the floor-only pre-training environment ("pretrain", the reference) and for each task, in the
same run on the same card. The target of the tasks issue is every task at >= 70% of the
floor-only throughput at 4,096 environments. Compile time is reported separately.

Compiling 16 programs one after another takes longer than a device call may run (a Humanoid
program takes about a minute to compile for a GPU), so `--jobs K` compiles in K worker processes
at once. Timing waits until every worker has compiled (a barrier: compiling processes compete
for the host CPU that launches the GPU's kernels, which skewed a first run by up to 1.8x), then
the workers take turns: each holds an exclusive file lock while it times. With more programs
than `--jobs`, later batches start compiling while the first still times, so give `--jobs` at
least the number of programs (16 for both robots at one batch size). Compiling does not scale
with the host's cores (16 programs at once compile far slower than 4), so within a 10-minute
call time one robot at one batch size (8 programs, `--jobs 8`) per command.
"""

from __future__ import annotations

import argparse
import copy
import fcntl
import json
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
from mujoco import mjx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, time_runs, write_rows  # noqa: E402

from hsdjax import envs  # noqa: E402
from hsdjax.envs import physics  # noqa: E402


def with_model(env, mj_model):
    """The same environment on another MuJoCo model with the same ids (the model fields and the
    data template that MJX sizes its contacts from)."""
    other = copy.copy(env)
    other.mj_model = mj_model
    other.model = mjx.put_model(mj_model, impl="jax")
    other._template = mjx.make_data(other.model, impl="jax")
    return other


def without_cap(env):
    """The same environment with the XML's contact cap lifted."""
    if physics.contact_cap(env.mj_model) is None:
        return env
    return with_model(env, physics.without_contact_cap(env.mj_model))


def rollout(env, n: int, steps: int, refresh_period: int = 8):
    nu = env.spec.action_size
    refresh_count = envs.refresh_count(n)

    @jax.jit
    def run(states, key):
        def body(carry, t):
            states, key = carry
            key, k_act, k_reset = jax.random.split(key, 3)
            actions = jax.random.uniform(k_act, (n, nu), minval=-1.0, maxval=1.0)
            states = jax.vmap(env.step)(states, actions)
            states = envs.maybe_refresh_initial_states(
                env, states, k_reset, t, refresh_period, refresh_count
            )
            return (states, key), (states.reset.sum(), states.reward.sum())

        (states, _), (resets, rewards) = jax.lax.scan(body, (states, key), jnp.arange(steps))
        return resets.sum(), rewards.sum()

    return run


def compiled_rollout(env, n: int, steps: int):
    """(compiled `rollout`, its arguments: `n` reset states and a key, seconds taken: the reset's
    compile and run and the rollout's compile)."""
    t0 = time.perf_counter()
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    args = (jax.block_until_ready(states), jax.random.PRNGKey(1))
    compiled = rollout(env, n, steps).lower(*args).compile()
    return compiled, args, time.perf_counter() - t0


def barrier_name(robot: str, task: str, n: int) -> str:
    """One worker's file in the barrier directory: its task with the uncapped suffix kept (a
    capped and an uncapped worker of one task are two workers) and made a plain file name."""
    return f"{robot}-{task}-{n}".replace("/", "_")


def wait_for_all(barrier: str, me: str, count: int, timeout_s: float = 900.0) -> None:
    """Marks this worker compiled and waits until `count` workers are."""
    Path(barrier, me).touch()
    deadline = time.time() + timeout_s
    while len(list(Path(barrier).iterdir())) < count and time.time() < deadline:
        time.sleep(0.5)


def bench(robot: str, task: str, n: int, steps: int, repeats: int, lock: str | None = None,
          barrier: tuple[str, int] | None = None):  # fmt: skip
    me = barrier_name(robot, task, n)
    capped = not task.endswith(UNCAPPED)
    task = task.removesuffix(UNCAPPED)
    env = envs.make(robot, task)
    env = env if capped else without_cap(env)
    compiled, args, compile_s = compiled_rollout(env, n, steps)
    if barrier is not None:
        wait_for_all(barrier[0], me, barrier[1])
    with open(lock or "/dev/null", "a") as f:
        if lock:
            fcntl.flock(f, fcntl.LOCK_EX)  # our turn on the card
        run_s, (resets, rewards) = time_runs(compiled, args, repeats)
    return {
        "robot": robot, "task": task, "envs": n, "steps_per_call": steps,
        "contact_cap": capped, "candidate_contacts": int(env._template._impl.ncon),
        "geoms": int(env.mj_model.ngeom), "compile_s": round(compile_s, 2),
        "steps_per_s": round(n * steps / run_s, 1),
        "resets_per_step": round(float(resets) / steps, 2),
        "reward_per_step": round(float(rewards) / (n * steps), 4),
    }  # fmt: skip


UNCAPPED = "/uncapped"  # a task name with this suffix runs without the contact cap


def worker(spec: str, steps: int, repeats: int, lock: str, barrier: str, count: int) -> None:
    robot, task, n = spec.split(":")
    try:
        row = bench(robot, task, int(n), steps, repeats, lock, (barrier, count))
    finally:
        Path(barrier, barrier_name(robot, task, int(n))).touch()  # a failed worker blocks none
    print(json.dumps(row), flush=True)


def main(argv=None) -> None:
    gpu = jax.devices()[0].platform == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robots", nargs="+", default=list(envs.ROBOTS), choices=envs.ROBOTS)
    p.add_argument("--tasks", nargs="+", default=list(envs.BENCHMARK_TASKS),
                   choices=envs.BENCHMARK_TASKS)  # fmt: skip
    p.add_argument("--envs", nargs="+", type=int, default=[1024, 4096, 16384] if gpu else [16])
    p.add_argument("--steps", type=int, default=100 if gpu else 10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--uncapped", nargs="*", default=[], choices=envs.TASKS,
                   help="also time these tasks without the robots' contact cap")  # fmt: skip
    p.add_argument("--jobs", type=int, default=1, help="worker processes compiling at once")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--lock", default=None, help=argparse.SUPPRESS)
    p.add_argument("--barrier", default=None, help=argparse.SUPPRESS)
    p.add_argument("--count", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    p.add_argument("--name", default=None, help="JSON file name (default task_throughput_<dev>)")
    args = p.parse_args(argv)
    if args.worker:
        return worker(args.worker, args.steps, args.repeats, args.lock, args.barrier, args.count)

    tasks = ("pretrain", *args.tasks, *(t + UNCAPPED for t in args.uncapped))
    specs = [(r, t, n) for r in args.robots for n in args.envs for t in tasks]
    facts = device_facts()
    rows: list[dict] = []
    lock = tempfile.NamedTemporaryFile(prefix="task_throughput_", suffix=".lock").name
    barrier = tempfile.mkdtemp(prefix="task_throughput_barrier_")
    # Workers that start together wait for each other; with more specs than jobs, a barrier
    # round is one batch of `jobs` specs.
    rounds = [specs[i : i + args.jobs] for i in range(0, len(specs), args.jobs)]

    def measure(job):
        spec, round_dir, count = job
        if args.jobs == 1:
            return bench(*spec, args.steps, args.repeats)
        cmd = [sys.executable, __file__, "--worker", ":".join(map(str, spec)), "--lock", lock,
               "--barrier", round_dir, "--count", str(count),
               "--steps", str(args.steps), "--repeats", str(args.repeats)]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{spec} failed:\n{out.stderr[-3000:]}", flush=True)
            return None
        return json.loads(out.stdout.strip().splitlines()[-1])

    jobs = []
    for k, batch in enumerate(rounds):
        round_dir = Path(barrier, str(k))
        round_dir.mkdir()
        jobs += [(spec, str(round_dir), len(batch)) for spec in batch]
    path = None
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for row in pool.map(measure, jobs):
            if row is None:
                continue
            rows.append(row)
            same = [r for r in rows if r["robot"] == row["robot"] and r["envs"] == row["envs"]]
            floor = next((r["steps_per_s"] for r in same
                          if r["task"] == "pretrain" and r["contact_cap"]), None)  # fmt: skip
            row["vs_floor_only"] = round(row["steps_per_s"] / floor, 3) if floor else None
            path = write_rows("task_throughput", facts, rows, args)
            share = f"{row['vs_floor_only']:.0%}" if floor else "?"
            name = row["task"] + ("" if row["contact_cap"] else UNCAPPED)
            print(f"{row['robot']:9s} {name:23s} {row['envs']:6d} envs "
                  f"{row['steps_per_s']:>11,.0f}/s ({share} of floor-only)  "
                  f"compile {row['compile_s']:.0f} s", flush=True)  # fmt: skip
    shutil.rmtree(barrier, ignore_errors=True)
    Path(lock).unlink(missing_ok=True)
    print("wrote", path if path else "nothing: every row failed")


if __name__ == "__main__":
    main()
