"""On-device circular replay buffer over arbitrary pytrees of per-transition arrays.

The whole buffer lives in device memory as one array per leaf, with a leading ``capacity`` axis, so
insertion and sampling stay inside jitted training steps (no host round trips). Floating leaves can
be stored in bfloat16 to halve their memory; ints and bools are stored unchanged and sampled floats
come back as float32.

Environments guarantee finite transitions (physics errors become invalid states, see the spec's
decision list), so the buffer does not check for NaN. Callers that must skip some transitions of a
vectorized step (e.g. reset bookkeeping steps) pass a ``where`` mask to ``add``.

Memory per transition, as computed by ``bytes_per_transition`` for the Walker pre-training
transition (obs 73 floats, action 6, reward 1, next_obs 73, goal features 7, and the terminal,
reached and goal-done flags as floats): 652 bytes in float32 and 326 bytes in bfloat16, i.e. about
1.96 GB and 0.98 GB for the 3M-transition buffer of Table 3.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jax.Array
PyTree = Any

_STORAGE_DTYPES = (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16))


@struct.dataclass
class ReplayState:
    """Buffer contents plus the circular write pointer and the number of filled slots."""

    data: PyTree
    insert_pos: Array
    size: Array

    @property
    def capacity(self) -> int:
        return int(jax.tree.leaves(self.data)[0].shape[0])


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def _check_storage_dtype(storage_dtype: Any) -> jnp.dtype:
    try:
        dtype = jnp.dtype(storage_dtype)
    except TypeError:
        dtype = None
    if dtype not in _STORAGE_DTYPES:
        raise ValueError(f"storage_dtype must be one of float32, bfloat16; got {storage_dtype!r}")
    return dtype


def _stored_dtype(dtype: Any, storage_dtype: jnp.dtype) -> jnp.dtype:
    return storage_dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.dtype(dtype)


def _stored_dtypes(example: PyTree, storage_dtype: Any, keep_float32: tuple[str, ...]) -> PyTree:
    """The stored dtype of every leaf of ``example``: ``storage_dtype`` for floating leaves but
    those under the top-level entries named in ``keep_float32``, their own dtype otherwise."""
    dtype = _check_storage_dtype(storage_dtype)
    keep_float32 = tuple(keep_float32)
    if keep_float32:
        names = set(example) if isinstance(example, Mapping) else set()
        if unknown := sorted(set(keep_float32) - names):
            raise ValueError(f"keep_float32 names {unknown}, not entries of the transition "
                             f"(entries: {sorted(names)})")  # fmt: skip

    def stored(path, x):
        leaf_dtype = _shape_dtype(x)[1]
        exact = path and getattr(path[0], "key", None) in keep_float32
        if exact and jnp.issubdtype(leaf_dtype, jnp.floating):
            return jnp.dtype(jnp.float32)
        return _stored_dtype(leaf_dtype, dtype)

    return jax.tree_util.tree_map_with_path(stored, example)


def _shape_dtype(x: Any) -> tuple[tuple[int, ...], jnp.dtype]:
    """Shape and dtype of an array, a jax.ShapeDtypeStruct or a Python scalar (as JAX sees it)."""
    if not (hasattr(x, "shape") and hasattr(x, "dtype")):
        x = jnp.asarray(x)
    return tuple(x.shape), jnp.dtype(x.dtype)


def init(
    example_transition: PyTree,
    capacity: int,
    storage_dtype: Any = jnp.float32,
    keep_float32: tuple[str, ...] = (),
) -> ReplayState:
    """Allocate a zero-filled buffer shaped like ``example_transition`` (one transition, no batch).

    Floating leaves are stored as ``storage_dtype`` (float32 or bfloat16), except the entries of
    a dict transition named in ``keep_float32`` (e.g. a bootstrap discount: bfloat16 stores 0.99
    as 0.98828, a horizon of 85 steps instead of 100); others keep their dtype.
    """
    capacity = _check_positive_int("capacity", capacity)
    dtypes = _stored_dtypes(example_transition, storage_dtype, keep_float32)
    leaves = jax.tree.leaves(example_transition)
    if not leaves:
        raise ValueError("example_transition has no array leaves")

    def alloc(x: Any, dtype: jnp.dtype) -> Array:
        return jnp.zeros((capacity, *_shape_dtype(x)[0]), dtype)

    return ReplayState(
        data=jax.tree.map(alloc, example_transition, dtypes),
        insert_pos=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def add(state: ReplayState, batch: PyTree, where: Array | None = None) -> ReplayState:
    """Append a batch of B transitions (leading axis B, static) with wrap-around.

    Slots are ``(insert_pos + arange(B)) % capacity``, so a batch may straddle the end of the
    buffer. With ``where`` (bool, shape (B,)), only selected transitions are written, packed
    contiguously in batch order; the others touch no slot and do not advance the pointer.
    """
    capacity = state.capacity
    buf_leaves, treedef = jax.tree.flatten(state.data)
    try:
        batch_leaves = treedef.flatten_up_to(batch)
    except (ValueError, TypeError) as e:
        raise ValueError(f"batch structure does not match the buffer: {e}") from None
    sizes = {jnp.shape(x)[0] if jnp.ndim(x) else None for x in batch_leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"all batch leaves need the same leading batch axis, got sizes {sizes}")
    (b,) = sizes
    if b > capacity:
        raise ValueError(f"batch of {b} transitions exceeds the buffer capacity {capacity}")
    for buf, x in zip(buf_leaves, batch_leaves, strict=True):
        if tuple(jnp.shape(x)[1:]) != tuple(buf.shape[1:]):
            raise ValueError(
                f"transition leaf shape {tuple(jnp.shape(x)[1:])} does not match the buffer's "
                f"{tuple(buf.shape[1:])}"
            )

    offsets = jnp.arange(b, dtype=jnp.int32)
    if where is None:
        count = jnp.asarray(b, jnp.int32)
        idx = (state.insert_pos + offsets) % capacity
        unique = True
    else:
        where = jnp.asarray(where)
        if where.shape != (b,):
            raise ValueError(f"where must have shape ({b},), got {where.shape}")
        w = where.astype(jnp.int32)
        count = jnp.sum(w)
        packed = jnp.cumsum(w) - w  # position of each kept transition among the kept ones
        # Out-of-bounds index + mode='drop' means masked-out rows write nothing at all.
        idx = jnp.where(where.astype(bool), (state.insert_pos + packed) % capacity, capacity)
        unique = False

    def write(buf: Array, x: Array) -> Array:
        return buf.at[idx].set(jnp.asarray(x).astype(buf.dtype), mode="drop", unique_indices=unique)

    written = [write(buf, x) for buf, x in zip(buf_leaves, batch_leaves, strict=True)]
    return ReplayState(
        data=treedef.unflatten(written),
        insert_pos=((state.insert_pos + count) % capacity).astype(jnp.int32),
        size=jnp.minimum(state.size + count, capacity).astype(jnp.int32),
    )


def sample(state: ReplayState, key: Array, batch_size: int) -> PyTree:
    """Uniformly sample ``batch_size`` transitions (with replacement) from the filled slots.

    Floating leaves come back as float32. Sampling an empty buffer returns slot 0 (zeros); callers
    only sample after warm-up.
    """
    batch_size = _check_positive_int("batch_size", batch_size)
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))

    def take(buf: Array) -> Array:
        x = jnp.take(buf, idx, axis=0)
        return x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree.map(take, state.data)


def bytes_per_transition(
    example: PyTree, storage_dtype: Any = jnp.float32, keep_float32: tuple[str, ...] = ()
) -> int:
    """Bytes one transition takes in a buffer made by ``init(example, capacity, storage_dtype,
    keep_float32)``."""
    dtypes = jax.tree.leaves(_stored_dtypes(example, storage_dtype, keep_float32))
    return sum(
        int(np.prod(_shape_dtype(x)[0])) * d.itemsize
        for x, d in zip(jax.tree.leaves(example), dtypes, strict=True)
    )
