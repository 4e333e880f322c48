"""Environments: `make(robot, task, **overrides)` builds one; `ROBOTS` and `TASKS` list them.

env = hsdjax.envs.make("walker", "pretrain", horizon=50)
state = jax.jit(env.reset)(key)
state = jax.jit(env.step)(state, action)
"""

from __future__ import annotations

import dataclasses

from hsdjax.envs.core import EnvSpec, Observation, RobotEnv, State, refresh_initial_states
from hsdjax.envs.pretrain import PretrainConfig, PretrainEnv
from hsdjax.robots import ROBOTS as _ROBOTS
from hsdjax.robots import get_robot

ROBOTS: tuple[str, ...] = tuple(_ROBOTS)
TASKS: tuple[str, ...] = ("pretrain",)


def _with_overrides(config, overrides: dict, what: str):
    valid = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for {what}; valid overrides: {valid}")
    return dataclasses.replace(config, **overrides)


def make(robot: str, task: str = "pretrain", **overrides) -> RobotEnv:
    """The environment `task` for `robot`; keyword overrides replace the task's defaults."""
    robot_desc = get_robot(robot)
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {list(TASKS)}")
    config = _with_overrides(PretrainConfig.for_robot(robot), overrides, f"{robot}/{task}")
    return PretrainEnv(robot_desc, config)


__all__ = [
    "ROBOTS", "TASKS", "make", "EnvSpec", "Observation", "RobotEnv", "State",
    "PretrainConfig", "PretrainEnv", "refresh_initial_states",
]  # fmt: skip
