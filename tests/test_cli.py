"""The `hsdjax train`, `report` and `pipeline` commands: argument handling and errors, before
anything compiles (the runs themselves are tested through `hsdjax.train.downstream`)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest

from hsdjax.cli import main
from hsdjax.train import downstream, pipeline


def _exit_message(argv, status: int | None = None) -> str:
    """What a failing command says: SystemExit's message (status 1), or for a usage error the
    line argparse's way prints to stderr (status 2); `status`: the exit status it must have."""
    err = io.StringIO()
    with pytest.raises(SystemExit) as e, contextlib.redirect_stderr(err):
        main(argv)
    if isinstance(e.value.code, int):
        message, code = err.getvalue(), e.value.code
    else:
        message, code = str(e.value), 1
    assert status is None or code == status, (code, message)
    return message


def test_train_errors_name_the_bad_value(tmp_path):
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
    # An empty list is refused, not taken for the method's default (as pipeline's --tasks)
    argv = ["train", "--skills", SKILL, "--goal-spaces", ",", "--out", str(tmp_path)]
    assert "no goal spaces given (--goal-spaces ',')" in _exit_message(argv)


def test_train_finds_the_skill_inside_a_pretraining_run(tmp_path):
    (tmp_path / "skill").mkdir()
    (tmp_path / "skill" / "skill.json").write_text(json.dumps({}))
    from hsdjax.cli import _skill_dir

    assert _skill_dir(str(tmp_path)) == str(tmp_path / "skill")
    assert _skill_dir(str(tmp_path / "skill")) == str(tmp_path / "skill")


def test_report_without_runs_fails_clearly(tmp_path):
    message = _exit_message(["report", str(tmp_path), "--out", str(tmp_path / "r")])
    assert "no run directories" in message and "pre-training" not in message
    pretraining = tmp_path / "skills"  # what `hsdjax pretrain --out` leaves
    pretraining.mkdir()
    (pretraining / "config.json").write_text(json.dumps({"robot": "walker", "preset": "smoke"}))
    (pretraining / "metrics.jsonl").write_text("")
    message = _exit_message(["report", str(pretraining), "--out", str(tmp_path / "r")])
    assert "report takes `hsdjax train` runs" in message


def test_pipeline_presets_and_errors():
    tiny = pipeline.preset("tiny")
    assert tiny.methods == ("hsd3", "sac") and tiny.seeds == 2
    paper = pipeline.preset("paper")
    assert len(paper.tasks) == 7 and paper.methods == downstream.METHODS  # SE included
    assert paper.pretrain_config().preset == "paper"
    assert paper.train_config("stairs", "sd_star", "skills").run.preset == "paper"
    # The paper's seeds, SD* in stages that together sweep every goal space once.
    from hsdjax import goal_spaces as gs

    for robot, seeds, stages in (("walker", 9, 4), ("humanoid", 3, 8)):
        config = pipeline.preset("paper", robot=robot)
        assert config.seeds == seeds
        sd_star = {d.name: c for d, c in config.train_configs(Path("o")).items()
                   if c.method == "sd_star" and c.run.task == "gaps"}  # fmt: skip
        assert sorted(sd_star) == [f"gaps-sd_star-{i}of{stages}" for i in range(1, stages + 1)]
        space = gs.walker_goal_space() if robot == "walker" else gs.humanoid_goal_space()
        swept = [g for c in sd_star.values() for g in c.goal_spaces]
        assert sorted(swept) == sorted(gs.subset_names(space))
        assert max(len(c.runs()) for c in sd_star.values()) <= 72
    whole = pipeline.preset("paper", sd_star_spaces_per_stage=0).train_configs(Path("o"))
    assert len(whole[Path("o/gaps-sd_star")].runs()) == 31 * 9
    with pytest.raises(ValueError, match="sd_star_spaces_per_stage=-1 must be"):
        pipeline.preset("tiny", sd_star_spaces_per_stage=-1)
    with pytest.raises(ValueError, match="unknown pipeline preset 'huge'"):
        pipeline.preset("huge")
    with pytest.raises(ValueError, match=r"unknown task\(s\) \['ladder'\]"):
        pipeline.preset("tiny", tasks=("ladder",))
    assert "unknown method(s) ['ppo']" in _exit_message(["pipeline", "--methods", "hsd3,ppo"])
    message = _exit_message(["pipeline", "--train-time-budget-min", "-1"])
    assert "train_time_budget_min=-1.0 (--train-time-budget-min) must be" in message
    gpu = pipeline.preset("gpu", train_time_budget_min=2.5)
    assert gpu.train_config("stairs", "sac", None).time_budget_min == 2.5
    assert pipeline.preset("gpu").train_config("hurdles", "hsd3", "s").time_budget_min == 10.0


