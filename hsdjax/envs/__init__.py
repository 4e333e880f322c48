"""Environments: `make(robot, task, **overrides)` builds one; `ROBOTS` and `TASKS` list them.

env = hsdjax.envs.make("walker", "pretrain", horizon=50)
env = hsdjax.envs.make("humanoid", "hurdles", episode_length=500)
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

# Benchmark tasks of appendix A: (environment class, config class). Imported lazily by `make`.
_BENCHMARKS = {
    "hurdles": ("hurdles", "Hurdles", "HurdlesConfig"),
    "limbo": ("limbo", "Limbo", "LimboConfig"),
    "hurdles_limbo": ("hurdles_limbo", "HurdlesLimbo", "HurdlesLimboConfig"),
    "stairs": ("stairs", "Stairs", "StairsConfig"),
    "gaps": ("gaps", "Gaps", "GapsConfig"),
    "goal_wall": ("goal_wall", "GoalWall", "GoalWallConfig"),
    "pole_balance": ("pole_balance", "PoleBalance", "PoleBalanceConfig"),
}
BENCHMARK_TASKS: tuple[str, ...] = tuple(_BENCHMARKS)
TASKS: tuple[str, ...] = ("pretrain", *BENCHMARK_TASKS)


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
    if task == "pretrain":
        config = _with_overrides(PretrainConfig.for_robot(robot), overrides, f"{robot}/{task}")
        return PretrainEnv(robot_desc, config)
    env_cls, config_cls = task_classes(task)
    default = config_cls.for_robot(robot) if hasattr(config_cls, "for_robot") else config_cls()
    return env_cls(robot_desc, _with_overrides(default, overrides, f"{robot}/{task}"))


def task_classes(task: str):
    """(environment class, config class) of a benchmark task."""
    import importlib

    module, env_name, config_name = _BENCHMARKS[task]
    mod = importlib.import_module(f"hsdjax.envs.tasks.{module}")
    return getattr(mod, env_name), getattr(mod, config_name)


__all__ = [
    "ROBOTS", "TASKS", "BENCHMARK_TASKS", "make", "task_classes",
    "EnvSpec", "Observation", "RobotEnv", "State",
    "PretrainConfig", "PretrainEnv", "refresh_initial_states",
]  # fmt: skip
