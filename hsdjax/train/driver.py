"""The host loop around compiled chunks, shared by pre-training and downstream training.

A training run is a sequence of compiled calls (`chunk(state, length) -> (state, stats)`, each
`length` iterations inside one `lax.scan`); between them, and only there, Python logs,
evaluates and checkpoints. `chunks` runs that sequence and says after each call what is due;
`log`, `save_if_due` and `require_finite` are the per-chunk steps both loops share (a NaN never
reaches a checkpoint or an exported skill).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp

from hsdjax.train.logging import compile_seconds


@dataclasses.dataclass(frozen=True)
class ChunkDone:
    """What one compiled call did, seen from the host."""

    iteration: int  # iterations done after this chunk
    length: int  # iterations in this chunk
    seconds: float  # wall-clock of the call, stats transfer included, compilation not
    compile_seconds: float  # JAX's tracing and compilation inside the call (the first one's)
    stats: dict  # the chunk's metrics, on the host
    out_of_time: bool  # the time budget ran out: this chunk is the last
    last: bool  # the schedule ended or the time budget ran out

    def due(self, every: int) -> bool:
        """Whether a period of `every` iterations ends in this chunk; always on the last chunk
        (so the run ends evaluated and checkpointed), never for `every` = 0 otherwise."""
        return bool(every) and self.iteration % every < self.length or self.last


def chunks(
    chunk: Callable[[Any, int], tuple[Any, Any]],
    state: Any,
    *,
    iteration_of: Callable[[Any], int],
    iterations: int,
    chunk_iterations: int,
    time_budget_min: float = 0.0,
    clock: Callable[[], float] = time.perf_counter,
) -> Iterator[tuple[Any, ChunkDone]]:
    """Calls `chunk` until `iterations` are done or `time_budget_min` has passed (0: no budget),
    yielding the new state and a `ChunkDone` after each call. The budget is checked after a
    chunk, so the run stops at the first chunk that ends past it (compilation counts). A
    `ChunkDone`'s `seconds` leave the call's compilation out (`compile_seconds`).

    Chunks end on multiples of `chunk_iterations` (and at `iterations`), also after a resume
    from elsewhere (a run extended past its short last chunk), so evaluations every multiple of
    `chunk_iterations` fall where a fresh run's do."""
    budget_s = time_budget_min * 60.0
    t_start = clock()
    it = iteration_of(state)
    while it < iterations:
        length = min(chunk_iterations - it % chunk_iterations, iterations - it)
        t0, compiled = clock(), compile_seconds()
        state, stats = chunk(state, length)
        stats = jax.device_get(stats)
        now, compiled = clock(), compile_seconds() - compiled
        it = iteration_of(state)
        out_of_time = bool(budget_s) and now - t_start >= budget_s
        # Rates and ETAs from the run time: a first chunk's compilation would make them a
        # fraction of the real ones.
        seconds = max(now - t0 - compiled, 1e-6)
        yield state, ChunkDone(it, length, seconds, compiled, stats, out_of_time,
                               out_of_time or it >= iterations)  # fmt: skip
        if out_of_time:
            return


def log(logger, record: dict, *, start: int, total: int, progress: bool, line: str) -> None:
    """One chunk's record to the run's logger (JSONL, TensorBoard, progress line), or without
    one (no output folder), `line` printed if `progress`."""
    if logger is not None:
        logger.log(record, done_iters=record["iteration"] - start, total_iters=total - start)
    elif progress:
        print(line, flush=True)


def save_if_due(ckpt, done: ChunkDone, every: int, state: Any, params: Any, config: dict) -> None:
    """Checkpoints `state` if a period of `every` iterations ends in this chunk (or it is the
    last), after checking that `params` are finite: a NaN never replaces a good checkpoint."""
    if ckpt is None or not done.due(every):
        return
    if not all_finite(params):  # the checkpoint folder is listed for this message only
        raise FloatingPointError(
            f"non-finite parameters at iteration {done.iteration}: not checkpointed "
            f"(the last good checkpoint is step {ckpt.latest_step()})"
        )
    ckpt.save(done.iteration, state, config)


def floating_leaves(tree: Any) -> list:
    """The leaves of `tree` that can hold a NaN (integer counters and PRNG keys cannot)."""
    return [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]


def all_finite(tree: Any) -> bool:
    """Whether every floating leaf of `tree` is finite (one device reduction per leaf; called
    only before a checkpoint or an export)."""
    return all(bool(jnp.all(jnp.isfinite(x))) for x in floating_leaves(tree))


def require_finite(tree: Any, what: str) -> None:
    """Raises FloatingPointError("non-finite " + what) unless `all_finite(tree)`."""
    if not all_finite(tree):
        raise FloatingPointError(f"non-finite {what}")


__all__ = [
    "ChunkDone", "all_finite", "chunks", "floating_leaves", "log", "require_finite", "save_if_due",
]  # fmt: skip
