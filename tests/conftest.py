"""Test-session setup.

Most of the suite's time is XLA compilation, and tests of one module share compiled programs
through module-level caches and fixtures. Under pytest-xdist (`-n auto --dist loadgroup`, the
default in pyproject.toml) every test therefore runs in its module's group, so one worker
compiles each module's programs once; a module may split itself finer with its own
`xdist_group` marks (tests/test_tasks.py groups by robot and task).
"""

import pytest


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
