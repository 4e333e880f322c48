"""hsdjax: HSD-3 (Gehring et al., NeurIPS 2021) end to end in JAX and MuJoCo MJX."""

__version__ = "0.1.0"

# `import hsdjax` alone gives `hsdjax.envs.make(...)` etc.; each layer is imported on first use, so
# the CLI's start and `import hsdjax` stay light.
_SUBMODULES = frozenset(
    {"agents", "envs", "goal_spaces", "nets", "render", "replay", "robots", "rotations", "train"}
)


def __getattr__(name: str):
    if name in _SUBMODULES:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_SUBMODULES])
