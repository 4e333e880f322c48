"""Cost of one HSD-3 high-level update (Walker sizes): updates/s and XLA's FLOP count.

    python benchmarks/hsd3_update.py                     # GPU: batch 256, float32 and bfloat16,
                                                         # 1 and 9 vmapped runs
    python benchmarks/hsd3_update.py --updates 4         # CPU
    python benchmarks/hsd3_update.py --seeds 9 --variants factorized   # the 2-hour target's case

Each update evaluates the twin critic for all 31 goal spaces of every batch row twice (the
target's soft value at s' and the actor loss at s, the exact expectation over F). Two ways of
doing that are compared on the same parameters and batch:

- ``direct``: the critic module on B x N explicit inputs concat[obs, one_hot(F) (x) g, one_hot(F),
  time], as the critic is written;
- ``factorized``: ``hsd3.all_subsets_q`` (what ``HSD3`` uses), which splits every layer's input
  kernel so the observation term is computed once per state and each goal space's action features
  cost only their nonzero entries.

The FLOPs are XLA's own count for one compiled ``update`` (device-independent); the time is the
median of ``--repeats`` calls of a compiled ``scan_update`` of ``--updates`` updates. A bfloat16
row uses ``matmul_dtype`` for every matmul (parameters and accumulation stay float32). With
``--seeds 9`` the 9 runs' updates are vmapped into one program, as ``hsdjax train --seeds 9`` runs
them: the issue's target (9 runs x 5M samples in 2 hours, one update per sample) needs about
700 updates/s per run there, before any environment step.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, time_runs, write_rows  # noqa: E402

from hsdjax.agents import hsd3  # noqa: E402
from hsdjax.goal_spaces import walker_goal_space  # noqa: E402

OBS_SIZE = 62  # Walker Hurdles: 59 proprioceptive + 3 task features


@dataclasses.dataclass(frozen=True, eq=False)
class DirectHSD3(hsd3.HSD3):
    """HSD-3 with the all-goal-spaces critic pass run as the critic module on explicit inputs."""

    def _all_subsets(self, policy_params, critic_params, obs, key, state, subset):
        logits = self.task_logits(policy_params, obs, state.allowed, state.uniform)
        logits = self._loss_logits(logits, subset, state)
        mean, log_std = self.subgoal_policy.apply(policy_params["subgoal"], obs)
        goals, log_prob_c = hsd3.sample_subgoals(key, mean, log_std, self.masks)
        n = self.num_subsets
        onehots = jnp.broadcast_to(jnp.eye(n), (obs.shape[0], n, n))
        q = self.critic.apply(
            critic_params, obs[:, None], onehots, goals, jnp.zeros(goals.shape[:-1])
        )
        return logits, goals, log_prob_c, q


VARIANTS = {"direct": DirectHSD3, "factorized": hsd3.HSD3}


def random_batches(key, updates: int, batch: int, n_subsets: int, goal_dim: int):
    ks = jax.random.split(key, 7)
    shape = (updates, batch)
    return hsd3.HSD3Batch(
        obs=jax.random.normal(ks[0], (*shape, OBS_SIZE)),
        action_subset=jax.random.randint(ks[1], shape, 0, n_subsets),
        action_goal=jax.random.uniform(ks[2], (*shape, goal_dim), minval=-1, maxval=1),
        reward=jax.random.normal(ks[3], shape),
        discount=jnp.full(shape, 0.99),
        terminal=jnp.zeros(shape),
        next_obs=jax.random.normal(ks[5], (*shape, OBS_SIZE)),
        time=jax.random.randint(ks[6], shape, 0, 5),
    )


def flops_of(compiled) -> float | None:
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older jax: one dict per computation
        cost = cost[0] if cost else {}
    return (cost or {}).get("flops")


def make_agent(variant: str, matmul_dtype) -> hsd3.HSD3:
    config = hsd3.HSD3Config(matmul_dtype=matmul_dtype)
    base = hsd3.make_hsd3(OBS_SIZE, walker_goal_space(), config)
    return VARIANTS[variant](**vars(base))


def vmapped_inputs(agent: hsd3.HSD3, seeds: int, updates: int, batch: int):
    """(state, batches, key) of `seeds` independent runs, for ``jax.vmap(agent.scan_update)``,
    as `--seeds` trains them."""
    state = jax.jit(jax.vmap(agent.init))(jax.random.split(jax.random.key(0), seeds))
    batches = jax.vmap(random_batches, in_axes=(0, None, None, None, None))(
        jax.random.split(jax.random.key(1), seeds), updates, batch, *agent.masks.shape
    )
    return state, batches, jax.random.split(jax.random.key(2), seeds)


def bench(variant: str, matmul_dtype, batch: int, updates: int, repeats: int, seeds: int) -> dict:
    agent = make_agent(variant, matmul_dtype)
    if seeds == 1:
        state = jax.jit(agent.init)(jax.random.key(0))
        batches = random_batches(jax.random.key(1), updates, batch, *agent.masks.shape)
        key = jax.random.key(2)
        scan_update = agent.scan_update
    else:
        state, batches, key = vmapped_inputs(agent, seeds, updates, batch)
        scan_update = jax.vmap(agent.scan_update)
    t0 = time.perf_counter()
    compiled = jax.jit(scan_update).lower(state, batches, key).compile()
    compile_s = time.perf_counter() - t0
    run_s, _ = time_runs(compiled, (state, batches, key), repeats)  # the median
    # XLA counts a scan's body once, whatever its length: count one update (of one run) instead.
    if seeds > 1:
        state, batches, key = jax.tree.map(lambda x: x[0], (state, batches, key))
    one = jax.tree.map(lambda x: x[0], batches)
    flops = flops_of(jax.jit(agent.update).lower(state, one, key).compile())
    per_seed = updates / run_s
    return {
        "variant": variant,
        "obs_size": OBS_SIZE,
        "goal_spaces": agent.num_subsets,
        "matmul_dtype": "float32" if matmul_dtype is None else jnp.dtype(matmul_dtype).name,
        "batch_size": batch,
        "seeds": seeds,
        "updates_timed": updates,
        "compile_s": round(compile_s, 1),
        "updates_per_s": round(per_seed, 1),  # per run; all `seeds` runs update at this rate
        "updates_per_s_all_seeds": round(per_seed * seeds, 1),
        "ms_per_update": round(1e3 * run_s / updates, 3),
        # Walker HSD-3 updates once per sample: 5M samples per run are 5M updates per run.
        "hours_for_5M_updates_per_seed": round(5e6 / per_seed / 3600, 2),
        "gflop_per_update": None if flops is None else round(flops / 1e9, 2),
    }


def main(argv=None) -> None:
    gpu = jax.default_backend() == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--updates", type=int, default=200 if gpu else 4, help="updates per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"] if gpu else ["float32"],
                   choices=["float32", "bfloat16"])  # fmt: skip
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 9] if gpu else [1],
                   help="runs vmapped into one program (a row per value)")  # fmt: skip
    p.add_argument("--variants", nargs="+", default=["direct", "factorized"],
                   choices=list(VARIANTS))  # fmt: skip
    p.add_argument("--out", default=None)
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)
    rows = []
    facts = device_facts()
    for seeds in args.seeds:
        for dtype in args.dtypes:
            for variant in args.variants:
                row = bench(variant, None if dtype == "float32" else jnp.bfloat16, args.batch,
                            args.updates, args.repeats, seeds)  # fmt: skip
                print(row, flush=True)
                rows.append(row)
                write_rows("hsd3_update", facts, rows, args)


if __name__ == "__main__":
    main()
