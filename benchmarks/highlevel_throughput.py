"""High-level training throughput with 1, 3 and 9 vmapped seeds (one program each).

    python benchmarks/highlevel_throughput.py                       # GPU: walker hurdles, parallel
    python benchmarks/highlevel_throughput.py --seeds 1 2 --preset smoke   # CPU check

Per row: the compiled chunk of `--iterations` iterations of all seeds (environment steps, skill
and high-level acting, replay, updates; warm-up disabled so every iteration updates) is timed
after compilation. Reported: environment samples/s over all seeds, per seed, and the projected
wall-clock of `--budget` samples per seed (5M: the appendix's Walker budget) for that many seeds
at once. The skill is a freshly initialized network of the pre-training preset's width (speed does
not depend on its weights) unless `--skill DIR` names an exported one.

On a GPU the rows' programs compile at once, in threads (`--no-compile-together` compiles each
just before it is timed); each row is then timed alone. Their first chunks then share the card, so
`compile_and_first_chunk_s` is the time with `compiled_alongside` other programs compiling and
running, and `peak_device_bytes` (the process's peak) holds every row's state, not one row's.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, write_rows  # noqa: E402

from hsdjax.agents.skill import export_skill  # noqa: E402
from hsdjax.train import downstream, make_pretrain  # noqa: E402
from hsdjax.train import preset as pretrain_preset  # noqa: E402


def fresh_skill(robot: str, hidden: int, directory: Path) -> Path:
    trainer = make_pretrain(pretrain_preset(robot, "smoke", hidden=hidden))
    params = trainer.sac.actor.init(jax.random.PRNGKey(0), jnp.zeros((1, trainer.sac.obs_dim)))
    return export_skill(directory / "skill", trainer, params)


def warm_up(args, seeds: int, skill: str) -> tuple:
    """(the program for `seeds` runs, its state after one compiled chunk, seconds that took)."""
    config = downstream.make_config(
        args.method, robot=args.robot, task=args.task, preset=args.preset, seeds=seeds,
        skill=None if args.method == "sac" else skill, warmup_samples=0,
        matmul_dtype=args.matmul_dtype,
        **({} if args.updates_per_iter is None else {"updates_per_iter": args.updates_per_iter}),
    )  # fmt: skip
    mr = downstream.make_multirun(config)
    t0 = time.perf_counter()
    state = mr.init_call()
    state, stats = mr.chunk_call(state, args.iterations)
    jax.block_until_ready(stats)
    return mr, state, time.perf_counter() - t0


def bench(args, warmed: tuple) -> dict:
    mr, state, first = warmed
    config = mr.config
    seeds = config.seeds
    t0 = time.perf_counter()
    state, stats = mr.chunk_call(state, args.iterations)
    jax.block_until_ready(stats)
    run_s = time.perf_counter() - t0
    run = config.run
    per_seed = run.samples_per_iter * args.iterations / run_s
    mem = jax.devices()[0].memory_stats() or {}
    row = {
        "robot": args.robot, "task": args.task, "method": args.method, "preset": args.preset,
        "seeds": seeds, "num_envs_per_seed": run.num_envs,
        "samples_per_iter": run.samples_per_iter, "updates_per_iter": run.updates_per_iter,
        "batch_size": run.batch_size, "matmul_dtype": run.matmul_dtype,
        "iterations_timed": args.iterations,
        "compile_and_first_chunk_s": round(first, 1),
        "compiled_alongside": len(args.seeds) - 1 if args.compile_together else 0,
        "samples_per_s_total": round(per_seed * seeds),
        "samples_per_s_per_seed": round(per_seed),
        "updates_per_s_per_seed": round(run.updates_per_iter * args.iterations / run_s, 1),
        "budget_samples_per_seed": args.budget,
        "projected_hours_for_budget": round(args.budget / per_seed / 3600, 2),
        "peak_device_bytes": mem.get("peak_bytes_in_use"),
        "losses_finite": all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(stats)),
    }  # fmt: skip
    print(f"{seeds} seeds ({run.matmul_dtype}): {row['samples_per_s_total']:,} samples/s "
          f"({row['samples_per_s_per_seed']:,} per seed), {args.budget:,} samples per seed in "
          f"{row['projected_hours_for_budget']} h", flush=True)  # fmt: skip
    return row


def main(argv=None) -> None:
    gpu = jax.devices()[0].platform == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robot", default="walker")
    p.add_argument("--task", default="hurdles")
    p.add_argument("--method", default="hsd3", choices=list(downstream.METHODS))
    p.add_argument("--preset", default="parallel" if gpu else "smoke")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 3, 9] if gpu else [1, 2])
    p.add_argument("--iterations", type=int, default=100 if gpu else 2)
    p.add_argument("--budget", type=int, default=5_000_000)
    p.add_argument(
        "--matmul-dtype",
        default="float32",
        choices=["float32", "bfloat16"],
        help="the high level's matmuls (float32: TF32 on recent GPUs, JAX's default)",
    )
    p.add_argument(
        "--updates-per-iter",
        type=int,
        default=None,
        help="updates per iteration (default: the preset's, one per sample in `parallel`); "
        "fewer is a deviation from Table 5's schedule",
    )
    p.add_argument("--skill", default=None, help="an exported skill (default: a fresh one)")
    p.add_argument("--skill-hidden", type=int, default=1024 if gpu else 32)
    p.add_argument(
        "--compile-together",
        action=argparse.BooleanOptionalAction,
        default=gpu,
        help="compile every row's program at once in threads, then time them one at a time "
        "(default on a GPU: three GPU compilations one after another took most of a device call)",
    )
    p.add_argument("--out", default=None)
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)
    facts = device_facts()
    with tempfile.TemporaryDirectory() as tmp:
        skill = args.skill or str(fresh_skill(args.robot, args.skill_hidden, Path(tmp)))
        if args.compile_together:
            # XLA compiles outside the GIL, so the programs compile side by side on the host's
            # cores; each is then timed alone, with nothing else on the card.
            with ThreadPoolExecutor(len(args.seeds)) as pool:
                programs = list(pool.map(lambda n: warm_up(args, n, skill), args.seeds))
        else:  # lazily: each compiles just before it is timed
            programs = (warm_up(args, n, skill) for n in args.seeds)
        rows = []
        for program in programs:
            rows.append(bench(args, program))
            path = write_rows("highlevel_throughput", facts, rows, args)
    print("wrote", path)


if __name__ == "__main__":
    main()