def test_pipeline_train_overrides_and_empty_lists(monkeypatch, tmp_path):
    seen = []
    monkeypatch.setattr(pipeline, "run_pipeline", lambda config, out: seen.append(config))
    main(["pipeline", "--preset", "paper", "--train-override", "buffer_size=300000",
          "--train-override", "storage_dtype=bfloat16", "--out", str(tmp_path)])  # fmt: skip
    (config,) = seen
    for method in ("sd_star", "sac"):
        run = config.train_config("hurdles", method, "s").run
        assert (run.buffer_size, run.storage_dtype, run.preset) == (300000, "bfloat16", "paper")
    message = _exit_message(["pipeline", "--train-override", "buffer_size", "--out", "x"])
    assert "--train-override expects NAME=VALUE, got 'buffer_size'" in message
    assert "unknown config field(s) ['bogus']" in _exit_message(
        ["pipeline", "--train-override", "bogus=1", "--out", "x"]
    )
    # A field the pipeline sets itself is refused with the option that sets it (it was a
    # TypeError from make_config's duplicate keyword)
    message = _exit_message(["pipeline", "--train-override", "seeds=3", "--out", "x"])
    assert "train_overrides ['seeds']" in message and "--seeds" in message
    message = _exit_message(["pipeline", "--train-override", "method=sd", "--out", "x"])
    assert "train_overrides ['method']" in message and "--methods" in message
    with pytest.raises(ValueError, match=r"pretrain_overrides \['robot'\].*--robot"):
        pipeline.preset("tiny", pretrain_overrides=(("robot", "humanoid"),))
    # An empty list is refused, not taken for the preset's
    assert "no tasks given" in _exit_message(["pipeline", "--tasks", "", "--out", "x"])
    assert "no methods given" in _exit_message(["pipeline", "--methods", ",", "--out", "x"])


def test_pipeline_continues_runs_stopped_by_their_time_budget(tmp_path):
    assert not pipeline._finished(tmp_path)  # nothing there yet
    final = tmp_path / "final_evaluation.json"
    final.write_text(json.dumps({"stopped_by_time_budget": True}))
    assert not pipeline._finished(tmp_path)
    final.write_text(json.dumps({"stopped_by_time_budget": False}))
    assert pipeline._finished(tmp_path)


SKILL = str(Path(__file__).parents[1] / "docs/results/walker_cpu_skill")  # a Walker skill


