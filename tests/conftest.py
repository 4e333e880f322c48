"""Test-session setup.

Most of the suite's time is XLA compilation (hence the cheaper code generation below), and
tests of one module share compiled programs through module-level caches and fixtures. Under
pytest-xdist (`-n auto --dist loadgroup`, the default in pyproject.toml) every test therefore
runs in its module's group, so one worker compiles each module's programs once; a module may
split itself finer with its own `xdist_group` marks (tests/test_tasks.py groups by robot and
task).
"""

import os
import subprocess
import sys

import pytest

# Compile time, not run time, dominates the suite. Cheaper XLA CPU code generation roughly halves
# the compile of an MJX program, and the older (non-MLIR) fusion emitter halves it again (the
# suite: about 850 s -> 500 s on 2 cores). Set HSDJAX_TEST_FULL_OPT=1 to test the default code.
# XLA aborts the process on a flag it does not know, and newer XLA releases drop flags, so each
# one is first tried in a subprocess; the choice is passed on to pytest-xdist's workers (and to
# tests' own subprocesses) through the environment. conftest.py is imported before any test
# module, so before JAX reads XLA_FLAGS.
CHEAP_COMPILE_FLAGS = (
    "--xla_backend_optimization_level=0",
    "--xla_llvm_disable_expensive_passes=true",
    "--xla_cpu_use_fusion_emitters=false",
)
_PROBED = "HSDJAX_TEST_XLA_FLAGS_PROBED"


def _xla_accepts(flags: str) -> bool:
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    probe = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
    try:
        return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                              timeout=120).returncode == 0  # fmt: skip
    except subprocess.TimeoutExpired:
        return False


if not os.environ.get("HSDJAX_TEST_FULL_OPT") and not os.environ.get(_PROBED):
    flags = " ".join((os.environ.get("XLA_FLAGS", ""), *CHEAP_COMPILE_FLAGS)).strip()
    if not _xla_accepts(flags):  # one probe when all are known, else one per flag
        flags = os.environ.get("XLA_FLAGS", "")
        for flag in CHEAP_COMPILE_FLAGS:
            if _xla_accepts(f"{flags} {flag}".strip()):
                flags = f"{flags} {flag}".strip()
    os.environ["XLA_FLAGS"] = flags
    os.environ[_PROBED] = "1"


# Modules in the order their groups start, longest group first (about 150, 120, 105, 90, 85, 40,
# 35 CPU-seconds; test_tasks is 14 groups of 30-50 s), so that the two workers end together
# instead of one finishing a long group alone; the short modules come last and fill in.
HEAVY_FIRST = (
    "test_downstream", "test_train_hsd3", "test_train_pretrain", "test_pretrain_env",
    "test_skill_learns",
    "test_data_parallel", "test_train_flat_sac", "test_switching_ensemble", "test_hsd3",
    "test_robots", "test_tasks",
)  # fmt: skip


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__.rsplit(".", 1)[-1], len(rank)))


def skip_without_gl() -> None:
    """Skips the calling test where no OpenGL backend renders headless (hsdjax.render)."""
    import mujoco

    from hsdjax import render

    try:
        tiny = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        render.make_renderer(tiny, 8, 8).close()
    except render.RenderError as e:
        pytest.skip(f"no OpenGL backend for headless rendering: {e}")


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


@pytest.fixture(scope="module")
def skill_dir(tmp_path_factory):
    """A tiny untrained Walker skill (16 units), exported by the pre-training exporter."""
    import jax
    import jax.numpy as jnp

    from hsdjax.agents.skill import export_skill
    from hsdjax.train.pretrain import make_pretrain, preset

    trainer = make_pretrain(preset("walker", "smoke", hidden=16))
    obs = jnp.zeros((1, trainer.sac.obs_dim))
    actor_params = trainer.sac.actor.init(jax.random.PRNGKey(0), obs)  # no critic: faster
    return export_skill(tmp_path_factory.mktemp("skill") / "skill", trainer, actor_params)
