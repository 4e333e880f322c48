"""SimHash state counts (appendix F.3) against a numpy implementation and exact set counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import simhash


def numpy_codes(obs: np.ndarray, a: np.ndarray) -> np.ndarray:
    bits = (obs.astype(np.float64) @ a.T.astype(np.float64)) > 0
    return (bits * (2 ** np.arange(a.shape[0], dtype=np.uint64))).sum(axis=-1).astype(np.uint64)


def test_codes_match_numpy():
    counter = simhash.make("walker", "hurdles", obs_size=11, bits=20)
    obs = np.random.default_rng(0).normal(size=(7, 300, 11)).astype(np.float32)
    got = np.asarray(jax.jit(counter.codes)(jnp.asarray(obs)))
    assert got.shape == (7, 300) and got.dtype == np.uint32
    np.testing.assert_array_equal(got, numpy_codes(obs, np.asarray(counter.projection)))


def test_unique_count_is_the_exact_number_of_distinct_codes():
    counter = simhash.make("walker", "stairs", obs_size=5, bits=6)  # 64 codes: many repeats
    rng = np.random.default_rng(1)
    batches = [rng.normal(size=(40, 5)).astype(np.float32) for _ in range(5)]
    add = jax.jit(simhash.StateCounter.add)
    seen = set()
    for obs in batches:
        counter = add(counter, jnp.asarray(obs))
        seen |= set(numpy_codes(obs, np.asarray(counter.projection)).tolist())
        assert int(counter.unique()) == len(seen)


def test_left_out_entries_do_not_count_even_beside_a_counted_twin():
    counter = simhash.make("walker", "hurdles", obs_size=3, bits=8)
    x = jnp.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [-1.0, -2.0, -3.0], [jnp.nan, 0.0, 0.0]])
    out = counter.add(x, valid=jnp.array([False, True, False, True]))
    assert int(out.unique()) == 1  # the twin counts once; invalid and NaN rows never
    assert int(counter.add(x, valid=jnp.array([False, False, False, True])).unique()) == 0


def test_projection_is_fixed_per_robot_task_and_bits():
    a = simhash.projection("walker", "hurdles", 10)
    np.testing.assert_array_equal(a, simhash.projection("walker", "hurdles", 10))
    assert a.shape == (simhash.DEFAULT_BITS, 10)
    assert not np.array_equal(a, simhash.projection("walker", "limbo", 10))
    assert not np.array_equal(a[:8], simhash.projection("walker", "hurdles", 10, bits=8))


@pytest.mark.parametrize("bits", [0, 31, 2.5, True])
def test_bad_bits_are_refused(bits):
    with pytest.raises(ValueError, match=f"bits={bits!r}"):
        simhash.make("walker", "hurdles", 4, bits=bits)


def test_bad_obs_size_is_refused():
    with pytest.raises(ValueError, match="obs_size=0"):
        simhash.projection("walker", "hurdles", 0)