@pytest.mark.parametrize(
    "argv, words",
    [
        (["train", "--method", "sac", "--env", "foo=1"], ["unknown override(s) ['foo']"]),
        (["train", "--method", "sac", "--env", "spacing=abc"], ["spacing='abc'", "tuple of 2"]),
        (["train", "--method", "sac", "--env", "episode_length=1.5"], ["episode_length=1.5"]),
        (["train", "--method", "sac", "--env", "spacing=(4.0,1.0)"], ["spacing=(4.0, 1.0)"]),
        (["pretrain", "--env", "ctrl_cost=abc"], ["ctrl_cost='abc'", "a number"]),
        (["pretrain", "--env", "ctrl_cost=nan"], ["ctrl_cost='nan'"]),
        (["pretrain", "--env", "subsets=5"], ["subsets=5", "0=height"]),
        (["pretrain", "--discount", "abc"], ["discount='abc'"]),
        (["pretrain", "--tau", "True"], ["tau=True"]),
        (["train", "--method", "hsd3", "--skills", SKILL, "--tau", "True"], ["tau", "True"]),
        (["train", "--method", "sac", "--forward-bonus", "abc"], ["forward_bonus='abc'"]),
        (["train", "--method", "hsd3", "--skills", SKILL, "--batch-size", "1000000"],
         ["batch_size=1000000 exceeds buffer_size"]),
        (["train", "--method", "sac", "--resume"], ["--resume: no checkpoint found"]),
        (["pretrain", "--resume"], ["--resume: no checkpoint found"]),
        (["train", "--skills", SKILL, "--robot", "humanoid"], ["skill is for robot 'walker'"]),
        (["train", "--method", "sac", "--skills", SKILL], ["trains without skills"]),
        (["pretrain", "--iterations", "1.5"], ["iterations=1.5"]),
        (["render", "--width", "0", "--out", "never.png"], ["width=0", ">= 1"]),
        (["render", "--overview", "--height", "-2", "--out", "never.png"], ["height=-2"]),
        (["rollout", "--envs", "0"], ["--envs 0"]),
        (["rollout", "--steps", "-1"], ["--steps -1"]),
        # PRNGKey keeps 32 bits of a seed (2**32 is seed 0 again) and overflows from 2**63
        (["train", "--method", "sac", "--seed", str(2**63)], [f"seed={2**63}", "2**32"]),
        (["train", "--method", "sac", "--seed", str(2**32)], [f"seed={2**32}", "2**32"]),
        (["train", "--method", "sac", "--seed", str(2**32 - 1), "--seeds", "2"],
         ["seed + seeds - 1 = 4294967296"]),
        (["pretrain", "--seed", str(2**32)], [f"seed={2**32}", "2**32"]),
        (["rollout", "--seed", str(2**63)], [f"--seed={2**63}", "2**32"]),
        (["render", "--seed", str(2**63), "--out", "never.gif"], [f"seed={2**63}", "2**32"]),
    ],
)  # fmt: skip
def test_bad_input_exits_with_a_message_before_anything_compiles(tmp_path, argv, words):
    """Each ends in one line naming the bad value, and leaves no run directory behind."""
    out = tmp_path / "run"
    needs_out = argv[0] in ("train", "pretrain")
    message = _exit_message(argv + (["--out", str(out)] if needs_out else []))
    for w in words:
        assert w in message
    assert not out.exists()


def test_values_parse_as_python_literals_and_booleans_in_any_case():
    from hsdjax.cli import _parse_value

    assert _parse_value("false") is False and _parse_value("True") is True
    assert _parse_value("0.9,1.2") == (0.9, 1.2) and _parse_value("None") is None
    assert _parse_value("float32") == "float32"


def test_a_new_run_refuses_a_directory_that_holds_one(tmp_path):
    (tmp_path / "metrics.jsonl").write_text("{}\n")
    # Stopped before its first checkpoint: neither continued nor silently appended to.
    message = _exit_message(["train", "--method", "sac", "--out", str(tmp_path)])
    assert "(metrics.jsonl)" in message and "before its first checkpoint" in message
    assert f"delete {tmp_path}" in message
    message = _exit_message(["train", "--method", "sac", "--resume", "--out", str(tmp_path)])
    assert "--resume" in message and "before its first checkpoint" in message
    (tmp_path / "checkpoints" / "12").mkdir(parents=True)
    message = _exit_message(["train", "--method", "sac", "--out", str(tmp_path)])
    assert "already holds a run (metrics.jsonl, checkpoints)" in message
    assert "pass --resume" in message
    afile = tmp_path / "afile"
    afile.write_text("")
    assert "is a file" in _exit_message(["pretrain", "--out", str(afile)])


