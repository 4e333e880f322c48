"""The host loop around compiled chunks: one driver for pre-training and downstream training.

A training run is a sequence of compiled calls (`chunk(state, length) -> (state, stats)`, each
`length` iterations inside one `lax.scan`); between them, and only there, Python logs,
evaluates and checkpoints. `drive` owns a run from its directory checks to its final evaluation;
a `Job` says what differs between runs (the programs, the evaluation, what the final evaluation
and the export write), a `Plan` its schedule. A NaN never reaches a checkpoint or an exported
skill.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hsdjax.train.checkpoint import Checkpointer, check_resume, check_run_dir, config_changes
from hsdjax.train.logging import RunLogger, compile_seconds, drop_records_after, machine_facts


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


@dataclasses.dataclass(frozen=True)
class Plan:
    """A run's schedule in iterations (`*_every` 0: only at the end; `time_budget_min` in
    wall-clock minutes, compilation included, 0: none) and the units of its rates."""

    iterations: int
    chunk_iterations: int
    eval_every: int
    checkpoint_every: int
    time_budget_min: float
    samples_per_iter: int  # of one run
    updates_per_iter: int
    runs: tuple[str, ...] | None = None  # the names of a job's vmapped runs; None: one, unbatched

    @classmethod
    def of(cls, config: Any, **fields: Any) -> Plan:
        """The plan in `config`'s fields of the same names, but for those given in `fields`."""
        names = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        return cls(**{n: getattr(config, n) for n in names if n not in fields}, **fields)


@dataclasses.dataclass(frozen=True)
class Job:
    """What a kind of run does in `drive`'s loop; built once the run directory and the resume
    are checked, since building compiles."""

    init: Callable[[], Any]  # the fresh state (a resume restores the checkpoint into it)
    chunk: Callable[[Any, int], tuple[Any, Any]]  # `length` iterations: one compiled call
    evaluate: Callable[[Any, dict], tuple[Any, dict]]  # (state, record) -> (it, its fields)
    final: Callable[[Any, dict], dict]  # (evaluation, record) -> final_evaluation.json's fields
    # what must be finite for the state to be checkpointed (with `Plan.runs`: to go on; every
    # floating leaf then has the runs' axis first)
    params: Callable[[Any], Any]
    commit: Callable[[Any], Any] = lambda state: state  # the first state, placed for `chunk`
    export: Callable[[Any, Path], None] | None = None  # into the run directory, at the end
    logs: tuple[str, ...] = ()  # the job's own JSONL files, cut back like metrics.jsonl on resume
    programs: Any = None  # handed back for another run to reuse (`Finished.programs`)


@dataclasses.dataclass
class Finished:
    state: Any
    evaluation: Any  # the last one
    wall_clock_s: float  # of the whole `drive` call, building and compiling included
    programs: Any  # the job's


def check_reuse(name: str, built: dict, config: dict, may_differ: tuple[str, ...]) -> None:
    """Refuses compiled programs (`name`) built for a configuration other than `config` but for
    `may_differ`, the driver's own fields (they do not enter the programs)."""
    if diff := config_changes(built, config, may_differ):
        raise ValueError(f"{name} was built for another configuration (fields {diff}); "
                         f"only {', '.join(may_differ)} may differ")  # fmt: skip


def _count(x: Any) -> int:
    """A counter of the state (iterations, samples): the same in each of its runs."""
    return int(np.asarray(x).reshape(-1)[0])


