"""Damaged run files on disk: exported skills and checkpoints that cannot be read must fail in
one message naming the file (and what was expected), before anything compiles."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from hsdjax.cli import main
from hsdjax.train.checkpoint import POLICY_FILE, SKILL_FILE, load_skill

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
