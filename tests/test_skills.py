"""hsdjax.skills: finding, loading and choosing the shipped skills, and bfloat16 weights."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import skills
from hsdjax.agents.skill import POLICY_FILE, SKILL_FILE, load_skill, write_skill
from hsdjax.cli import main


def _ship(skill_dir, root, robot="walker", dtype="float32"):
    """Lays `skill_dir` out as skills/<robot>/ with the writer experiments/ship_skill.py uses."""
    dest = write_skill(root / robot, load_skill(skill_dir), dtype)
    (dest / "final_evaluation.json").write_text(json.dumps({"success_mean": 0.25}))
    return dest


def test_no_shipped_skill_names_the_way_to_make_one(tmp_path, monkeypatch):
    monkeypatch.setattr(skills, "_ROOT", tmp_path)
    assert skills.shipped() == ()
    with pytest.raises(ValueError, match="no shipped skill for the humanoid.*hsdjax pretrain "
                                         "--robot humanoid"):  # fmt: skip
        skills.path("humanoid")
    with pytest.raises(ValueError, match=r"unknown robot 'cheetah'; valid robots: \['walker'"):
        skills.load("cheetah")
    # hsdjax train without --skills says the same, before anything is built
    with pytest.raises(SystemExit, match="no shipped skill for the walker"):
        main(["train", "--method", "hsd3", "--out", str(tmp_path / "run")])


def test_shipped_skill_loads_and_is_the_train_default(skill_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(skills, "_ROOT", tmp_path)
    dest = _ship(skill_dir, tmp_path)
    assert skills.shipped() == ("walker",)
    loaded, original = skills.load("walker"), load_skill(skill_dir)
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(original.params), strict=True):
        np.testing.assert_array_equal(a, b)
    assert skills.evaluation("walker")["success_mean"] == 0.25
    from hsdjax.cli import _shipped_skill

    assert _shipped_skill("walker") == str(dest)
    line = capsys.readouterr().out
    assert "using the shipped walker skill" in line and "mean success 0.25" in line


def test_bfloat16_weights_load_as_float32(skill_dir, tmp_path):
    dest = _ship(skill_dir, tmp_path, dtype="bfloat16")
    original, half = load_skill(skill_dir), load_skill(dest)
    assert (dest / POLICY_FILE).stat().st_size < 0.6 * (skill_dir / POLICY_FILE).stat().st_size
    for a, b in zip(jax.tree.leaves(half.params), jax.tree.leaves(original.params), strict=True):
        assert a.dtype == jnp.float32
        np.testing.assert_array_equal(a, np.asarray(b, jnp.bfloat16).astype(np.float32))
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, original.obs_size))
    np.testing.assert_allclose(half.act(obs), original.act(obs), atol=0.02)


def test_a_skill_declaring_another_weight_dtype_is_refused(skill_dir, tmp_path):
    dest = _ship(skill_dir, tmp_path)
    meta = json.loads((dest / SKILL_FILE).read_text())
    meta["network"]["param_dtype"] = "float16"
    (dest / SKILL_FILE).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="param_dtype='float16'; valid: float32, bfloat16"):
        load_skill(dest)
