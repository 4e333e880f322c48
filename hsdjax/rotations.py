"""Quaternion helpers and the twist-swing decomposition used for the Humanoid goal features.

Convention (MuJoCo): q = (w, x, y, z), Hamilton product, and q maps body coordinates to world
coordinates, i.e. v_world = quat_rotate(q, v_body) = quat_to_mat(q) @ v_body. All functions are
pure jnp, broadcast over leading dimensions and work under jit/vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Below this norm the twist axis is undefined (q is a half turn about a horizontal axis).
_TWIST_EPS = 1e-9
# Below this cos(middle angle) the 'yzx' Euler decomposition is in gimbal lock.
_GIMBAL_EPS = 1e-6


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b (apply b first, then a)."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate; the inverse rotation for a unit quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Unit quaternion (..., 4) -> rotation matrix (..., 3, 3)."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def wrap_angle(x: jax.Array) -> jax.Array:
    """Wrap angles to [-pi, pi)."""
    return jnp.mod(x + jnp.pi, 2 * jnp.pi) - jnp.pi


def yaw_twist(q: jax.Array) -> jax.Array:
    """Twist of q about the world z axis: the normalized quaternion (w, 0, 0, z).

    When w = z = 0 the twist is undefined; the identity is returned (no NaN).
    """
    w, z = q[..., 0], q[..., 3]
    norm = jnp.sqrt(w * w + z * z)
    ok = norm > _TWIST_EPS
    norm = jnp.where(ok, norm, 1.0)
    zero = jnp.zeros_like(w)
    return jnp.stack([jnp.where(ok, w / norm, 1.0), zero, zero, jnp.where(ok, z / norm, 0.0)], -1)


def _euler_yzx(m: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Angles (a, b, c) with m = Rx(c) @ Rz(b) @ Ry(a), i.e. scipy's extrinsic 'yzx'.

    Expanding the product: m[0] = (cb ca, -sb, cb sa), m[1, 1] = cc cb, m[2, 1] = sc cb. In gimbal
    lock (cb = 0) only a - c or a + c is defined; like scipy we set the third angle c to 0, and
    then m[2, 0] = -sa, m[2, 2] = ca.
    """
    cb = jnp.hypot(m[..., 0, 0], m[..., 0, 2])
    b = jnp.arctan2(-m[..., 0, 1], cb)
    lock = cb < _GIMBAL_EPS
    a = jnp.where(
        lock,
        jnp.arctan2(-m[..., 2, 0], m[..., 2, 2]),
        jnp.arctan2(m[..., 0, 2], m[..., 0, 0]),
    )
    c = jnp.where(lock, 0.0, jnp.arctan2(m[..., 2, 1], m[..., 1, 1]))
    return a, b, c


def twist_swing(q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Yaw and swing angles (tz, sy, sx) of an orientation q (need not be unit-norm).

    q = swing * twist with twist = yaw_twist(q) a rotation about world z and swing = q * twist^-1
    a rotation about a horizontal axis. tz is the twist angle, 2 atan2(z, w) wrapped to [-pi, pi).
    (sy, sx) are the first and third angles of swing's extrinsic 'yzx' Euler decomposition
    (swing = Rx(sx) @ Rz(.) @ Ry(sy) as matrices; scipy's lowercase 'yzx'), each in [-pi, pi].
    """
    norm = jnp.linalg.norm(q, axis=-1, keepdims=True)
    q = q / jnp.where(norm > 0, norm, 1.0)  # qpos quaternions may be slightly off unit norm
    twist = yaw_twist(q)
    tz = wrap_angle(2.0 * jnp.arctan2(twist[..., 3], twist[..., 0]))
    swing = quat_mul(q, quat_conj(twist))
    sy, _, sx = _euler_yzx(quat_to_mat(swing))
    return tz, sy, sx
