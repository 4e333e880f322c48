"""Pre-trained skills shipped with the package: `load("walker")` returns the Walker's skill policy.

The files live in the repository's top-level `skills/<robot>/` (`hsdjax/_skills` links there, so
a wheel or a non-editable install carries them, as it does the MJCF): the exported `skill.json`
and `policy.msgpack` of a pre-training run, its `final_evaluation.json` (success, final distance
and controllability per goal space, 50 goals each) and `config.json`. `skills/README.md` says how
each was trained and what it reaches; `hsdjax.agents.skill` reads them.
"""

from __future__ import annotations

import json
from pathlib import Path

from hsdjax import envs as envs_lib

_ROOT = Path(__file__).resolve().parent / "_skills"


def shipped() -> tuple[str, ...]:
    """The robots that have a shipped skill."""
    return tuple(r for r in envs_lib.ROBOTS if (_ROOT / r / "skill.json").is_file())


def path(robot: str) -> Path:
    """The directory of `robot`'s shipped skill; ValueError naming the valid robots if none."""
    if robot not in envs_lib.ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; valid robots: {list(envs_lib.ROBOTS)}")
    d = _ROOT / robot
    if not (d / "skill.json").is_file():
        raise ValueError(
            f"no shipped skill for the {robot} (shipped: {list(shipped()) or 'none'}): pre-train "
            f"one with `hsdjax pretrain --robot {robot} --out DIR` and pass --skills DIR"
        )
    return d


def load(robot: str):
    """`robot`'s shipped skill as a `hsdjax.agents.skill.Skill` (deterministic policy)."""
    from hsdjax.agents.skill import load_skill

    return load_skill(path(robot))


def evaluation(robot: str) -> dict:
    """The shipped skill's final evaluation: success, final distance and controllability per
    goal space (`per_goal_space`, keyed by names such as "x+pitch")."""
    return json.loads((path(robot) / "final_evaluation.json").read_text())
