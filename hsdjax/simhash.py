"""Unique visited states by SimHash (Tang et al. 2017), the exploration measure of appendix F.3.

A state's code is the sign pattern of a fixed Gaussian projection of its full task observation,
k bits packed into an integer. Counting is exact for the codes: a table of 2**k flags, one per
code, set on every visit, so `unique` is the number of distinct codes seen (no sketch error;
the only approximation is SimHash's, states close enough to share every sign share a code).

k = 24 by default: 16.7M codes leave room for the paper's 5M samples per run without the table
saturating (at most 30% of codes could be seen), while 16 MiB of flags per run fits beside the
replay on a GPU even with 9 vmapped seeds. The projection depends only on (robot, task, k) so
that every run of a task hashes the same way and counts compare across methods.
"""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array
DEFAULT_BITS = 24
MAX_BITS = 30  # a flag table of 2**30 bytes is already 1 GiB per run


def projection(robot: str, task: str, obs_size: int, bits: int = DEFAULT_BITS) -> np.ndarray:
    """The fixed (bits, obs_size) standard-normal projection of a (robot, task)."""
    check_bits(bits)
    if isinstance(obs_size, bool) or not isinstance(obs_size, int) or obs_size < 1:
        raise ValueError(f"obs_size={obs_size!r} must be an integer >= 1")
    seed = zlib.crc32(f"simhash/{robot}/{task}/{bits}".encode())
    return np.random.default_rng(seed).standard_normal((bits, obs_size)).astype(np.float32)


def check_bits(bits: int) -> None:
    if isinstance(bits, bool) or not isinstance(bits, int) or not 1 <= bits <= MAX_BITS:
        raise ValueError(f"simhash bits={bits!r} must be an integer in [1, {MAX_BITS}]")


@struct.dataclass
class StateCounter:
    projection: Array  # (bits, obs_size)
    seen: Array  # (2**bits,) uint8: 1 where the code was visited

    @property
    def bits(self) -> int:
        return self.projection.shape[0]

    def codes(self, obs: Array) -> Array:
        """(..., obs_size) observations -> (...) uint32 codes; bit i is sign((A obs)_i) > 0."""
        signs = jnp.einsum("...d,kd->...k", obs, self.projection, precision="highest") > 0
        weights = jnp.left_shift(jnp.uint32(1), jnp.arange(self.bits, dtype=jnp.uint32))
        return jnp.sum(jnp.where(signs, weights, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)

    def add(self, obs: Array, valid: Array | None = None) -> StateCounter:
        """Marks the codes of `obs` (..., obs_size) seen; entries where `valid` is False (e.g.
        padding, non-finite observations) are left out."""
        codes = self.codes(obs).ravel()
        ok = jnp.all(jnp.isfinite(obs), axis=-1).ravel()
        if valid is not None:
            ok = ok & jnp.broadcast_to(valid, obs.shape[:-1]).ravel()
        # max, not set: one code met twice in a batch, once left out, must still count
        return self.replace(seen=self.seen.at[codes].max(ok.astype(jnp.uint8)))

    def unique(self) -> Array:
        return jnp.sum(self.seen, dtype=jnp.int32)


def make(robot: str, task: str, obs_size: int, bits: int = DEFAULT_BITS) -> StateCounter:
    """An empty counter with the (robot, task)'s projection."""
    return StateCounter(
        projection=jnp.asarray(projection(robot, task, obs_size, bits)),
        seen=jnp.zeros((2**bits,), jnp.uint8),
    )
