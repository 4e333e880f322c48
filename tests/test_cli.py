"""The `hsdjax train`, `report` and `pipeline` commands: argument handling and errors, before
anything compiles (the runs themselves are tested through `hsdjax.train.downstream`)."""

from __future__ import annotations

import json

import pytest

from hsdjax.cli import main
from hsdjax.train import pipeline


def _exit_message(argv) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    return str(e.value)


def test_train_errors_name_the_bad_value(tmp_path):
    assert "needs --skills" in _exit_message(["train", "--method", "hsd3", "--out", str(tmp_path)])
    message = _exit_message(["train", "--skills", str(tmp_path), "--out", str(tmp_path)])
    assert "no exported skill" in message and str(tmp_path) in message
    message = _exit_message(["train", "--method", "sac", "--batch-size", "-3", "--out", "x"])
    assert "batch_size=-3" in message
    message = _exit_message(["train", "--method", "sac", "--subgoal-lr", "0.1", "--out", "x"])
    assert "subgoal_lr" in message  # an HSD-3 field: unknown for flat SAC
    message = _exit_message(["train", "--method", "sac", "--goal-spaces", "x", "--out", "x"])
    assert "no goal spaces" in message
    message = _exit_message(["train", "--method", "sac", "--time-budget-min", "-1", "--out", "x"])
    assert "time_budget_min=-1.0" in message


def test_train_finds_the_skill_inside_a_pretraining_run(tmp_path):
    (tmp_path / "skill").mkdir()
    (tmp_path / "skill" / "skill.json").write_text(json.dumps({}))
    from hsdjax.cli import _skill_dir

    assert _skill_dir(str(tmp_path)) == str(tmp_path / "skill")
    assert _skill_dir(str(tmp_path / "skill")) == str(tmp_path / "skill")


def test_report_without_runs_fails_clearly(tmp_path):
    message = _exit_message(["report", str(tmp_path), "--out", str(tmp_path / "r")])
    assert "no run directories" in message


def test_pipeline_presets_and_errors():
    tiny = pipeline.preset("tiny")
    assert tiny.methods == ("hsd3", "sac") and tiny.seeds == 2
    paper = pipeline.preset("paper")
    assert len(paper.tasks) == 7 and len(paper.methods) == 5
    assert paper.pretrain_config().preset == "paper"
    assert paper.train_config("stairs", "sd_star", "skills").run.preset == "paper"
    with pytest.raises(ValueError, match="unknown pipeline preset 'huge'"):
        pipeline.preset("huge")
    with pytest.raises(ValueError, match=r"unknown task\(s\) \['ladder'\]"):
        pipeline.preset("tiny", tasks=("ladder",))
    assert "unknown method(s) ['ppo']" in _exit_message(["pipeline", "--methods", "hsd3,ppo"])
    gpu = pipeline.preset("gpu", train_time_budget_min=2.5)
    assert gpu.train_config("stairs", "sac", None).time_budget_min == 2.5
    assert pipeline.preset("gpu").train_config("hurdles", "hsd3", "s").time_budget_min == 10.0


def test_pipeline_continues_runs_stopped_by_their_time_budget(tmp_path):
    assert not pipeline._finished(tmp_path)  # nothing there yet
    final = tmp_path / "final_evaluation.json"
    final.write_text(json.dumps({"stopped_by_time_budget": True}))
    assert not pipeline._finished(tmp_path)
    final.write_text(json.dumps({"stopped_by_time_budget": False}))
    assert pipeline._finished(tmp_path)
