"""What the robots' MJX contact cap (`max_contact_points` in assets/*.xml) saves, and what it risks.

    python benchmarks/contact_cap.py                                  # both robots, every task
    python benchmarks/contact_cap.py --robots walker --tasks stairs gaps --envs 64

MJX computes every candidate contact of every geom pair in every physics step, and the constraint
solver gets rows for all of them, touching or not; an obstacle pool multiplies the candidates
(a Walker on Stairs has 84, on the floor 14). The cap keeps the deepest `max_contact_points` per
condim. It changes nothing as long as no more contacts than that are active (distance < 0) at
once, so for each robot and task this measures, with the cap removed:
  - candidate contacts with and without the cap,
  - active contacts during `--steps` control steps of random actions in `--envs` environments
    (episodes reset as in training, falls included): the most at once, the 99.9th percentile,
    the mean,
  - control steps/s with and without the cap (the rollout of task_throughput.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, time_runs, write_rows  # noqa: E402
from task_throughput import rollout, without_cap  # noqa: E402

from hsdjax import envs  # noqa: E402
from hsdjax.envs import physics  # noqa: E402


def active_contacts(env, n: int, steps: int) -> np.ndarray:
    """Active contacts per environment after each of `steps` random-action control steps."""
    nu = env.spec.action_size

    @jax.jit
    def run(states, key):
        def body(s, k):
            k_act, k_reset = jax.random.split(k)
            a = jax.random.uniform(k_act, (n, nu), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            s = envs.refresh_initial_states(env, s, k_reset, n)  # every reset fresh
            return s, jnp.sum(s.data._impl.contact.dist < 0, axis=-1)

        return jax.lax.scan(body, states, jax.random.split(key, steps))[1]

    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    return np.asarray(run(states, jax.random.PRNGKey(1))).ravel()


def speed(env, n: int, steps: int, repeats: int) -> float:
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    args = (jax.block_until_ready(states), jax.random.PRNGKey(1))
    run_s, _ = time_runs(rollout(env, n, steps).lower(*args).compile(), args, repeats)
    return n * steps / run_s


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robots", nargs="+", default=list(envs.ROBOTS), choices=envs.ROBOTS)
    p.add_argument("--tasks", nargs="+", default=list(envs.TASKS), choices=envs.TASKS)
    p.add_argument("--envs", type=int, default=128, help="environments (contacts and speed)")
    p.add_argument("--steps", type=int, default=300, help="control steps counted for contacts")
    p.add_argument("--speed-steps", type=int, default=10, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-speed", action="store_true", help="count contacts only")
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    p.add_argument("--name", default=None, help="JSON file name (default contact_cap_<dev>)")
    args = p.parse_args(argv)
    facts, rows = device_facts(), []
    for robot in args.robots:
        for task in args.tasks:
            env = envs.make(robot, task)
            free = without_cap(env)
            active = active_contacts(free, args.envs, args.steps)
            row = {
                "robot": robot, "task": task, "envs": args.envs, "steps": args.steps,
                "cap": physics.contact_cap(env.mj_model),
                "candidates_capped": int(env._template._impl.ncon),
                "candidates_uncapped": int(free._template._impl.ncon),
                "active_max": int(active.max()),
                "active_p999": float(np.percentile(active, 99.9)),
                "active_mean": round(float(active.mean()), 3),
            }  # fmt: skip
            if not args.no_speed:
                capped = speed(env, args.envs, args.speed_steps, args.repeats)
                uncapped = speed(free, args.envs, args.speed_steps, args.repeats)
                row.update(steps_per_s_capped=round(capped, 1),
                           steps_per_s_uncapped=round(uncapped, 1),
                           speedup=round(capped / uncapped, 3))  # fmt: skip
            rows.append(row)
            path = write_rows("contact_cap", facts, rows, args)
            print({k: v for k, v in row.items() if k not in ("envs", "steps")}, flush=True)
    print("wrote", path)


if __name__ == "__main__":
    main()
