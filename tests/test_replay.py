"""Tests for hsdjax.replay: wrap-around order, masking, sampling range, storage dtypes, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import replay

EXAMPLE = {
    "x": jnp.zeros((2,), jnp.float32),
    "i": jnp.zeros((), jnp.int32),
    "done": jnp.zeros((), jnp.bool_),
}


def _batch(values) -> dict[str, jax.Array]:
    """Transitions whose every field encodes the id v: x = (v, -v), i = v, done = v odd."""
    v = jnp.asarray(values, jnp.int32)
    return {
        "x": jnp.stack([v, -v], -1).astype(jnp.float32),
        "i": v,
        "done": v % 2 == 1,
    }


add = jax.jit(replay.add)


def test_init_shapes_and_dtypes():
    s = replay.init(EXAMPLE, 10, jnp.bfloat16)
    assert s.capacity == 10
    assert s.data["x"].shape == (10, 2) and s.data["x"].dtype == jnp.bfloat16
    assert s.data["i"].dtype == jnp.int32 and s.data["done"].dtype == jnp.bool_
    assert int(s.size) == 0 and int(s.insert_pos) == 0


def test_wraparound_order_size_and_pointer():
    s = replay.init(EXAMPLE, 5)
    s = add(s, _batch([1, 2, 3]))
    assert (int(s.size), int(s.insert_pos)) == (3, 3)
    np.testing.assert_array_equal(s.data["i"], [1, 2, 3, 0, 0])
    s = add(s, _batch([4, 5, 6, 7]))  # straddles the end: 4, 5 at the end, 6, 7 wrap to the front
    assert (int(s.size), int(s.insert_pos)) == (5, 2)
    np.testing.assert_array_equal(s.data["i"], [6, 7, 3, 4, 5])
    np.testing.assert_array_equal(s.data["x"][:, 1], [-6, -7, -3, -4, -5])
    np.testing.assert_array_equal(s.data["done"], [False, True, True, False, True])
    s = add(s, _batch([8, 9, 10, 11, 12]))  # exactly capacity
    assert (int(s.size), int(s.insert_pos)) == (5, 2)
    np.testing.assert_array_equal(s.data["i"], [11, 12, 8, 9, 10])


def test_where_mask_compacts_and_skips():
    s = replay.init(EXAMPLE, 6)
    s = add(s, _batch([1, 2, 3, 4]))
    mask = jnp.array([True, False, False, True, True])
    s = add(s, _batch([10, 11, 12, 13, 14]), mask)  # writes 10, 13, 14 at slots 4, 5, 0
    assert (int(s.size), int(s.insert_pos)) == (6, 1)
    np.testing.assert_array_equal(s.data["i"], [14, 2, 3, 4, 10, 13])
    np.testing.assert_array_equal(s.data["x"][:, 0], [14, 2, 3, 4, 10, 13])
    before = s
    s = add(s, _batch([20, 21, 22]), jnp.zeros((3,), bool))  # nothing written, nothing moves
    assert (int(s.size), int(s.insert_pos)) == (6, 1)
    jax.tree.map(np.testing.assert_array_equal, s.data, before.data)


def test_where_all_true_equals_unmasked():
    s0 = replay.init(EXAMPLE, 4)
    a = add(add(s0, _batch([1, 2, 3])), _batch([4, 5]))
    b = add(add(s0, _batch([1, 2, 3]), jnp.ones(3, bool)), _batch([4, 5]), jnp.ones(2, bool))
    jax.tree.map(np.testing.assert_array_equal, a, b)


def test_sample_only_from_filled_part_and_float32():
    s = replay.init(EXAMPLE, 100, jnp.bfloat16)
    s = add(s, _batch(np.arange(1, 8)))
    out = jax.jit(replay.sample, static_argnums=2)(s, jax.random.key(0), 1000)
    assert out["x"].shape == (1000, 2) and out["x"].dtype == jnp.float32
    assert out["i"].dtype == jnp.int32 and out["done"].dtype == jnp.bool_
    ids = np.asarray(out["i"])
    assert set(ids.tolist()) == set(range(1, 8))  # never an empty (id 0) slot, all filled ones hit
    np.testing.assert_array_equal(out["x"][:, 0], ids)  # fields of one transition stay together
    np.testing.assert_array_equal(out["done"], ids % 2 == 1)


def test_bf16_storage_halves_float_bytes():
    ex = {"f": jnp.zeros((10,), jnp.float32), "flag": jnp.zeros((), jnp.bool_)}
    assert replay.bytes_per_transition(ex) == 41
    assert replay.bytes_per_transition(ex, jnp.bfloat16) == 21
    s32, s16 = replay.init(ex, 8), replay.init(ex, 8, jnp.bfloat16)
    assert s16.data["f"].nbytes * 2 == s32.data["f"].nbytes
    assert s16.data["flag"].nbytes == s32.data["flag"].nbytes


def test_keep_float32_entries_survive_bf16_storage_exactly():
    ex = {"obs": jnp.zeros((3,)), "discount": jnp.zeros(()), "i": jnp.zeros((), jnp.int32)}
    s = replay.init(ex, 4, jnp.bfloat16, keep_float32=("discount",))
    assert s.data["obs"].dtype == jnp.bfloat16 and s.data["discount"].dtype == jnp.float32
    assert replay.bytes_per_transition(ex, jnp.bfloat16, ("discount",)) == 3 * 2 + 4 + 4
    gamma = np.float32(0.99) ** np.arange(1, 5, dtype=np.float32)  # gamma^(k+1), dense updates
    batch = {"obs": jnp.ones((4, 3)), "discount": jnp.asarray(gamma), "i": jnp.arange(4)}
    s = add(s, batch)
    np.testing.assert_array_equal(np.asarray(s.data["discount"]), gamma)  # bit for bit
    assert float(jnp.asarray(0.99, jnp.bfloat16)) == 0.98828125  # the rounding it avoids
    with pytest.raises(ValueError, match=r"keep_float32 names \['gamma'\].*'discount'"):
        replay.init(ex, 4, jnp.bfloat16, keep_float32=("gamma",))


def test_walker_bytes_per_transition_matches_docstring():
    # The Walker pre-training transition (hsdjax/train/pretrain.py, _transition_example).
    walker = {
        "obs": jnp.zeros((73,)),
        "action": jnp.zeros((6,)),
        "reward": jnp.zeros(()),
        "next_obs": jnp.zeros((73,)),
        "terminal": jnp.zeros(()),
        "reached": jnp.zeros(()),
        "goal_done": jnp.zeros(()),
        "goal_features": jnp.zeros((7,)),
    }
    assert replay.bytes_per_transition(walker) == 652
    assert replay.bytes_per_transition(walker, jnp.bfloat16) == 326
    assert "652 bytes in float32 and 326 bytes in bfloat16" in " ".join(replay.__doc__.split())
    flags = {"obs": jnp.zeros((3,)), "terminal": jnp.zeros((), jnp.bool_)}  # bools stay 1 byte
    assert replay.bytes_per_transition(flags, jnp.bfloat16) == 3 * 2 + 1


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="capacity must be a positive int, got 0"):
        replay.init(EXAMPLE, 0)
    with pytest.raises(ValueError, match="capacity"):
        replay.init(EXAMPLE, 2.5)
    with pytest.raises(ValueError, match="storage_dtype must be one of float32, bfloat16"):
        replay.init(EXAMPLE, 4, jnp.float16)
    with pytest.raises(ValueError, match="float32, bfloat16"):
        replay.bytes_per_transition(EXAMPLE, "int8")
    s = replay.init(EXAMPLE, 4)
    with pytest.raises(ValueError, match="exceeds the buffer capacity 4"):
        replay.add(s, _batch([1, 2, 3, 4, 5]))
    with pytest.raises(ValueError, match="where must have shape"):
        replay.add(s, _batch([1, 2]), jnp.ones(3, bool))
    with pytest.raises(ValueError, match="does not match"):
        replay.add(s, {"x": jnp.zeros((2, 3)), "i": jnp.zeros(2, jnp.int32), "done": jnp.zeros(2)})
    with pytest.raises(ValueError, match="structure"):
        replay.add(s, {"x": jnp.zeros((2, 2))})
    with pytest.raises(ValueError, match="batch_size"):
        replay.sample(s, jax.random.key(0), 0)
