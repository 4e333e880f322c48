"""Every configuration field explains itself in --help: its docstring and its preset values."""

from __future__ import annotations

import contextlib
import dataclasses
import io

import pytest

from hsdjax.cli import main
from hsdjax.train.config_docs import field_docs, preset_values
from hsdjax.train.flat_sac import FlatSACConfig
from hsdjax.train.hsd3 import HSD3TrainConfig
from hsdjax.train.pretrain import SkillPretrainConfig
from hsdjax.train.pretrain import preset as pretrain_preset


@pytest.mark.parametrize("cls", [SkillPretrainConfig, HSD3TrainConfig, FlatSACConfig])
def test_every_field_has_a_docstring(cls):
    docs = field_docs(cls)
    missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
    assert not missing, f"{cls.__name__} fields without a docstring: {missing}"


def test_preset_values_group_presets_and_split_robots():
    presets = {n: (lambda robot, n=n: pretrain_preset(robot, n)) for n in ("paper", "fast")}
    assert preset_values("actor_lr", presets) == "paper: 0.0001; fast: 0.001"
    assert preset_values("num_envs", presets) == "paper: walker 20 / humanoid 40; fast: 4096"


def _help(command: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main([command, "--help"])
    return " ".join(out.getvalue().split())


def test_help_says_what_each_option_is_and_its_preset_values():
    text = _help("pretrain")
    assert "Adam learning rate of the skill policy (published 1e-4; Table 3: 1e-3)." in text
    assert "Presets: paper, paper_parallel, smoke: 0.0001; fast: 0.001." in text
    assert "preset value by default" not in text
    text = _help("train")
    # a field of both HSD-3 and SAC, with other preset values in each
    assert "HSD-3/SD/HSD-Bandit presets: paper, parallel, smoke: 0.0001. SAC presets:" in text
