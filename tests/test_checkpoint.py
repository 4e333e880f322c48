"""Damaged run files on disk: exported skills and checkpoints that cannot be read must fail in
one message naming the file (and what was expected), before anything compiles."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hsdjax.agents.skill import POLICY_FILE, SKILL_FILE, load_skill
from hsdjax.cli import main

SKILL = Path(__file__).parents[1] / "docs/results/walker_cpu_skill/skill"  # a Walker skill


def _exit_message(argv) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    return str(e.value)


@pytest.fixture
def skill_copy(tmp_path) -> Path:
    """A pre-training run directory holding a copy of the Walker skill in skill/."""
    shutil.copytree(SKILL, tmp_path / "run" / "skill")
    return tmp_path / "run"


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def test_load_skill_takes_the_run_directory_as_skills_does(skill_copy):
    skill = load_skill(skill_copy)
    assert skill.config["robot"] == "walker"
    assert load_skill(skill_copy / "skill").obs_size == skill.obs_size


def test_a_truncated_skill_json_names_the_file(skill_copy):
    _cut(skill_copy / "skill" / SKILL_FILE)
    with pytest.raises(ValueError) as e:
        load_skill(skill_copy / "skill")
    assert str(skill_copy / "skill" / SKILL_FILE) in str(e.value)
    assert "not valid JSON" in str(e.value)


def test_a_truncated_policy_names_the_file(skill_copy):
    _cut(skill_copy / "skill" / POLICY_FILE)
    with pytest.raises(ValueError) as e:
        load_skill(skill_copy / "skill")
    assert str(skill_copy / "skill" / POLICY_FILE) in str(e.value)
    assert "msgpack" in str(e.value) and "parameters" in str(e.value)


def test_a_skill_json_without_a_field_names_the_file_and_field(skill_copy):
    path = skill_copy / "skill" / SKILL_FILE
    config = json.loads(path.read_text())
    del config["network"]
    path.write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"skill\.json is not a complete skill description "
                                         r"\(no field 'network'\)"):  # fmt: skip
        load_skill(path.parent)
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="holds a list"):
        load_skill(path.parent)


def test_train_with_a_truncated_skill_says_which_file(skill_copy, tmp_path):
    _cut(skill_copy / "skill" / SKILL_FILE)
    argv = ["train", "--skills", str(skill_copy), "--out", str(tmp_path / "out")]
    message = _exit_message(argv)
    assert message.startswith("hsdjax train: ")
    assert str(skill_copy / "skill" / SKILL_FILE) in message and "not valid JSON" in message
    assert not (tmp_path / "out").exists()


# -- checkpoints that cannot be read --------------------------------------------------------

LEAVES = 60  # a state of many leaves: orbax reads them in parallel, each read failing


def _tree(value: float) -> dict:
    import jax.numpy as jnp

    return {f"x{i}": jnp.full((4, 3), value) for i in range(LEAVES)}


def _save_steps(directory: Path, steps, config: dict) -> None:
    from hsdjax.train.checkpoint import Checkpointer

    with Checkpointer(directory) as ckpt:
        for s in steps:
            ckpt.save(s, _tree(float(s)), config)


def _cut_manifests(directory: Path, steps) -> None:
    for s in steps:
        manifest = directory / str(s) / "state" / "manifest.ocdbt"
        assert manifest.is_file()
        manifest.write_bytes(manifest.read_bytes()[:10])


def _run(code_or_argv: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("HSDJAX_TRACEBACK", None)
    return subprocess.run([sys.executable, *code_or_argv], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip


def test_resume_with_every_checkpoint_unreadable_fails_in_one_line(tmp_path):
    """It was 1,466 lines of stderr after the run compiled: 233 tracebacks from orbax's
    threads, the real message inside an uncaught one. Now one line, exit 1, before compiling."""
    from hsdjax.train.pretrain import preset

    run = tmp_path / "run"
    (run / "config.json").parent.mkdir()
    (run / "config.json").write_text("{}")
    _save_steps(run / "checkpoints", [2, 3], preset("walker", "smoke").to_json())
    _cut_manifests(run / "checkpoints", [2, 3])
    out = _run(["-m", "hsdjax.cli", "pretrain", "--resume", "--out", str(run)])
    assert out.returncode == 1
    assert out.stderr.count("\n") == 1, out.stderr[:3000]
    assert out.stderr.startswith(f"hsdjax pretrain: no checkpoint in {run / 'checkpoints'} "
                                 "could be restored (tried steps [3, 2])")  # fmt: skip
    assert "tensorstore_spec" not in out.stderr


def test_a_restore_of_unreadable_checkpoints_is_quiet(tmp_path):
    """From Python: a CheckpointError (an OSError) and no tracebacks from orbax's threads."""
    _save_steps(tmp_path, [3, 6], {})
    _cut_manifests(tmp_path, [3, 6])
    code = textwrap.dedent(f"""
        import jax.numpy as jnp
        from hsdjax.train.checkpoint import Checkpointer, CheckpointError
        ckpt = Checkpointer({str(tmp_path)!r})
        try:
            ckpt.restore({{f"x{{i}}": jnp.zeros((4, 3)) for i in range({LEAVES})}})
        except CheckpointError as e:
            print("refused:", e)
        ckpt.close()
    """)  # fmt: skip
    out = _run(["-c", code])
    assert out.returncode == 0 and out.stderr == "", out.stderr[:3000]
    assert out.stdout.startswith(f"refused: no checkpoint in {tmp_path} could be restored "
                                 "(tried steps [6, 3]): step 6 (ValueError: ")  # fmt: skip
    assert "tensorstore_spec" not in out.stdout and out.stdout.count("\n") == 1


# orbax's failed read leaves tensorstore callbacks for its closed event loop: noise, not errors.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_one_unreadable_checkpoint_falls_back_with_a_short_warning(tmp_path):
    import numpy as np

    from hsdjax.train.checkpoint import Checkpointer

    _save_steps(tmp_path, [3, 6], {"step": 6})
    _cut_manifests(tmp_path, [6])
    with Checkpointer(tmp_path) as ckpt:
        ckpt.require_readable()  # step 3 is
        with pytest.warns(UserWarning) as caught:
            restored = ckpt.restore(_tree(0.0))
        assert ckpt.restored_step == 3 and float(np.asarray(restored["x0"])[0, 0]) == 3.0
    (warning,) = caught
    message = str(warning.message)
    assert message.startswith(f"could not restore the checkpoint in {tmp_path} at step 6 (")
    assert message.endswith("; falling back to step 3") and "\n" not in message
    assert "tensorstore_spec" not in message and len(message) < 700
