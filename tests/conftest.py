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


# Modules in the order their groups start, longest group first (about 150, 120, 105, 90, 85, 40,
# 35 CPU-seconds; test_tasks is 14 groups of 30-50 s), so that the two workers end together
# instead of one finishing a long group alone; the short modules come last and fill in.
HEAVY_FIRST = (
    "test_downstream", "test_train_hsd3", "test_train_pretrain", "test_pretrain_env",
    "test_data_parallel", "test_train_flat_sac", "test_hsd3", "test_robots", "test_tasks",
)  # fmt: skip


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__.rsplit(".", 1)[-1], len(rank)))


_CACHE_OPTIONS = (
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_persistent_cache_min_entry_size_bytes",
)


@pytest.fixture(scope="session")
def compilation_cache(tmp_path_factory):
    """A persistent compilation cache for the rest of this (xdist worker's) session: runs of the
    same programs (a run and its resumed copy; HSD-3, SD and HSD-Bandit, which differ only in
    data) compile once. Without jax's (private) cache reset the runs just compile again, more
    slowly. Use with `pytestmark = pytest.mark.usefixtures("compilation_cache")`."""
    import jax  # not at the top: XLA_FLAGS above must be set before JAX starts

    try:
        from jax._src import compilation_cache

        old = {name: getattr(jax.config, name) for name in _CACHE_OPTIONS}
        new = (str(tmp_path_factory.mktemp("jax_cache")), 0.0, 0)
        for name, value in zip(_CACHE_OPTIONS, new, strict=True):
            jax.config.update(name, value)
        compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        yield
        return
    yield
    for name, value in old.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()