def test_train_env_overrides_go_on_top_of_the_presets(tmp_path, monkeypatch):
    """`--env` adds to the preset's environment settings (smoke: 20-step episodes), as in
    `hsdjax pretrain`; it used to replace them, and smoke episodes became 1,000 steps."""
    import types

    from hsdjax.train import downstream

    seen = []
    fake = lambda config, **kwargs: seen.append(config) or types.SimpleNamespace(evaluations=[])  # noqa: E731
    monkeypatch.setattr(downstream, "train", fake)
    out = str(tmp_path / "run")
    assert main(["train", "--method", "sac", "--out", out]) == 0
    assert dict(seen[-1].run.env_overrides) == {"episode_length": 20}
    assert main(["train", "--method", "sac", "--env", "num_obstacles=3", "--out", out]) == 0
    assert dict(seen[-1].run.env_overrides) == {"episode_length": 20, "num_obstacles": 3}
    assert main(["train", "--method", "sac", "--env", "episode_length=50", "--out", out]) == 0
    assert dict(seen[-1].run.env_overrides) == {"episode_length": 50}
    assert "hsdjax train: error: --env expects NAME=VALUE" in _exit_message(
        ["train", "--method", "sac", "--env", "episode_length", "--out", out], status=2
    )


def test_pipeline_refuses_stages_made_with_other_settings(tmp_path, monkeypatch):
    """Started again with --seeds 2, a pipeline whose finished SAC stage had 1 seed must stop
    and say so before anything runs (it used to report the 1-seed run as the 2-seed one)."""

    def nothing_may_run(*args, **kwargs):
        raise AssertionError("a stage ran")

    monkeypatch.setattr(pipeline, "pretrain", nothing_may_run)
    monkeypatch.setattr(pipeline.downstream, "train", nothing_may_run)
    one_seed = pipeline.preset("tiny", tasks=("pole_balance",), methods=("sac",), seeds=1)
    (tmp_path / "skills" / "skill").mkdir(parents=True)
    (tmp_path / "skills" / "skill" / "skill.json").write_text("{}")
    stage = tmp_path / "pole_balance-sac"
    stage.mkdir()
    saved = one_seed.train_config("pole_balance", "sac", None).to_json()
    (stage / "config.json").write_text(json.dumps(saved, default=str))
    (stage / "final_evaluation.json").write_text("{}")
    two_seeds = dataclasses.replace(one_seed, seeds=2)
    # (`runs`, derived from the seeds, differs too.)
    with pytest.raises(ValueError, match=r"pole_balance-sac was made with other settings "
                                         r"\(fields \['runs', 'seeds'\]\)"):  # fmt: skip
        pipeline.run_pipeline(two_seeds, tmp_path, progress=False)
    # Another time budget is no other setting for a finished stage: it is skipped.
    reported = []

    def fake_report(runs, out, **kwargs):
        reported.append(kwargs)
        return {"table": str(out / "t.md")}

    monkeypatch.setattr(pipeline, "report", fake_report)
    later = dataclasses.replace(one_seed, train_time_budget_min=5.0)
    assert pipeline.run_pipeline(later, tmp_path, progress=False)["table"].endswith("t.md")
    # Time budgets stop methods at different samples: the table compares them at equal ones.
    assert reported == [{"equal_samples": True}]
    assert pipeline.run_pipeline(one_seed, tmp_path, progress=False)["table"].endswith("t.md")
    assert reported[-1] == {"equal_samples": False}


def test_pipeline_restarts_a_stage_stopped_before_its_first_checkpoint(tmp_path):
    stage = tmp_path / "hurdles-sac"
    stage.mkdir()
    (stage / "metrics.jsonl").write_text("{}\n")
    assert not pipeline._resume(stage) and not stage.exists()
    (stage / "checkpoints" / "12").mkdir(parents=True)
    assert pipeline._resume(stage) and stage.exists()


def test_report_rejects_a_missing_path_and_a_bad_sample_count(tmp_path):
    missing = str(tmp_path / "nowhere")
    assert "no such file or directory" in _exit_message(["report", missing, "--out", "r"])
    message = _exit_message(["report", str(tmp_path), "--out", "r", "--at-samples", "nan"])
    assert "at_samples=nan" in message
    afile = tmp_path / "afile"
    afile.write_text("")
    message = _exit_message(["report", str(tmp_path), "--out", str(afile)])
    assert "is a file" in message and str(afile) in message


