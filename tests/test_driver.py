"""The host loop around compiled chunks (hsdjax/train/driver.py), with a fake chunk and clock:
which chunks run, what is due in each, and where a time budget stops the run."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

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
