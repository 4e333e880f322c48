"""How many resets start from an initial state that an earlier reset already used.

An environment resets to its cached initial state (`State.init_data`) and marks the cache used;
`envs.maybe_refresh_initial_states` replaces used caches with fresh states. A reset that finds
its cache still marked used repeats a start state. This script counts those resets in
random-action rollouts (the pre-training warm-up, where episodes are shortest) under the
trainers' schedule (`refresh_count(N)` = N/2 every `period` steps and as soon as N/2 are used)
and under fixed schedules of N/k every `period` steps for comparison (e.g. the earlier N/4 and
N/8).

    python benchmarks/reset_reuse.py                        # CPU: both robots, Table 3's N
    python benchmarks/reset_reuse.py --robots walker --envs 20 --steps 480
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, write_rows  # noqa: E402

from hsdjax import envs  # noqa: E402
from hsdjax.envs.core import refresh_due, refresh_initial_states  # noqa: E402


def count_reuse(robot: str, n: int, steps: int, period: int, fixed_divisor: int | None) -> dict:
    """Resets, resets that reused a start state, and refresh calls over `steps` steps."""
    env = envs.make(robot, "pretrain")
    count = envs.refresh_count(n) if fixed_divisor is None else max(1, n // fixed_divisor)

    def refresh(states, key, t):
        if fixed_divisor is None:  # the trainers' schedule
            due = refresh_due(states, t, period, count)
            return envs.maybe_refresh_initial_states(env, states, key, t, period, count), due
        due = t % period == period - 1
        return jax.lax.cond(
            due, lambda s: refresh_initial_states(env, s, key, count), lambda s: s, states
        ), due

    @jax.jit
    def run(states, key):
        def body(carry, t):
            states, key = carry
            key, k_act, k_ref = jax.random.split(key, 3)
            actions = jax.random.uniform(k_act, (n, env.spec.action_size), minval=-1, maxval=1)
            used_before = states.init_used
            states = jax.vmap(env.step)(states, actions)
            reset = states.reset > 0
            states, due = refresh(states, k_ref, t)
            return (states, key), (reset.sum(), (reset & used_before).sum(), due)

        _, (resets, reused, due) = jax.lax.scan(body, (states, key), jnp.arange(steps))
        return resets.sum(), reused.sum(), due.sum()

    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    resets, reused, refreshes = jax.device_get(run(states, jax.random.PRNGKey(1)))
    schedule = "trainers" if fixed_divisor is None else f"N/{fixed_divisor} every {period}"
    return {
        "robot": robot, "envs": n, "steps": steps, "schedule": schedule,
        "states_per_refresh": count, "resets": int(resets), "reused": int(reused),
        "reused_share": round(float(reused) / max(int(resets), 1), 4),
        "refresh_calls": int(refreshes),
    }  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robots", nargs="+", default=list(envs.ROBOTS), choices=envs.ROBOTS)
    p.add_argument("--envs", type=int, default=None,
                   help="environments (default: Table 3's, 20 Walker / 40 Humanoid)")  # fmt: skip
    p.add_argument("--steps", type=int, default=480)
    p.add_argument("--period", type=int, default=8)
    p.add_argument("--fixed", nargs="*", type=int, default=[4, 8],
                   help="also fixed schedules of N/k states every period steps")  # fmt: skip
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    p.add_argument("--name", default=None, help="JSON file name (default reset_reuse_<dev>)")
    args = p.parse_args(argv)
    facts, rows = device_facts(), []
    for robot in args.robots:
        n = args.envs or {"walker": 20, "humanoid": 40}[robot]
        for divisor in (None, *args.fixed):
            rows.append(count_reuse(robot, n, args.steps, args.period, divisor))
            path = write_rows("reset_reuse", facts, rows, args)
            r = rows[-1]
            print(
                f"{robot:9s} {r['schedule']:12s} {r['resets']:5d} resets, "
                f"{r['reused_share']:.1%} reused, {r['refresh_calls']} refreshes",
                flush=True,
            )
    print("wrote", path)


if __name__ == "__main__":
    main()
