"""Run logging and plots (hsdjax/train/logging.py, plots.py) without training: TensorBoard after
a resume, where a plot's series are written, and the progress line's timing."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from hsdjax.train.logging import RunLogger


def _events(tb_dir: Path) -> list:
    """Every event of the directory's files, in the order TensorBoard reads them (by name)."""
    from tensorboardX.proto.event_pb2 import Event

    events = []
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):  # TFRecords: length, its crc, the record, its crc
            (n,) = struct.unpack("<Q", data[i : i + 8])
            events.append(Event.FromString(data[i + 12 : i + 12 + n]))
            i += 12 + n + 4
    return events


def _scalars_tensorboard_shows(tb_dir: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of `tag` as TensorBoard keeps them: a session restart at step S purges the
    events read before it whose step is S or later (its event_accumulator's purge)."""
    kept = []
    for e in _events(tb_dir):
        if e.HasField("session_log") and e.session_log.status == e.session_log.START:
            kept = [(s, v) for s, v in kept if s < e.step]
        for v in e.summary.value:
            if v.tag == tag:
                kept.append((e.step, v.simple_value))
    return kept


def test_a_resumed_run_purges_tensorboard_steps_past_its_checkpoint(tmp_path):
    """metrics.jsonl drops the records past the checkpoint; TensorBoard kept them, so a resumed
    run showed each of those steps twice."""
    config = {"robot": "walker", "preset": "smoke"}
    with RunLogger(tmp_path, config, progress=False) as logger:
        for it in (3, 6, 9):
            logger.log({"iteration": it, "samples": 16 * it, "x": float(it)}, it, 12)
    # Killed after iteration 9, resumed from the checkpoint at 6: iterations 9 and 12 again.
    with RunLogger(tmp_path, config, progress=False, resumed_at=6) as logger:
        for it in (9, 12):
            logger.log({"iteration": it, "samples": 16 * it, "x": 100.0 + it}, it - 6, 6)
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [3, 6, 9, 12]
    shown = _scalars_tensorboard_shows(tmp_path / "tb", "x")
    assert shown == [(48, 3.0), (96, 6.0), (144, 109.0), (192, 112.0)]


def test_plot_series_are_named_after_the_png(tmp_path):
    pytest.importorskip("matplotlib")
    from hsdjax.cli import main

    run = tmp_path / "run"
    run.mkdir()
    lines = [{"iteration": i, "samples": 16 * i, "train/reward_per_step": -0.1 * i,
              "learn/critic_loss": 1.0 / i} for i in (1, 2, 3)]  # fmt: skip
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    plots = tmp_path / "plots"
    assert main(["plot", str(run), "--out", str(plots / "a.png")]) == 0
    assert sorted(p.name for p in plots.iterdir()) == ["a.json", "a.png"]
    (run / "metrics.jsonl").write_text(json.dumps(lines[0]) + "\n")
    assert main(["plot", str(run), "--out", str(plots / "b.png")]) == 0
    assert sorted(p.name for p in plots.iterdir()) == ["a.json", "a.png", "b.json", "b.png"]
    # The second plot did not overwrite the first one's series.
    assert json.loads((plots / "a.json").read_text())["train"]["samples"] == [16, 32, 48]
    assert json.loads((plots / "b.json").read_text())["train"]["samples"] == [16]


# -- honest progress: compilation said, and left out of rates and ETAs ------------------------


def test_span_union_counts_nested_and_overlapping_spans_once():
    from hsdjax.train.logging import SpanUnion

    union = SpanUnion()
    union.add(10.0, 11.0)  # an inner trace ends first
    union.add(12.0, 13.0)
    union.add(9.0, 20.0)  # the outer one around both
    assert union.total == pytest.approx(11.0)
    union.add(19.0, 25.0)  # overlapping its end
    union.add(30.0, 31.0)
    union.add(30.5, 30.6)  # inside
    assert union.total == pytest.approx(17.0)


def test_compile_seconds_follow_jax_compilations():
    import jax

    from hsdjax.train.logging import compile_seconds

    before = compile_seconds()
    jax.jit(lambda x: x * 3.0 + 1.0)(2.0).block_until_ready()  # a new function: traced, compiled
    assert compile_seconds() > before


def test_progress_says_compiling_and_leaves_it_out_of_the_eta(tmp_path, monkeypatch, capsys):
    """The first ETA of a smoke run was 261 hours: the first chunk's time held the compile."""
    import jax

    from hsdjax.train import logging as run_logging

    now, compiled = [0.0], [0.0]
    monkeypatch.setattr(run_logging, "compile_seconds", lambda: compiled[0])
    with run_logging.compilation_notice("[walker/smoke] "):
        jax.jit(lambda x: x * 5.0 - 1.0)(2.0)  # JAX starts compiling: the notice says so
        logger = RunLogger(tmp_path, {"robot": "walker", "preset": "smoke"},
                           clock=lambda: now[0])  # fmt: skip
        # The first chunk (3 of 30 iterations) and its evaluation: 48 s compiling, 2 s running.
        now[0], compiled[0] = 50.0, 48.0
        logger.log({"iteration": 3, "samples": 48, "chunk_s": 1.5}, 3, 30)
        now[0] = 52.0  # the next chunk: 2 s, nothing compiled
        logger.log({"iteration": 6, "samples": 96}, 6, 30)
        logger.close()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("[walker/smoke] compiling (JAX tracing and XLA;")
    assert lines[1] == "[walker/smoke] compiled in 48 s"
    assert lines[2].startswith("[walker/smoke] it 3/30") and "ETA 0:18" in lines[2]
    assert lines[3].startswith("[walker/smoke] it 6/30") and "ETA 0:16" in lines[3]
    assert len(lines) == 4
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert records[0]["compile_s"] == 48.0 and "compile_s" not in records[1]


def test_without_a_notice_nothing_is_said_about_compiling(tmp_path, capsys):
    import jax

    logger = RunLogger(tmp_path, {"robot": "walker", "preset": "smoke"})
    jax.jit(lambda x: x * 7.0)(2.0)
    logger.log({"iteration": 2, "samples": 32}, 2, 4)
    logger.close()
    (line,) = capsys.readouterr().out.splitlines()
    assert line.startswith("[walker/smoke] it 2/4 (50%)") and "compil" not in line


def test_chunk_seconds_leave_the_compilation_out(monkeypatch):
    """Rates are computed from `seconds`: the first chunk's were a fraction of the real ones."""
    from hsdjax.train import driver

    now, compiled = [0.0], [0.0]
    monkeypatch.setattr(driver, "compile_seconds", lambda: compiled[0])

    def chunk(state, length):
        if state == 0:  # the first call compiles for 40 s
            compiled[0] += 40.0
            now[0] += 40.0
        now[0] += 5.0
        return state + length, {}

    calls = driver.chunks(chunk, 0, iteration_of=int, iterations=6, chunk_iterations=3,
                          clock=lambda: now[0])  # fmt: skip
    seen = [done for _, done in calls]
    assert [d.seconds for d in seen] == [5.0, 5.0]
    assert [d.compile_seconds for d in seen] == [40.0, 0.0]


def test_the_done_line_counts_the_whole_wait(tmp_path, monkeypatch, capsys):
    """ "done in 119 s" was printed for a 161 s wall: the compilation before the loop was not
    counted."""
    import sys
    import types

    import numpy as np

    import hsdjax.train.pretrain  # noqa: F401 - the module, reached through sys.modules
    from hsdjax.cli import main
    from hsdjax.train import logging as run_logging

    compiled = [0.0]
    monkeypatch.setattr(run_logging, "compile_seconds", lambda: compiled[0])

    def pretrain(config, out_dir, resume):
        compiled[0] += 45.0
        return types.SimpleNamespace(evaluation={"success": np.zeros(31)}, wall_clock_s=999.0)

    monkeypatch.setattr(sys.modules["hsdjax.train.pretrain"], "pretrain", pretrain)
    assert main(["pretrain", "--out", str(tmp_path / "run")]) == 0
    done = capsys.readouterr().out.splitlines()[-1]
    assert done.startswith("done in ") and "(45 s of it compiling)" in done
    assert "999" not in done


def test_run_labels_name_the_run():
    from hsdjax.train import downstream
    from hsdjax.train.logging import run_label
    from hsdjax.train.pretrain import preset

    assert run_label(preset("walker", "smoke").to_json()) == "walker/smoke"
    sac = downstream.make_config("sac", task="stairs", preset="smoke").to_json()
    assert run_label(sac) == "walker/stairs sac (smoke)"