def drive(build: Callable[[], Job], plan: Plan, config_json: dict, out_dir: str | Path | None,
          *, resume: bool, progress: bool, may_change: tuple[str, ...],
          check_saved: Callable[[dict], Any] = lambda saved: None) -> Finished:  # fmt: skip
    """Runs the job `build()` makes, as `plan` says, writing into `out_dir` (None: nothing).

    Before anything is built: the run directory's checks and, for `resume`, the checkpoint's
    (its config as `config_json` but for `may_change`, then `check_saved(its config)`;
    `RunComplete` where nothing is left to train). Then chunks until the iterations are done or
    the time budget is spent; at the end the job's export and final_evaluation.json."""
    t_start = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else None
    check_run_dir(out, resume)
    ckpt = logger = None
    try:
        if resume:  # `check_resume` closes the checkpointer where it refuses
            opened = Checkpointer(out / "checkpoints")
            saved = check_resume(opened, config_json, may_change, plan.iterations)
            ckpt = opened
            check_saved(saved)
        job = build()
        # A new run's directory is made once the programs are built: a build that fails or is
        # interrupted leaves nothing behind that would block the same command run again.
        if ckpt is None and out is not None:
            ckpt = Checkpointer(out / "checkpoints")
        state = job.init()
        state = job.commit(ckpt.restore(state) if resume else state)
        start = _count(state.iteration)
        if out is not None:
            logger = RunLogger(out, config_json, progress, start if resume else None)
            for name in job.logs if resume else ():
                drop_records_after(out / name, start)
        last = record = None
        calls = chunks(job.chunk, state, iteration_of=lambda s: _count(s.iteration),
                       iterations=plan.iterations, chunk_iterations=plan.chunk_iterations,
                       time_budget_min=plan.time_budget_min)  # fmt: skip
        for state, done in calls:
            it, record = done.iteration, _record(plan, state, done)
            # Every chunk, not only before a checkpoint: a diverged run would otherwise train
            # on, its NaN actions scored as falls in every evaluation, and the job end unsaved.
            bad = [] if plan.runs is None else np.flatnonzero(~_finite_runs(job.params(state)))
            if len(bad):
                record["nonfinite_runs"] = ",".join(map(str, bad))  # as nonfinite_metrics
            elif done.due(plan.eval_every):
                last, fields = job.evaluate(state, record)
                record.update(fields)
            diverged = [plan.runs[i] for i in bad]
            if logger is not None:
                logger.log(record, done_iters=it - start, total_iters=plan.iterations - start)
            elif progress:
                print(f"iter {it}: diverged {diverged}" if diverged else _line(plan, record),
                      flush=True)  # fmt: skip
            if diverged:
                raise FloatingPointError(
                    f"non-finite parameters at iteration {it} in {', '.join(diverged)} of "
                    f"{len(plan.runs)} runs: stopped before evaluating or checkpointing them (the "
                    f"last good checkpoint is step {ckpt and ckpt.latest_step()}; "
                    "`--checkpoint-every` keeps the progress of long runs). Train the other runs "
                    "alone, or lower the learning rates."
                )
            if ckpt is not None and done.due(plan.checkpoint_every):
                if not all_finite(job.params(state)):  # a NaN never replaces a good checkpoint
                    ckpt.wait()  # the message names the last save, also one still in flight
                    raise FloatingPointError(
                        f"non-finite parameters at iteration {it}: not checkpointed (the last "
                        f"good checkpoint is step {ckpt.latest_step()})"
                    )
                ckpt.save(it, state, config_json)
        if ckpt is not None:  # every save on disk before the export
            ckpt.wait()
        wall = time.perf_counter() - t_start
        if out is not None and job.export is not None:
            job.export(state, out)
        if out is not None and last is not None:
            final = {**job.final(last, record), "wall_clock_s": wall,
                     "stopped_by_time_budget": record["iteration"] < plan.iterations,
                     "machine": machine_facts()}  # fmt: skip
            (out / "final_evaluation.json").write_text(json.dumps(final, indent=1))
    finally:
        if ckpt is not None:
            ckpt.close()
        if logger is not None:
            logger.close()
    return Finished(state, last, wall, job.programs)


def _record(plan: Plan, state: Any, done: ChunkDone) -> dict:
    """A chunk's metrics (means over the runs), its counters and rates (over all runs)."""
    runs, dt = 1 if plan.runs is None else len(plan.runs), done.seconds
    record = {k: float(np.mean(v)) for k, v in done.stats.items()}
    record.update(iteration=done.iteration, samples=_count(state.samples),
                  **({} if plan.runs is None else {"runs": runs}), chunk_s=dt,
                  env_steps_per_s=runs * done.length * plan.samples_per_iter / dt,
                  updates_per_s=runs * done.length * plan.updates_per_iter / dt)  # fmt: skip
    bad = [k for k, v in record.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        record["nonfinite_metrics"] = ",".join(bad)
    return record


def _line(plan: Plan, record: dict) -> str:
    """The progress line of a run without a logger (no output folder)."""
    runs = "" if plan.runs is None else f" x {len(plan.runs)} runs"
    return (f"iter {record['iteration']}/{plan.iterations} samples {record['samples']}{runs} "
            f"{record['env_steps_per_s']:.0f} env steps/s")  # fmt: skip


@jax.jit
def _finite_runs(params: Any) -> jax.Array:
    """(R,) bool: whether every floating leaf of a run's parameters is finite."""
    leaves = floating_leaves(params)
    return jnp.stack([jnp.isfinite(x).reshape(x.shape[0], -1).all(1) for x in leaves]).all(0)


__all__ = [
    "ChunkDone", "Finished", "Job", "Plan", "all_finite", "check_reuse", "chunks", "drive",
    "floating_leaves", "require_finite",
]  # fmt: skip