def test_integer_options_take_integral_floats():
    import argparse

    from hsdjax.cli import _config_options
    from hsdjax.train.pretrain import SkillPretrainConfig, preset

    parser = argparse.ArgumentParser()
    presets = {"smoke": lambda robot: preset(robot, "smoke")}
    _config_options(parser, (SkillPretrainConfig, presets, "pretrain"))
    args = parser.parse_args(["--iterations", "1e6", "--batch-size", "2.5", "--discount", "1e0"])
    assert args.iterations == 1_000_000 and type(args.iterations) is int
    assert args.batch_size == 2.5  # not integral: left for the config's check to name
    assert type(args.discount) is float  # a float field keeps its float


def test_top_level_help_lists_the_commands_without_importing_jax():
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from hsdjax.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('jax' in sys.modules, 'mujoco' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "pretrain" in out.stdout and "render" in out.stdout
    assert out.stdout.strip().endswith("False False")


def test_a_command_help_shows_its_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["rollout", "--help"])
    text = capsys.readouterr().out
    assert "parallel environments (default: 64)" in text


def test_hsdjax_traceback_shows_the_error_itself(tmp_path, monkeypatch):
    missing = str(tmp_path / "nowhere")
    monkeypatch.setenv("HSDJAX_TRACEBACK", "1")
    with pytest.raises(ValueError, match="no such file or directory"):
        main(["report", missing, "--out", str(tmp_path / "r")])


