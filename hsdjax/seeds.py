"""The one check of a run's seed, shared by the training configurations, `render` and the CLI.

jax.random.PRNGKey keeps the low 32 bits of a seed (without jax_enable_x64): seed 2**32 + s gives
seed s's key, so a run would silently repeat another's; from 2**63 it raises OverflowError. This
module imports nothing heavy, so that `import hsdjax.render` need not import `hsdjax.train`.
"""

from __future__ import annotations

SEED_LIMIT = 2**32


def check_seed(seed, name: str = "seed", count: int = 1) -> None:
    """`seed` is an int (not a bool) >= 0 and the `count` seeds `seed .. seed + count - 1` are
    below `SEED_LIMIT`; the message names `name` (a field or an option)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"{name}={seed!r} must be a non-negative int")
    last = seed + count - 1
    if last >= SEED_LIMIT:
        what = f"{name}={seed!r}" if count == 1 else f"{name} + seeds - 1 = {last} ({name}={seed})"
        raise ValueError(
            f"{what} must be < 2**32 = {SEED_LIMIT}: jax.random.PRNGKey keeps 32 bits of a seed"
        )
