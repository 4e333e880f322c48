"""Test-session setup.

Most of the suite's time is XLA compilation (hence the cheaper code generation below), and
tests of one module share compiled programs through module-level caches and fixtures. Under
pytest-xdist (`-n auto --dist loadgroup`, the default in pyproject.toml) every test therefore
runs in its module's group, so one worker compiles each module's programs once; a module may
split itself finer with its own `xdist_group` marks (tests/test_tasks.py groups by robot and
task).
"""

import os

import pytest

# Compile time, not run time, dominates the suite: XLA's cheaper CPU code generation roughly
# halves the compile of an MJX program. Set HSDJAX_TEST_FULL_OPT=1 to test optimized code.
# (conftest.py is imported before any test module, so before JAX reads XLA_FLAGS.)
if not os.environ.get("HSDJAX_TEST_FULL_OPT"):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    ).strip()


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