def test_a_usage_error_is_one_line_naming_the_value_and_the_choices(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "--method", "sac", "--task", "ladder", "--out", "never"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'ladder'" in err and "'hurdles'" in err
    assert err.startswith("hsdjax train: error:") and "hsdjax train --help" in err


def test_a_new_run_refuses_a_directory_of_other_files(tmp_path):
    """A run would write config.json, metrics.jsonl, tb/ and checkpoints/ among them."""
    from hsdjax.train.checkpoint import check_run_dir

    mine = tmp_path / "mine"
    (mine / "data").mkdir(parents=True)
    (mine / "notes.txt").write_text("mine")
    for command in (["train", "--method", "sac"], ["pretrain"]):
        message = _exit_message([*command, "--out", str(mine)])
        assert f"--out {mine} is not empty and holds no hsdjax run (data, notes.txt)" in message
    assert sorted(p.name for p in mine.iterdir()) == ["data", "notes.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    check_run_dir(empty, resume=False)
    (empty / "tb").mkdir()  # leftovers of a run (an interrupted build) do not block a new one
    check_run_dir(empty, resume=False)


def test_a_run_stopped_early_among_user_files_is_not_advised_deleted_whole(tmp_path):
    out = tmp_path / "run"
    (out / "tb").mkdir(parents=True)
    (out / "metrics.jsonl").write_text("{}\n")
    (out / "config.json").write_text("{}")
    (out / "my_video.mp4").write_bytes(b"")
    for resume in ([], ["--resume"]):
        message = _exit_message(["train", "--method", "sac", *resume, "--out", str(out)])
        assert "before its first checkpoint" in message
        assert f"delete {out} to" not in message
        assert f"delete its files in {out} (config.json, metrics.jsonl, tb)" in message
        assert "hsdjax did not write (my_video.mp4)" in message
    # The pipeline restarting such a stage removes the run's files only.
    assert not pipeline._resume(out)
    assert [p.name for p in out.iterdir()] == ["my_video.mp4"]
    message = _exit_message(["train", "--method", "sac", "--out", str(out)])
    assert "holds no hsdjax run (my_video.mp4)" in message


# -- runs that are complete, of the other command, interrupted; exit statuses ----------------


def _checkpointed_run(run: Path, step: int, config_json: dict) -> Path:
    from hsdjax.train.checkpoint import Checkpointer

    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(config_json))
    with Checkpointer(run / "checkpoints") as ckpt:
        ckpt.save(step, {"iteration": np.int32(step), "w": np.zeros(3, np.float32)}, config_json)
    return run


def _sac_config():
    from hsdjax.train import downstream

    return downstream.make_config("sac", preset="smoke")  # what `hsdjax train --method sac` runs


def test_resume_of_a_complete_run_says_so_and_leaves_it(tmp_path, capsys):
    from hsdjax.train.pretrain import preset

    config = preset("walker", "smoke")
    run = _checkpointed_run(tmp_path / "skills", config.iterations, config.to_json())
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    assert main(["pretrain", "--resume", "--out", str(run)]) == 0
    out = capsys.readouterr().out
    assert f"hsdjax pretrain: {run} is complete: its checkpoint is at iteration 6 of 6" in out
    assert "a larger --iterations continues it" in out
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*")} == before  # nothing rewritten
    sac = _sac_config()
    task = _checkpointed_run(tmp_path / "sac", sac.run.iterations, sac.to_json())
    assert main(["train", "--method", "sac", "--resume", "--out", str(task)]) == 0
    assert f"{task} is complete" in capsys.readouterr().out
    assert not (task / "metrics.jsonl").exists()


def test_resume_with_the_other_command_names_the_kind_of_run(tmp_path):
    from hsdjax.train.pretrain import preset

    skills = _checkpointed_run(tmp_path / "skills", 3, preset("walker", "smoke").to_json())
    message = _exit_message(["train", "--method", "sac", "--resume", "--out", str(skills)], 1)
    assert f"{skills} holds a skill pre-training run" in message and "not a task run" in message
    assert "different configuration" not in message
    task = _checkpointed_run(tmp_path / "sac", 3, _sac_config().to_json())
    message = _exit_message(["pretrain", "--resume", "--out", str(task)], 1)
    assert f"{task} holds a task run (sac on hurdles" in message
    assert "not a skill pre-training run" in message


def test_an_interrupt_is_one_line_saying_where_the_last_checkpoint_is(tmp_path, monkeypatch):
    import sys

    import hsdjax.train.pretrain  # noqa: F401 - the module, reached through sys.modules

    def interrupted(config, out_dir, resume):
        raise KeyboardInterrupt

    monkeypatch.setattr(sys.modules["hsdjax.train.pretrain"], "pretrain", interrupted)
    from hsdjax.train.pretrain import preset

    run = _checkpointed_run(tmp_path / "run", 3, preset("walker", "smoke").to_json())
    message = _exit_message(["pretrain", "--resume", "--out", str(run)], status=130)
    assert message == (f"hsdjax pretrain: interrupted; the last checkpoint in {run} is "
                       "iteration 3: --resume continues from it\n")  # fmt: skip
    fresh = tmp_path / "fresh"
    message = _exit_message(["pretrain", "--out", str(fresh)], status=130)
    assert message.endswith(f"nothing was written to {fresh} yet: the same command starts it "
                            "again\n")  # fmt: skip
    (fresh / "checkpoints").mkdir(parents=True)  # a run interrupted before its first save
    (fresh / "metrics.jsonl").write_text("{}\n")
    message = _exit_message(["pretrain", "--out", str(fresh)], status=130)
    assert f"no checkpoint in {fresh} yet, so nothing to resume: delete {fresh}" in message


def test_exit_status_is_2_for_usage_and_1_for_everything_else(capsys):
    usage = [
        ["train", "--method", "sac", "--task", "ladder", "--out", "never"],  # argparse's
        ["train", "--method", "sac", "--env", "episode_length", "--out", "never"],
        ["train", "--method", "sac", "--skills", SKILL, "--out", "never"],
        ["pipeline", "--train-override", "buffer_size", "--out", "never"],
        ["render", "--overview", "--task", "gaps", "--out", "never.png"],
        ["render", "--episode", "3", "--out", "never.png"],
    ]
    for argv in usage:
        message = _exit_message(argv, status=2)
        assert message.startswith(f"hsdjax {argv[0]}: error: ") and message.count("\n") == 1
        assert message.endswith(f"(see hsdjax {argv[0]} --help)\n")
    for argv in (["train", "--method", "sac", "--batch-size", "-3", "--out", "never"],
                 ["report", "nowhere", "--out", "never"], ["rollout", "--envs", "0"]):  # fmt: skip
        assert _exit_message(argv, status=1).startswith(f"hsdjax {argv[0]}: ")
    assert not Path("never").exists()
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "exit status: 0 done" in text and "2 a usage error" in text
    assert "1 any other error" in text and "130 interrupted (Ctrl-C)" in text


def test_version(capsys):
    import hsdjax

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out == f"hsdjax {hsdjax.__version__}\n"
