"""Goal spaces of HSD-3 (appendix B.3) as pure jnp functions.

B.3 normalizes each goal feature i with range [l_i, h_i] by the affine map s -> s Psi^T + b,
Psi = diag(2 / (h - l)), b = -2 l / (h - l) - 1, which sends [l, h] to [-1, 1] so that distances
(and hence rewards) are comparable across features. The goal space of a feature set F is the
image of omega^F, this map restricted to F's rows; HSD-3 uses the 31 unions of 5 primitive sets.

Here all n features are always carried and a subset is an (n,) 0/1 mask, so every subset has the
same shapes under jit/vmap. Targets are absolute and in raw feature units.

Vocabulary, here and everywhere else in the package and its docs:
- goal feature: one of the n numbers of s^g (Walker 7: height, x, pitch, two feet (x, z));
- primitive: one of the 5 named groups of features ("left_foot" = its x and z);
- goal space F: a union of primitives, one of the 31 (`GoalSpace.subsets` rows), named by its
  primitives joined with "+" ("x+pitch", `subset_names`);
- its index: the row in `subset_primitives` order (singles first, the full space last), what
  the high level chooses and what code calls `subset` (a number, never a mask);
- its mask: the (n,) 0/1 row of `GoalSpace.subsets`, what selects F's features from a goal.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hsdjax.rotations import wrap_angle


@struct.dataclass
class GoalSpace:
    """n goal features with ranges [low, high] and 5 (in HSD-3) primitive feature groups.

    delta: the feature is relative to the current state (goals are displacements, e.g. torso x).
    twist: the feature is an angle, differences are wrapped modulo 2 pi (Humanoid yaw).
    """

    low: jax.Array  # (n,) float32
    high: jax.Array  # (n,) float32
    delta: jax.Array  # (n,) bool
    twist: jax.Array  # (n,) bool
    names: tuple[str, ...] = struct.field(pytree_node=False)
    primitives: tuple[tuple[int, ...], ...] = struct.field(pytree_node=False)
    primitive_names: tuple[str, ...] = struct.field(pytree_node=False)

    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def subsets(self) -> jax.Array:
        """(2^k - 1, n) float32 0/1 masks of all unions of primitives, `subset_primitives` order."""
        masks = np.zeros((2 ** len(self.primitives) - 1, self.dim), np.float32)
        for row, features in enumerate(subset_features(self)):
            masks[row, list(features)] = 1.0
        return jnp.asarray(masks)


@functools.cache
def _combinations(k: int) -> tuple[tuple[int, ...], ...]:
    # itertools.combinations is lexicographic within a rank; ranks in increasing order.
    return tuple(c for r in range(1, k + 1) for c in itertools.combinations(range(k), r))


def subset_primitives(space: GoalSpace) -> tuple[tuple[int, ...], ...]:
    """Primitive indices of each subset: rank 1 first, lexicographic within a rank, full last."""
    return _combinations(len(space.primitives))


def subset_features(space: GoalSpace) -> tuple[tuple[int, ...], ...]:
    """Sorted feature indices of each subset (the F of omega^F), in `subset_primitives` order."""
    return tuple(
        tuple(sorted({i for p in prims for i in space.primitives[p]}))
        for prims in subset_primitives(space)
    )


def subset_names(space: GoalSpace) -> tuple[str, ...]:
    """Readable subset names such as "height+left_foot", in `subset_primitives` order."""
    return tuple(
        "+".join(space.primitive_names[p] for p in prims) for prims in subset_primitives(space)
    )


def make_goal_space(
    names: Sequence[str],
    low: Sequence[float],
    high: Sequence[float],
    primitives: Sequence[Sequence[int]],
    primitive_names: Sequence[str],
    delta: Sequence[str] = (),
    twist: Sequence[str] = (),
) -> GoalSpace:
    """Validated GoalSpace; `delta` and `twist` list feature names."""
    names = tuple(names)
    n = len(names)
    for kind, given in (("feature", names), ("primitive", tuple(primitive_names))):
        repeated = sorted({nm for nm in given if given.count(nm) > 1})
        if repeated:  # looked up by name: delta and twist features, goal spaces ("x+pitch")
            raise ValueError(f"{kind} names must be unique; repeated: {repeated} in {given}")
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    if low.shape != (n,) or high.shape != (n,):
        raise ValueError(
            f"low and high must have shape ({n},) (one per name), got {low.shape}, {high.shape}"
        )
    bad = np.flatnonzero(~(high > low))
    if bad.size:
        i = bad[0]
        raise ValueError(f"feature {names[i]!r}: need low < high, got [{low[i]}, {high[i]}]")
    primitives = tuple(tuple(int(i) for i in p) for p in primitives)
    for p in primitives:
        if not p or any(not 0 <= i < n for i in p):
            raise ValueError(
                f"primitive {p} must be a non-empty tuple of feature indices in [0, {n}) ({names})"
            )
    if len(primitive_names) != len(primitives):
        raise ValueError(
            f"need one primitive name per primitive ({len(primitives)}), got "
            f"{len(primitive_names)}: {tuple(primitive_names)}"
        )

    def flags(selected: Sequence[str], kind: str) -> jax.Array:
        for s in selected:
            if s not in names:
                raise ValueError(f"unknown {kind} feature {s!r}; valid names: {names}")
        return jnp.asarray([nm in selected for nm in names])

    return GoalSpace(
        low=jnp.asarray(low),
        high=jnp.asarray(high),
        delta=flags(delta, "delta"),
        twist=flags(twist, "twist"),
        names=names,
        primitives=primitives,
        primitive_names=tuple(primitive_names),
    )


def walker_goal_space() -> GoalSpace:
    """Walker: torso height, x (delta), pitch and both feet (x, z) in the torso frame."""
    return make_goal_space(
        names=(
            "height",
            "x",
            "pitch",
            "left_foot_x",
            "left_foot_z",
            "right_foot_x",
            "right_foot_z",
        ),
        low=(0.95, -3.0, -1.3, -0.72, -1.3, -0.72, -1.3),
        high=(1.5, 3.0, 1.3, 0.99, 0.0, 0.99, 0.0),
        primitives=((0,), (1,), (2,), (3, 4), (5, 6)),
        primitive_names=("height", "x", "pitch", "left_foot", "right_foot"),
        delta=("x",),
    )


def humanoid_goal_space() -> GoalSpace:
    """Humanoid (HumanoidPC): the 10 task_map features; yaw (twist) is part of every primitive."""
    return make_goal_space(
        names=(
            "x",
            "height",
            "yaw",
            "pitch",
            "left_foot_x",
            "left_foot_y",
            "left_foot_z",
            "right_foot_x",
            "right_foot_y",
            "right_foot_z",
        ),
        low=(-3.0, 0.95, -1.57, -1.57, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0),
        high=(3.0, 1.5, 1.57, 1.57, 1.0, 1.0, 0.2, 1.0, 1.0, 0.2),
        primitives=((0, 2), (1, 2), (2, 3), (2, 4, 5, 6), (2, 7, 8, 9)),
        primitive_names=("x", "height", "pitch", "left_foot", "right_foot"),
        delta=("x",),
        twist=("yaw",),
    )


# -- B.3 normalization ------------------------------------------------------------------------


def _check(space: GoalSpace, name: str, x: jax.Array) -> jax.Array:
    # Shapes are static, so this raises at trace time.
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[-1] != space.dim:
        raise ValueError(
            f"{name} must have shape (..., {space.dim}) (one entry per feature "
            f"{space.names}), got shape {x.shape}"
        )
    return x


def _mask(space: GoalSpace, mask: jax.Array) -> jax.Array:
    return _check(space, "mask", mask) != 0


def _scale(space: GoalSpace) -> jax.Array:
    return 2.0 / (space.high - space.low)


def psi(space: GoalSpace) -> jax.Array:
    """Psi = diag(2 / (h - l)), shape (n, n)."""
    return jnp.diag(_scale(space))


def offset(space: GoalSpace) -> jax.Array:
    """b = -2 l / (h - l) - 1, shape (n,)."""
    return -2.0 * space.low / (space.high - space.low) - 1.0


def normalize(space: GoalSpace, s: jax.Array) -> jax.Array:
    """s Psi^T + b for all n features (Psi is diagonal, so an elementwise product)."""
    return _check(space, "s", s) * _scale(space) + offset(space)


def denormalize(space: GoalSpace, g: jax.Array) -> jax.Array:
    """Inverse of `normalize`: Psi^-1 (g - b)."""
    return (_check(space, "g", g) - offset(space)) / _scale(space)


def omega(space: GoalSpace, s: jax.Array, features: tuple[int, ...]) -> jax.Array:
    """omega^F(s): the |F| normalized features listed in the static index tuple `features`."""
    features = tuple(features)
    if not features or len(set(features)) != len(features):
        raise ValueError(f"features must be a non-empty tuple of distinct indices, got {features}")
    for i in features:
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < space.dim:
            raise ValueError(
                f"feature index {i!r} out of range: valid are 0..{space.dim - 1} "
                f"for features {space.names}"
            )
    return normalize(space, s)[..., np.asarray(features)]


# -- Masked goal algebra (one mask per subset, used by the environments) ----------------------


def project_goal(space: GoalSpace, g: jax.Array, s: jax.Array, mask: jax.Array) -> jax.Array:
    """Normalized goal g in [-1, 1]^n -> absolute raw target ((omega^F)^-1, Algorithm 2 line 9).

    Delta features are displacements: target = s + g (h - l) / 2, which equals adding the current
    normalized value before denormalizing. Features outside the mask keep their current value s.
    """
    g, s, m = _check(space, "g", g), _check(space, "s", s), _mask(space, mask)
    target = jnp.where(space.delta, s + g / _scale(space), denormalize(space, g))
    return jnp.where(m, target, s)


def sample_goal(space: GoalSpace, key: jax.Array, s: jax.Array, mask: jax.Array) -> jax.Array:
    """Uniform goal g ~ U[-1, 1]^n (normalized), returned as an absolute raw target."""
    shape = jnp.broadcast_shapes(jnp.shape(s), jnp.shape(mask))
    g = jax.random.uniform(key, shape, jnp.result_type(s, jnp.float32), -1.0, 1.0)
    return project_goal(space, g, s, mask)


def _raw_difference(space: GoalSpace, s: jax.Array, target: jax.Array) -> jax.Array:
    diff = _check(space, "target", target) - _check(space, "s", s)
    return jnp.where(space.twist, wrap_angle(diff), diff)


def normalized_difference(space: GoalSpace, s: jax.Array, target: jax.Array) -> jax.Array:
    """Psi (target - s), angle differences of twist features wrapped to [-pi, pi) first."""
    return _raw_difference(space, s, target) * _scale(space)


def distance(space: GoalSpace, s: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Normalized L2 distance over the masked features (reward potential; success if < 0.1)."""
    d = normalized_difference(space, s, target)
    return jnp.sqrt(jnp.sum(jnp.where(_mask(space, mask), d * d, 0.0), axis=-1))


def relative_goal(space: GoalSpace, s: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Skill-policy goal input (omega^F)^-1(g) - s^g: raw target - s, twist wrapped, 0 off-mask."""
    return jnp.where(_mask(space, mask), _raw_difference(space, s, target), 0.0)
