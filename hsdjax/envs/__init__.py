"""Environments: `make(robot, task, **overrides)` builds one; `ROBOTS` and `TASKS` list them.

env = hsdjax.envs.make("walker", "pretrain", horizon=50)
env = hsdjax.envs.make("humanoid", "hurdles", episode_length=500)
state = jax.jit(env.reset)(key)
state = jax.jit(env.step)(state, action)
"""

from __future__ import annotations

import dataclasses
import math
import numbers

from hsdjax.envs.core import (
    EnvSpec,
    Observation,
    RobotEnv,
    State,
    maybe_refresh_initial_states,
    refresh_count,
    refresh_initial_states,
)
from hsdjax.envs.pretrain import PretrainConfig, PretrainEnv
from hsdjax.goal_spaces import subset_names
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
    typed = {k: _like(k, v, getattr(config, k), what) for k, v in overrides.items()}
    return dataclasses.replace(config, **typed)


def _like(name: str, value, default, what: str):
    """`value` as the type of the field's default (an int or a list where a float or a tuple is
    due); a value of another kind fails here, naming the field, rather than deep inside JAX."""

    def bad(kind: str):
        return ValueError(f"{what}: {name}={value!r} must be {kind} (default {default!r})")

    if default is None:  # optional fields (subsets) are checked by the config itself
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad("True or False")
        return value
    if isinstance(default, numbers.Integral):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise bad("an int")
        return int(value)
    if isinstance(default, numbers.Real):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise bad("a number")
        if not math.isfinite(value):
            raise bad("finite")
        return float(value)
    if isinstance(default, tuple):
        if not isinstance(value, tuple | list) or (default and len(value) != len(default)):
            raise bad(f"a tuple of {len(default)}" if default else "a tuple")
        if not default:
            return tuple(value)
        pairs = enumerate(zip(value, default, strict=True))
        return tuple(_like(f"{name}[{i}]", v, d, what) for i, (v, d) in pairs)
    if not isinstance(value, type(default)):
        raise bad(f"a {type(default).__name__}")
    return value


def make(robot: str, task: str = "pretrain", **overrides) -> RobotEnv:
    """The environment `task` for `robot`; keyword overrides replace the task's defaults."""
    robot_desc = get_robot(robot)
    config = make_config(robot, task, **overrides)
    if task == "pretrain":
        return PretrainEnv(robot_desc, config)
    return task_classes(task)[0](robot_desc, config)


def make_config(robot: str, task: str = "pretrain", **overrides):
    """The configuration `make` would build the environment with, checked, without building it
    (the trainers check `--env` overrides with it before anything compiles)."""
    robot_desc = get_robot(robot)
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {list(TASKS)}")
    if task == "pretrain":
        config = _with_overrides(PretrainConfig.for_robot(robot), overrides, f"{robot}/{task}")
        config.validate(subset_names(robot_desc.goal_space))
        return config
    config_cls = task_classes(task)[1]
    default = config_cls.for_robot(robot) if hasattr(config_cls, "for_robot") else config_cls()
    config = _with_overrides(default, overrides, f"{robot}/{task}")
    config.validate()
    return config


def task_classes(task: str):
    """(environment class, config class) of a benchmark task."""
    import importlib

    module, env_name, config_name = _BENCHMARKS[task]
    mod = importlib.import_module(f"hsdjax.envs.tasks.{module}")
    return getattr(mod, env_name), getattr(mod, config_name)


__all__ = [
    "ROBOTS", "TASKS", "BENCHMARK_TASKS", "make", "make_config", "task_classes",
    "EnvSpec", "Observation", "RobotEnv", "State",
    "PretrainConfig", "PretrainEnv", "maybe_refresh_initial_states", "refresh_count",
    "refresh_initial_states",
]  # fmt: skip
