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
