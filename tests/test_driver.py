"""The host loop around compiled chunks (hsdjax/train/driver.py), with a fake chunk and clock:
which chunks run, what is due in each, and where a time budget stops the run; and `drive` over
a fake job: the time budget, resume, the NaN guards and the final evaluation."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from hsdjax.train import driver


def count(state, length):  # a chunk: the state is the iteration count
    return state + length, {"length": np.asarray(length)}


def test_chunks_cover_the_schedule_and_say_what_is_due():
    seen = [done for _, done in driver.chunks(count, 0, iteration_of=int, iterations=10,
                                              chunk_iterations=3)]  # fmt: skip
    assert [d.iteration for d in seen] == [3, 6, 9, 10]
    assert [d.length for d in seen] == [3, 3, 3, 1]  # the last chunk is cut to the schedule
    assert [int(d.stats["length"]) for d in seen] == [3, 3, 3, 1]
    assert [d.last for d in seen] == [False, False, False, True]
    assert not any(d.out_of_time for d in seen)
    # A period of 5 ends inside (3, 6] and at 10; 4 inside (3, 6] and (6, 9]; 0: only the end.
    assert [d.due(5) for d in seen] == [False, True, False, True]
    assert [d.due(4) for d in seen] == [False, True, True, True]
    assert [d.due(0) for d in seen] == [False, False, False, True]


def test_resumed_state_runs_only_what_is_left():
    def run(start):
        return [done.iteration for _, done in driver.chunks(
            count, start, iteration_of=int, iterations=10, chunk_iterations=3)]  # fmt: skip

    assert run(8) == [9, 10]  # back on the grid of multiples of 3
    assert run(10) == []
    # A run of 7 iterations (last chunk 6 -> 7), extended to 13 on resume, ends its chunks
    # where a fresh 13-iteration run does (9, 12, 13), not at 10 and 13.
    extended = [done.iteration for _, done in driver.chunks(
        count, 7, iteration_of=int, iterations=13, chunk_iterations=3)]  # fmt: skip
    assert extended == [9, 12, 13]


def test_time_budget_stops_after_the_chunk_that_passes_it():
    now = [0.0]

    def slow(state, length):  # every chunk takes 25 s on the fake clock
        now[0] += 25.0
        return count(state, length)

    runs = driver.chunks(slow, 0, iteration_of=int, iterations=100, chunk_iterations=10,
                         time_budget_min=1.0, clock=lambda: now[0])  # fmt: skip
    seen = [done for _, done in runs]
    # 60 s: chunks end at 25, 50 and 75 s; the third passes the budget and is the last.
    assert [d.iteration for d in seen] == [10, 20, 30]
    assert [d.seconds for d in seen] == [25.0, 25.0, 25.0]
    assert [d.out_of_time for d in seen] == [False, False, True]
    assert [d.last for d in seen] == [False, False, True]
    assert seen[-1].due(1000)  # the stopped run is still evaluated and checkpointed


def test_require_finite_names_what_it_guards():
    driver.require_finite({"w": jnp.ones(3), "step": jnp.int32(4)}, "parameters")
    with pytest.raises(FloatingPointError, match="non-finite parameters at iteration 7"):
        driver.require_finite({"w": jnp.array([1.0, jnp.inf])}, "parameters at iteration 7")
    with pytest.raises(FloatingPointError):
        driver.require_finite([jnp.zeros(2, jnp.bfloat16), jnp.array([jnp.nan])], "x")


def test_a_resumed_log_drops_the_records_past_its_checkpoint(tmp_path):
    from hsdjax.train.logging import drop_records_after

    log = tmp_path / "metrics.jsonl"
    lines = ['{"iteration": 3, "x": 1}', '{"note": "no iteration"}', '{"iteration": 6, "x": 2}',
             '{"iteration": 9, "x": 3}', '{"iteration": 12, "x"']  # fmt: skip
    log.write_text("\n".join(lines))  # the last one half-written (a kill mid-write)
    drop_records_after(log, 6)
    assert log.read_text().splitlines() == lines[:3]
    drop_records_after(tmp_path / "absent.jsonl", 6)  # nothing logged yet: nothing to do
    assert not (tmp_path / "absent.jsonl").exists()


def test_config_changes_name_the_nested_field_that_differs():
    from hsdjax.train.checkpoint import config_changes

    saved = {"method": "sd", "goal_spaces": ["x"], "run": {"batch_size": 256, "iterations": 5}}
    now = {"method": "sd", "goal_spaces": ("x",), "run": {"batch_size": 512, "iterations": 9}}
    assert config_changes(saved, now, ("run.iterations",)) == ["run.batch_size"]
    assert config_changes(saved, {**now, "run": 3}, ()) == ["run"]  # not a config any more
    assert config_changes(saved, {**saved, "skill": "/s"}, ()) == ["skill"]


# -- drive: a whole run of a fake job (a counter state, no compilation) -----------------------


@struct.dataclass
class Count:
    iteration: jax.Array
    samples: jax.Array
    w: jax.Array  # the "parameters"


PLAN = driver.Plan(iterations=6, chunk_iterations=3, eval_every=3, checkpoint_every=3,
                   time_budget_min=0.0, samples_per_iter=4, updates_per_iter=1)  # fmt: skip
CONFIG = {"robot": "test", "iterations": 6, "time_budget_min": 0.0}
MAY_CHANGE = ("iterations", "time_budget_min")


def fake_job(exported=None, nan_at=None, nan_in=slice(None)):
    def chunk(state, length):
        it = state.iteration + length
        w = state.w.at[nan_in].set(jnp.nan) if int(it) == nan_at else state.w + length
        return Count(it, state.samples + 4 * length, w), {"loss": jnp.float32(length)}

    return driver.Job(
        init=lambda: Count(jnp.int32(0), jnp.int32(0), jnp.zeros(2)),
        chunk=chunk,
        evaluate=lambda state, record: (float(state.w[0]), {"eval/w": float(state.w[0])}),
        final=lambda w, record: {"w": w, "iteration": record["iteration"]},
        params=lambda state: state.w,
        export=lambda state, out: exported.append(int(state.iteration)),
        logs=("evaluations.jsonl",),
    )


def drive(out, plan=PLAN, resume=False, build=fake_job, **kwargs):
    return driver.drive(build, plan, {**CONFIG, "time_budget_min": plan.time_budget_min}, out,
                        resume=resume, progress=False, may_change=MAY_CHANGE, **kwargs)  # fmt: skip


def iterations(path):
    return [json.loads(line)["iteration"] for line in path.read_text().splitlines()]


def test_a_time_budget_stops_the_run_evaluated_checkpointed_and_exported(tmp_path):
    from hsdjax.train.checkpoint import Checkpointer, RunComplete

    exported = []
    budget = dataclasses.replace(PLAN, time_budget_min=1e-9)  # out of time after one chunk
    done = drive(tmp_path, budget, build=lambda: fake_job(exported))
    assert int(done.state.iteration) == 3 and done.evaluation == 3.0 and exported == [3]
    final = json.loads((tmp_path / "final_evaluation.json").read_text())
    assert final["stopped_by_time_budget"] and (final["iteration"], final["w"]) == (3, 3.0)
    assert {"wall_clock_s", "machine"} <= final.keys()
    assert Checkpointer(tmp_path / "checkpoints").latest_step() == 3
    record = json.loads((tmp_path / "metrics.jsonl").read_text())
    assert [record[k] for k in ("iteration", "samples", "loss", "eval/w")] == [3, 12, 3.0, 3.0]
    assert "runs" not in record and "nonfinite_metrics" not in record
    # As if killed after logging iteration 6 but before its checkpoint: --resume logs it again
    # once, in metrics.jsonl and in the job's own logs (which this fake job does not write).
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 6}\n')
    (tmp_path / "evaluations.jsonl").write_text('{"iteration": 3}\n{"iteration": 6}\n')
    done = drive(tmp_path, resume=True, build=lambda: fake_job(exported))
    assert int(done.state.iteration) == 6 and done.evaluation == 6.0 and exported == [3, 6]
    assert iterations(tmp_path / "metrics.jsonl") == [3, 6]
    assert iterations(tmp_path / "evaluations.jsonl") == [3]
    final = json.loads((tmp_path / "final_evaluation.json").read_text())
    assert not final["stopped_by_time_budget"] and final["iteration"] == 6

    def not_built():
        raise AssertionError("built although the resume was refused")

    with pytest.raises(RunComplete, match="is complete"):
        drive(tmp_path, resume=True, build=not_built)

    def other_skill(saved):
        assert saved["iterations"] == 6  # the checkpoint's config
        raise ValueError("another skill")

    with pytest.raises(ValueError, match="another skill"):
        drive(tmp_path, dataclasses.replace(PLAN, iterations=9), resume=True, build=not_built,
              check_saved=other_skill)  # fmt: skip
    assert Checkpointer(tmp_path / "checkpoints").latest_step() == 6  # released and unchanged


def test_a_non_finite_state_is_never_checkpointed_or_exported(tmp_path):
    from hsdjax.train.checkpoint import Checkpointer

    exported = []
    with pytest.raises(FloatingPointError, match=r"at iteration 6: not checkpointed .* step 3"):
        drive(tmp_path, build=lambda: fake_job(exported, nan_at=6))
    assert Checkpointer(tmp_path / "checkpoints").latest_step() == 3
    assert exported == [] and not (tmp_path / "final_evaluation.json").exists()
    assert iterations(tmp_path / "metrics.jsonl") == [3, 6]  # the bad chunk is still logged


def test_one_diverged_run_stops_the_job_before_its_evaluation(tmp_path):
    # Two runs: each its entry of the parameters `w`; run 1 diverges in the second chunk.
    plan = dataclasses.replace(PLAN, runs=("run 0 (seed 0)", "run 1 (seed 1)"))
    with pytest.raises(FloatingPointError, match=r"iteration 6 in run 1 \(seed 1\) of 2 runs"):
        drive(tmp_path, plan, build=lambda: fake_job([], nan_at=6, nan_in=1))
    records = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["runs"] for r in records] == [2, 2] and records[-1]["nonfinite_runs"] == "1"
    assert "eval/w" in records[0] and "eval/w" not in records[-1]


def test_a_build_that_fails_leaves_no_checkpoint_folder(tmp_path):
    def interrupted():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        drive(tmp_path / "run", build=interrupted)
    assert not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match=r"another configuration \(fields \['batch_size'\]\); "
                                         r"only seed may differ"):  # fmt: skip
        driver.check_reuse("trainer", {"batch_size": 1, "seed": 0}, {"batch_size": 2, "seed": 1},
                           ("seed",))  # fmt: skip
