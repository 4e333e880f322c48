"""Throughput of the skill pre-training loop: env steps/s, updates/s, memory, projected wall-clock.

    python benchmarks/pretrain_throughput.py                      # GPU: walker paper_parallel, fast
    python benchmarks/pretrain_throughput.py --runs walker:smoke    # CPU check

For each robot:preset the compiled chunk of `--iterations` iterations (environment steps and SAC
updates; warm-up disabled so every iteration updates) is timed after compilation; the projection
multiplies the measured time per iteration by the preset's iteration count. The same iterations'
updates alone (`learn` in a scan, no environment steps, replay as the timed chunks left it) give
`update_only_updates_per_s`, and the loop's share of the time, 1 - updates_per_s / that.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec as P

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, write_rows  # noqa: E402

from hsdjax.train.pretrain import DATA_AXIS, make_pretrain, preset  # noqa: E402


def _learn_only(trainer, ts, iterations: int):
    """`iterations` of the trainer's updates without environment steps, on one device's block
    (as `Pretrainer.local_chunk` unpacks it)."""
    ts = ts.replace(
        replay=ts.replay.replace(insert_pos=ts.replay.insert_pos[0], size=ts.replay.size[0]),
        key=ts.key[0],
    )
    ts, stats = jax.lax.scan(lambda s, _: trainer.learn(s), ts, None, length=iterations)
    ts = ts.replace(
        replay=ts.replay.replace(insert_pos=ts.replay.insert_pos[None], size=ts.replay.size[None]),
        key=ts.key[None],
    )
    return ts, {k: jax.lax.pmean(jnp.mean(v), DATA_AXIS) for k, v in stats.items()}


def learn_only(trainer, iterations: int):
    """The jitted `_learn_only` over the trainer's mesh (its updates average over devices)."""
    specs = trainer.partition_specs()
    run = jax.shard_map(
        lambda t: _learn_only(trainer, t, iterations),
        mesh=trainer.mesh, in_specs=(specs,), out_specs=(specs, P()), check_vma=False,
    )  # fmt: skip
    return jax.jit(run, donate_argnums=0)


def bench(robot: str, name: str, iterations: int, overrides: dict) -> dict:
    config = preset(robot, name, warmup_samples=0, **overrides)
    trainer = make_pretrain(config)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))  # one program, not op by op
    state = jax.device_put(state, trainer.shardings(state))  # committed, as the chunk's outputs
    chunk = jax.jit(trainer.chunk, static_argnums=1, donate_argnums=0)
    t0 = time.perf_counter()
    state, stats = chunk(state, iterations)
    jax.block_until_ready(stats)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, stats = chunk(state, iterations)
    jax.block_until_ready(stats)
    run_s = time.perf_counter() - t0
    per_iter = run_s / iterations
    learn = learn_only(trainer, iterations)
    state, stats_u = learn(state)
    jax.block_until_ready(stats_u)
    t0 = time.perf_counter()
    state, stats_u = learn(state)
    jax.block_until_ready(stats_u)
    update_only = config.updates_per_iter * iterations / (time.perf_counter() - t0)
    mem = jax.devices()[0].memory_stats() or {}
    replay_bytes = sum(x.nbytes for x in jax.tree.leaves(state.replay.data))
    row = {
        "robot": robot,
        "preset": name,
        "overrides": overrides,
        "num_envs": config.num_envs,
        "steps_per_iter": config.steps_per_iter,
        "updates_per_iter": config.updates_per_iter,
        "batch_size": config.batch_size,
        "hidden": config.hidden,
        "matmul_dtype": config.matmul_dtype,
        "iterations_timed": iterations,
        "compile_and_first_chunk_s": round(first, 1),
        "env_steps_per_s": round(config.samples_per_iter / per_iter),
        "updates_per_s": round(config.updates_per_iter / per_iter, 1),
        "update_only_updates_per_s": round(update_only, 1),
        "loop_share": round(1 - config.updates_per_iter / per_iter / update_only, 3),
        "preset_iterations": config.iterations,
        "projected_wall_clock_min": round(per_iter * config.iterations / 60, 1),
        "peak_device_bytes": mem.get("peak_bytes_in_use"),
        "storage_dtype": config.storage_dtype,
        "replay_capacity": config.buffer_size,
        "replay_bytes": replay_bytes,  # measured: nbytes of the allocated buffer arrays
        "replay_bytes_per_transition": round(replay_bytes / config.buffer_size, 1),
        "losses_finite": bool(all(jax.numpy.isfinite(v) for v in jax.tree.leaves(stats))),
    }
    print(
        f"{robot}:{name} {overrides}  {row['env_steps_per_s']:,} env steps/s  "
        f"{row['updates_per_s']:,} updates/s (alone {row['update_only_updates_per_s']})  "
        f"projected {row['projected_wall_clock_min']} min "
        f"for {config.iterations} iterations  peak {row['peak_device_bytes']}",
        flush=True,
    )
    return row


def main(argv=None) -> None:
    gpu = jax.devices()[0].platform == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    default = ["walker:paper_parallel", "walker:fast"] if gpu else ["walker:smoke"]
    p.add_argument("--runs", nargs="+", default=default,
                   help="robot:preset[:matmul_dtype[:storage_dtype]]")  # fmt: skip
    p.add_argument("--iterations", type=int, default=100 if gpu else 2)
    p.add_argument("--out", default=None)
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)
    facts = device_facts()
    rows = []
    for run in args.runs:
        parts = run.split(":")
        overrides = dict(zip(("matmul_dtype", "storage_dtype"), parts[2:], strict=False))
        rows.append(bench(parts[0], parts[1], args.iterations, overrides))
        path = write_rows("pretrain_throughput", facts, rows, args)
    print("wrote", path)


if __name__ == "__main__":
    main()
