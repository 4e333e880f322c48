"""Control steps per second: raw MJX physics vs. the pre-training environment, same model.

    python benchmarks/env_throughput.py                  # GPU: 1k, 4k, 16k envs; CPU: 16, 64
    python benchmarks/env_throughput.py --envs 4096 --robots walker

For each robot and batch size, three rollouts of random actions in [-1, 1] run inside one
`lax.scan` of `--steps` control steps, from the same initial states:
- raw: `substeps` x `mjx.step` per control step, nothing else (the physics floor);
- env: `PretrainEnv.step` (physics, contact forces, features, goals, rewards, auto-reset);
- env+refresh: env plus the training loops' cached-reset refresh
  (`maybe_refresh_initial_states`: fresh resets for N/2 environments every 8 steps,
  `--refresh-period`, and whenever N/2 caches are used).
Compile time is reported separately; run time is the median of `--repeats` calls.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, time_compiled, write_rows  # noqa: E402

from hsdjax import envs  # noqa: E402
from hsdjax.envs import physics  # noqa: E402


def make_rollouts(env, n: int, steps: int, refresh_count: int, refresh_period: int):
    nu = env.spec.action_size

    def actions(key):
        return jax.random.uniform(key, (n, nu), minval=-1.0, maxval=1.0)

    def raw_step(data, action):
        return physics.physics_substeps(env.model, data, action, env.substeps)[0]

    @jax.jit
    def raw(data, key):
        def body(carry, _):
            data, key = carry
            key, k = jax.random.split(key)
            return (jax.vmap(raw_step)(data, actions(k)), key), None

        (data, _), _ = jax.lax.scan(body, (data, key), None, length=steps)
        return data.qpos

    def env_rollout(refresh: bool):
        @jax.jit
        def run(states, key):
            def body(carry, t):
                states, key = carry
                key, k_act, k_reset = jax.random.split(key, 3)
                states = jax.vmap(env.step)(states, actions(k_act))
                if refresh:
                    states = envs.maybe_refresh_initial_states(
                        env, states, k_reset, t, refresh_period, refresh_count
                    )
                return (states, key), states.reset.sum()

            (states, _), resets = jax.lax.scan(body, (states, key), jnp.arange(steps))
            return states.reward, resets.sum()

        return run

    return raw, env_rollout(False), env_rollout(True)


def bench(robot: str, n: int, steps: int, repeats: int, refresh_period: int) -> dict:
    env = envs.make(robot, "pretrain")
    refresh_count = envs.refresh_count(n)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    key = jax.random.PRNGKey(1)
    raw, env_run, env_refresh = make_rollouts(env, n, steps, refresh_count, refresh_period)
    row = {"robot": robot, "envs": n, "steps_per_call": steps, "refresh_count": refresh_count,
           "refresh_period": refresh_period}  # fmt: skip
    for name, fn, arg in [
        ("raw", raw, states.data),
        ("env", env_run, states),
        ("env_refresh", env_refresh, states),
    ]:
        compile_s, run_s, out = time_compiled(fn, (arg, key), repeats)
        row[f"{name}_compile_s"] = round(compile_s, 2)
        row[f"{name}_steps_per_s"] = round(n * steps / run_s, 1)
        if name != "raw":
            row[f"{name}_resets_per_step"] = round(float(out[1]) / steps, 2)
    row["env_vs_raw"] = round(row["env_steps_per_s"] / row["raw_steps_per_s"], 3)
    row["env_refresh_vs_raw"] = round(row["env_refresh_steps_per_s"] / row["raw_steps_per_s"], 3)
    print(
        f"{robot:9s} {n:6d} envs  raw {row['raw_steps_per_s']:>11,.0f}/s  "
        f"env {row['env_steps_per_s']:>11,.0f}/s ({row['env_vs_raw']:.0%})  "
        f"env+refresh {row['env_refresh_steps_per_s']:>11,.0f}/s ({row['env_refresh_vs_raw']:.0%})",
        flush=True,
    )
    return row


def main(argv=None) -> None:
    gpu = jax.devices()[0].platform == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robots", nargs="+", default=list(envs.ROBOTS), choices=envs.ROBOTS)
    p.add_argument("--envs", nargs="+", type=int, default=[1024, 4096, 16384] if gpu else [16, 64])
    p.add_argument("--steps", type=int, default=100 if gpu else 10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--refresh-period", type=int, default=8)
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    p.add_argument("--name", default=None, help="JSON file name (default env_throughput_<dev>)")
    args = p.parse_args(argv)
    facts = device_facts()
    rows = []
    for robot in args.robots:
        for n in args.envs:
            rows.append(bench(robot, n, args.steps, args.repeats, args.refresh_period))
            path = write_rows("env_throughput", facts, rows, args)
    print("wrote", path)


if __name__ == "__main__":
    main()
