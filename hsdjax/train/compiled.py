"""Ahead-of-time compiled calls, cached per object: the trainers' and MultiRun's `_call`.

XLA options (e.g. `FAST_COMPILE` for CPU tests) can only be given to `Lowered.compile`, so the
trainers compile their jitted functions ahead of time and keep the executables, keyed by name,
static arguments and argument shapes.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np

# XLA options that halve CPU compile times of the MJX programs (slower code): for smoke runs
# and tests on a CPU, e.g. `downstream.train(..., compiler_options=FAST_COMPILE)`.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


class CompiledCalls:
    """Mixin: `self._call(name, jitted, args, static)` runs `jitted(*args, *static)` through a
    cached executable compiled with `self.compiler_options` ((name, value) pairs)."""

    compiler_options: tuple[tuple[str, Any], ...] = ()

    @functools.cached_property
    def _compiled(self) -> dict:
        return {}

    def _call(self, name: str, jitted, args: tuple, static: tuple = ()):
        leaves, treedef = jax.tree.flatten(args)
        shapes = tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves)
        key = (name, static, treedef, shapes)
        exe = self._compiled.get(key)
        if exe is None:
            options = dict(self.compiler_options) or None
            exe = jitted.lower(*args, *static).compile(options)
            self._compiled[key] = exe
        return exe(*args)
