"""Goal-space algebra of appendix B.3 (hand-computed values, masks, sampling, jit/vmap)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import goal_spaces as gs

WALKER = gs.walker_goal_space()
HUMANOID = gs.humanoid_goal_space()
SPACES = pytest.mark.parametrize("space", [WALKER, HUMANOID], ids=["walker", "humanoid"])


def test_walker_psi_offset_hand_computed():
    # Psi_ii = 2 / (h - l), b_i = -2 l / (h - l) - 1
    scale = [2 / 0.55, 1 / 3, 2 / 2.6, 2 / 1.71, 2 / 1.3, 2 / 1.71, 2 / 1.3]
    b = [-2 * 0.95 / 0.55 - 1, 0.0, 0.0, 1.44 / 1.71 - 1, 1.0, 1.44 / 1.71 - 1, 1.0]
    np.testing.assert_allclose(gs.psi(WALKER), np.diag(scale), rtol=1e-6)
    np.testing.assert_allclose(gs.offset(WALKER), b, rtol=1e-6, atol=1e-6)
    assert WALKER.names[1] == "x" and bool(WALKER.delta[1]) and not WALKER.twist.any()


def test_humanoid_psi_offset_hand_computed():
    scale = [1 / 3, 2 / 0.55, 2 / 3.14, 2 / 3.14] + [1.0, 1.0, 2 / 1.2] * 2
    b = [0.0, -2 * 0.95 / 0.55 - 1, 0.0, 0.0] + [0.0, 0.0, 2 / 1.2 - 1] * 2
    np.testing.assert_allclose(gs.psi(HUMANOID), np.diag(scale), rtol=1e-6)
    np.testing.assert_allclose(gs.offset(HUMANOID), b, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(HUMANOID.delta, np.arange(10) == 0)
    np.testing.assert_array_equal(HUMANOID.twist, np.arange(10) == 2)


@SPACES
def test_normalize_maps_range_to_unit_interval(space):
    np.testing.assert_allclose(gs.normalize(space, space.low), -1.0, atol=1e-6)
    np.testing.assert_allclose(gs.normalize(space, space.high), 1.0, atol=1e-6)
    s = (space.low + space.high) / 2
    np.testing.assert_allclose(gs.normalize(space, s), 0.0, atol=1e-6)
    # Same as the matrix form s Psi^T + b of B.3.
    s = jax.random.uniform(jax.random.key(0), (5, space.dim), minval=-2, maxval=2)
    expected = s @ gs.psi(space).T + gs.offset(space)
    np.testing.assert_allclose(gs.normalize(space, s), expected, rtol=1e-5, atol=1e-5)


@SPACES
def test_denormalize_round_trip(space):
    g = jax.random.uniform(jax.random.key(1), (32, space.dim), minval=-1, maxval=1)
    np.testing.assert_allclose(gs.normalize(space, gs.denormalize(space, g)), g, atol=1e-5)
    np.testing.assert_allclose(gs.denormalize(space, -jnp.ones(space.dim)), space.low, atol=1e-6)
    np.testing.assert_allclose(gs.denormalize(space, jnp.ones(space.dim)), space.high, atol=1e-6)


def test_omega_selects_rows():
    s = jnp.array([1.2, 0.5, 0.1, 0.0, -0.6, 0.3, -0.2])
    full = gs.normalize(WALKER, s)
    np.testing.assert_allclose(gs.omega(WALKER, s, (3, 4)), full[jnp.array([3, 4])])
    np.testing.assert_allclose(gs.omega(WALKER, s, (0,)), [(1.2 - 0.95) * 2 / 0.55 - 1], rtol=1e-5)
    assert gs.omega(WALKER, jnp.stack([s, s]), (0, 2, 6)).shape == (2, 3)


@SPACES
def test_subsets(space):
    k = len(space.primitives)
    masks = np.asarray(space.subsets)
    prims = gs.subset_primitives(space)
    assert masks.shape == (31, space.dim) and masks.dtype == np.float32 and len(prims) == 31
    assert set(np.unique(masks)) == {0.0, 1.0}
    assert len({m.tobytes() for m in masks}) == 31  # distinct
    # Every union of primitives, rank by rank, lexicographic within a rank.
    expected = [c for r in range(1, k + 1) for c in itertools.combinations(range(k), r)]
    assert list(prims) == expected
    for mask, p, features in zip(masks, prims, gs.subset_features(space), strict=True):
        union = sorted({i for j in p for i in space.primitives[j]})
        assert list(np.flatnonzero(mask)) == union == list(features)
    for i, p in enumerate(space.primitives):  # first 5 are the primitives in order
        assert list(np.flatnonzero(masks[i])) == sorted(p)
    np.testing.assert_array_equal(masks[-1], 1.0)  # full space last
    names = gs.subset_names(space)
    assert names[:5] == space.primitive_names and len(set(names)) == 31


def test_subset_names_and_humanoid_yaw_everywhere():
    assert gs.subset_names(WALKER)[5] == "height+x"
    assert gs.subset_names(WALKER)[-1] == "height+x+pitch+left_foot+right_foot"
    assert "height+left_foot" in gs.subset_names(WALKER)
    np.testing.assert_array_equal(HUMANOID.subsets[:, 2], 1.0)
    np.testing.assert_array_equal(np.flatnonzero(HUMANOID.subsets[3]), [2, 4, 5, 6])


def test_distance_hand_computed():
    s = jnp.array([1.0, 0.0, 0.0, 0.1, -0.5, 0.1, -0.5])
    target = s.at[0].add(0.11).at[2].add(-0.26).at[1].add(1.5)
    # normalized: height 0.11 * 2/0.55 = 0.4, x 1.5/3 = 0.5, pitch -0.26 * 2/2.6 = -0.2
    np.testing.assert_allclose(
        gs.normalized_difference(WALKER, s, target), [0.4, 0.5, -0.2, 0, 0, 0, 0], atol=1e-6
    )
    mask = jnp.array([1, 0, 1, 0, 0, 0, 0])
    np.testing.assert_allclose(gs.distance(WALKER, s, target, mask), np.sqrt(0.2), rtol=1e-5)
    np.testing.assert_allclose(gs.distance(WALKER, s, target, WALKER.subsets[1]), 0.5, rtol=1e-5)
    np.testing.assert_allclose(gs.distance(WALKER, s, target, WALKER.subsets[3]), 0.0)
    # Bool masks behave like 0/1 float masks.
    assert gs.distance(WALKER, s, target, mask.astype(bool)) == gs.distance(WALKER, s, target, mask)


def test_distance_wraps_yaw():
    s = jnp.zeros(10).at[2].set(3.0)
    target = jnp.zeros(10).at[2].set(-3.0)
    wrapped = 2 * np.pi - 6.0  # -3 is 0.283 rad ahead of 3, not 6 rad behind
    np.testing.assert_allclose(
        gs.normalized_difference(HUMANOID, s, target)[2], wrapped * 2 / 3.14, rtol=1e-4
    )
    yaw_only = jnp.zeros(10).at[2].set(1.0)
    d = gs.distance(HUMANOID, s, target, yaw_only)
    np.testing.assert_allclose(d, wrapped * 2 / 3.14, rtol=1e-4)
    assert d < 0.2
    # pitch is not a twist feature: no wrapping there.
    pitch = s.at[3].set(1.5), target.at[3].set(-1.5)
    np.testing.assert_allclose(gs.normalized_difference(HUMANOID, *pitch)[3], -3.0 * 2 / 3.14)


def test_relative_goal_raw_units_wrap_and_mask():
    s = jnp.zeros(10).at[0].set(5.0).at[2].set(3.0).at[3].set(0.2)
    target = s.at[0].add(-2.0).at[2].set(-3.0).at[3].set(1.0).at[6].set(0.1)
    mask = HUMANOID.subsets[0]  # x + yaw
    rel = gs.relative_goal(HUMANOID, s, target, mask)
    expected = np.zeros(10)
    expected[0], expected[2] = -2.0, 2 * np.pi - 6.0  # raw metres; yaw -6 rad wrapped
    np.testing.assert_allclose(rel, expected, atol=1e-5)
    full = gs.relative_goal(HUMANOID, s, target, HUMANOID.subsets[-1])
    np.testing.assert_allclose(np.asarray(full)[[3, 6]], [0.8, 0.1], atol=1e-6)


@SPACES
def test_project_goal(space):
    s = (space.low + space.high) / 2 + 0.1
    full = space.subsets[-1]
    ones = jnp.ones(space.dim)
    lo, hi = gs.project_goal(space, -ones, s, full), gs.project_goal(space, ones, s, full)
    half = (space.high - space.low) / 2
    np.testing.assert_allclose(lo, jnp.where(space.delta, s - half, space.low), atol=1e-5)
    np.testing.assert_allclose(hi, jnp.where(space.delta, s + half, space.high), atol=1e-5)
    # Off-mask features keep the current value, so the relative goal is 0 there.
    np.testing.assert_allclose(
        gs.project_goal(space, ones, s, space.subsets[0]), jnp.where(space.subsets[0] > 0, hi, s)
    )
    # Normalized distance to a projected goal: |g| for delta features, |g - omega(s)| otherwise.
    g = jax.random.uniform(jax.random.key(2), (space.dim,), minval=-1, maxval=1)
    diff = gs.normalized_difference(space, s, gs.project_goal(space, g, s, full))
    # (yaw differences stay below pi here, so the twist wrap does not kick in)
    expected = jnp.where(space.delta, g, g - gs.normalize(space, s))
    np.testing.assert_allclose(diff, expected, atol=1e-5)


@SPACES
def test_sample_goal_ranges(space):
    keys = jax.random.split(jax.random.key(3), 4000)
    s = (space.low + space.high) / 2 + 0.05
    full = jax.vmap(gs.sample_goal, (None, 0, None, None))(space, keys, s, space.subsets[-1])
    half = (space.high - space.low) / 2
    lo = jnp.where(space.delta, s - half, space.low)
    hi = jnp.where(space.delta, s + half, space.high)
    assert jnp.all(full >= lo - 1e-5) and jnp.all(full <= hi + 1e-5)
    # Uniform: covers the range.
    np.testing.assert_allclose(full.min(0), lo, atol=0.01 * (hi - lo).max())
    np.testing.assert_allclose(full.max(0), hi, atol=0.01 * (hi - lo).max())
    mask = space.subsets[3]
    part = jax.vmap(gs.sample_goal, (None, 0, None, None))(space, keys, s, mask)
    np.testing.assert_array_equal(part[:, mask == 0], jnp.broadcast_to(s, part.shape)[:, mask == 0])
    assert jnp.all(part[:, mask > 0].std(0) > 0.1)


def test_walker_x_goal_is_displacement():
    s = jnp.array([1.2, 10.0, 0.0, 0.1, -0.5, 0.1, -0.5])
    keys = jax.random.split(jax.random.key(4), 1000)
    x = jax.vmap(lambda k: gs.sample_goal(WALKER, k, s, WALKER.subsets[1]))(keys)[:, 1]
    assert jnp.all((x >= 7.0) & (x <= 13.0)) and x.min() < 7.1 and x.max() > 12.9


@SPACES
def test_jit_and_vmap_agree(space):
    key = jax.random.key(5)
    n = space.dim
    s = jax.random.uniform(key, (8, n), minval=-1, maxval=1)
    masks = space.subsets[jnp.arange(8) * 4]
    keys = jax.random.split(key, 8)
    fns = {
        "sample": lambda sp, k, s, m: gs.sample_goal(sp, k, s, m),
        "relative": lambda sp, k, s, m: gs.relative_goal(sp, s, gs.sample_goal(sp, k, s, m), m),
        "distance": lambda sp, k, s, m: gs.distance(sp, s, gs.sample_goal(sp, k, s, m), m),
    }
    for f in fns.values():
        loop = jnp.stack([f(space, keys[i], s[i], masks[i]) for i in range(8)])
        vmapped = jax.vmap(f, (None, 0, 0, 0))(space, keys, s, masks)
        jitted = jax.jit(jax.vmap(f, (None, 0, 0, 0)))(space, keys, s, masks)  # space as a pytree
        np.testing.assert_allclose(vmapped, loop, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(jitted, loop, rtol=1e-6, atol=1e-6)
    jit_omega = jax.jit(gs.omega, static_argnums=2)
    np.testing.assert_allclose(jit_omega(space, s, (0, 2)), gs.omega(space, s, (0, 2)), rtol=1e-6)


def test_bad_inputs():
    s = jnp.zeros(7)
    with pytest.raises(ValueError, match=r"mask must have shape \(\.\.\., 7\).*got shape \(5,\)"):
        gs.distance(WALKER, s, s, jnp.ones(5))
    with pytest.raises(ValueError, match=r"s must have shape \(\.\.\., 10\)"):
        gs.normalize(HUMANOID, s)
    with pytest.raises(ValueError, match=r"target must have shape"):
        jax.jit(lambda t: gs.relative_goal(WALKER, s, t, WALKER.subsets[0]))(jnp.zeros(3))
    with pytest.raises(ValueError, match=r"feature index 7 out of range: valid are 0\.\.6"):
        gs.omega(WALKER, s, (0, 7))
    with pytest.raises(ValueError, match="distinct"):
        gs.omega(WALKER, s, (1, 1))
    with pytest.raises(ValueError, match="non-empty"):
        gs.omega(WALKER, s, ())
    with pytest.raises(ValueError, match=r"'b': need low < high"):
        gs.make_goal_space(("a", "b"), (0, 1), (1, 1), ((0,), (1,)), ("a", "b"))
    with pytest.raises(ValueError, match=r"unknown delta feature 'z'; valid names: \('a', 'b'\)"):
        gs.make_goal_space(("a", "b"), (0, 0), (1, 1), ((0,), (1,)), ("a", "b"), delta=("z",))
    with pytest.raises(ValueError, match=r"primitive \(2,\)"):
        gs.make_goal_space(("a", "b"), (0, 0), (1, 1), ((0,), (2,)), ("a", "b"))
    with pytest.raises(ValueError, match=r"feature names must be unique; repeated: \['a'\]"):
        gs.make_goal_space(("a", "a"), (0, 0), (1, 1), ((0,), (1,)), ("a", "b"))
    with pytest.raises(ValueError, match=r"primitive names must be unique; repeated: \['p'\]"):
        gs.make_goal_space(("a", "b"), (0, 0), (1, 1), ((0,), (1,)), ("p", "p"))
