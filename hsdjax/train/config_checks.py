"""Checks shared by the training configurations (pre-training, high-level training): a bad
value is named with what it must be, before anything compiles."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from hsdjax.seeds import check_seed  # noqa: F401 (re-exported: the configurations import it here)

DTYPES = ("float32", "bfloat16")


def overrides_from_json(overrides: dict) -> tuple[tuple[str, Any], ...]:
    """Environment overrides as a config holds them, from the dict `to_json` wrote (in its
    order; JSON turned tuple values, e.g. hurdles' spacing, into lists)."""
    return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in overrides.items())


def check_choice(kind: str, value, valid) -> None:
    """ValueError "unknown {kind} 'value'; valid {kind}s: [...]" unless `value` is in `valid`."""
    if value not in valid:
        raise ValueError(f"unknown {kind} {value!r}; valid {kind}s: {list(valid)}")


def check_ints(config, names, minimum: int) -> None:
    """Each field in `names` is an int (not a bool) >= `minimum` (0 or 1)."""
    what = "a positive int" if minimum == 1 else "a non-negative int"
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"{name}={value!r} must be {what}")


def check_eval_grid(config) -> None:
    """`eval_every` is 0 or a multiple of `chunk_iterations`: evaluations run between compiled
    chunks, so any other period would evaluate at chunk ends off the period, skipping some."""
    every, chunk = config.eval_every, config.chunk_iterations
    if every and every % chunk:
        raise ValueError(
            f"eval_every={every} must be 0 or a multiple of chunk_iterations={chunk} "
            f"(evaluations run between compiled chunks): e.g. chunk_iterations="
            f"{math.gcd(every, chunk)}, or eval_every={max(chunk, round(every / chunk) * chunk)}"
        )


def check_time_budget(config, name: str = "time_budget_min", option: str | None = None) -> None:
    """`config.<name>` is a finite number of minutes >= 0 (0: no limit), not a bool; the
    message names the field and, if given, the command-line option that sets it."""
    budget = getattr(config, name)
    if isinstance(budget, bool) or not (
        isinstance(budget, int | float) and math.isfinite(budget) and budget >= 0
    ):
        named = f"{name}={budget!r}" + (f" ({option})" if option else "")
        raise ValueError(f"{named} must be a finite number >= 0 (0: no limit)")


def check_dtypes(config, names=("storage_dtype", "matmul_dtype")) -> None:
    for name in names:
        value = getattr(config, name)
        if value not in DTYPES:
            raise ValueError(f"{name}={value!r}; valid choices: 'float32', 'bfloat16'")


def check_known_fields(config_class, names, kind: str = "config") -> None:
    """ValueError naming the unknown ones and the valid fields unless every name in `names` is
    a field of the dataclass (class or instance) `config_class`."""
    valid = [f.name for f in dataclasses.fields(config_class)]
    unknown = sorted(set(names) - set(valid))
    if unknown:
        raise ValueError(f"unknown {kind} field(s) {unknown}; valid fields: {valid}")


def with_overrides(config, overrides: dict):
    """`config` with the fields in `overrides` replaced, validated; an unknown field is named
    with the valid ones."""
    check_known_fields(config, overrides)
    config = dataclasses.replace(config, **overrides)
    config.validate()
    return config


def check_env_overrides(config, task: str | None = None) -> None:
    """`config.env_overrides` are (name, value) pairs that the task's environment accepts; checked
    on the environment's config alone, so a bad `--env` fails before anything is built."""
    from hsdjax import envs

    try:
        overrides = dict(config.env_overrides)
    except (TypeError, ValueError):
        pairs = config.env_overrides
        raise ValueError(f"env_overrides={pairs!r} must be (name, value) pairs") from None
    if not all(isinstance(k, str) for k in overrides):
        raise ValueError(f"env_overrides={config.env_overrides!r}: names must be strings")
    envs.make_config(config.robot, task or config.task, **overrides)
