"""Rotation helpers against an independent numpy reference built from explicit matrices."""

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import rotations as rot


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def axis_angle_mat(axis, angle):
    """Rodrigues' formula."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def axis_angle_quat(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * k])


def np_qmul(a, b):
    """Hamilton product from the scalar/vector form."""
    wa, va, wb, vb = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[wa * wb - va @ vb], wa * vb + wb * va + np.cross(va, vb)])


def yzx_residual(m, sy, sx):
    """m = Rx(sx) Rz(b) Ry(sy) for some b iff Rx(sx)^T m Ry(sy)^T is a rotation about z."""
    r = rx(sx).T @ m @ ry(sy).T
    return max(abs(r[2, 2] - 1), abs(r[0, 2]), abs(r[1, 2]), abs(r[2, 0]), abs(r[2, 1]))


def f64(x):
    return np.asarray(x, np.float64)


ATOL = 2e-5  # float32


def test_quat_to_mat_matches_rodrigues():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis, angle = rng.normal(size=3), rng.uniform(-np.pi, np.pi)
        q = jnp.asarray(axis_angle_quat(axis, angle), jnp.float32)
        np.testing.assert_allclose(rot.quat_to_mat(q), axis_angle_mat(axis, angle), atol=ATOL)


def test_mul_conj_rotate_consistent_with_matrices():
    rng = np.random.default_rng(1)
    for _ in range(20):
        (a1, t1), (a2, t2) = [(rng.normal(size=3), rng.uniform(-3, 3)) for _ in range(2)]
        qa, qb = axis_angle_quat(a1, t1), axis_angle_quat(a2, t2)
        ma, mb = axis_angle_mat(a1, t1), axis_angle_mat(a2, t2)
        qab = rot.quat_mul(jnp.asarray(qa, jnp.float32), jnp.asarray(qb, jnp.float32))
        np.testing.assert_allclose(qab, np_qmul(qa, qb), atol=ATOL)
        np.testing.assert_allclose(rot.quat_to_mat(qab), ma @ mb, atol=ATOL)
        np.testing.assert_allclose(rot.quat_to_mat(rot.quat_conj(qab)), (ma @ mb).T, atol=ATOL)
        v = rng.normal(size=3)
        np.testing.assert_allclose(
            rot.quat_rotate(jnp.asarray(qa, jnp.float32), jnp.asarray(v, jnp.float32)),
            ma @ v,
            atol=ATOL,
        )


def test_wrap_angle():
    x = jnp.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -6.0, 6.0, 7.0])
    w = f64(rot.wrap_angle(x))
    assert np.all(w >= -np.pi - 1e-6) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(f64(x)), atol=1e-5)
    np.testing.assert_allclose(np.sin(w), np.sin(f64(x)), atol=1e-5)


@pytest.mark.parametrize("yaw", [0.0, 0.4, -1.2, 2.5, -3.0])
def test_pure_yaw(yaw):
    q = jnp.asarray(axis_angle_quat([0, 0, 1], yaw), jnp.float32)
    np.testing.assert_allclose(rot.twist_swing(q), (yaw, 0.0, 0.0), atol=ATOL)
    np.testing.assert_allclose(rot.twist_swing(-q), (yaw, 0.0, 0.0), atol=ATOL)  # q ~ -q


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.3), (0.7, -0.5), (-2.0, 1.2), (3.0, 0.9)])
def test_pitch_after_yaw_in_body_frame(yaw, pitch):
    # R = Ry(pitch) Rz(yaw): swing is exactly Ry(pitch), so sy = pitch and sx = 0.
    q = np_qmul(axis_angle_quat([0, 1, 0], pitch), axis_angle_quat([0, 0, 1], yaw))
    np.testing.assert_allclose(rot.quat_to_mat(jnp.asarray(q)), ry(pitch) @ rz(yaw), atol=ATOL)
    tz, sy, sx = rot.twist_swing(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose((tz, sy, sx), (yaw, pitch, 0.0), atol=ATOL)


@pytest.mark.parametrize("roll", [0.2, -0.4])
def test_roll_only(roll):
    q = jnp.asarray(axis_angle_quat([1, 0, 0], roll), jnp.float32)
    np.testing.assert_allclose(rot.twist_swing(q), (0.0, 0.0, roll), atol=ATOL)


def test_random_swing_times_twist():
    # Build R = S Rz(t) with S a rotation about a horizontal axis, then check tz = t and that
    # (sy, sx) are the outer angles of a 'yzx' decomposition of S (composed by hand).
    rng = np.random.default_rng(2)
    for _ in range(50):
        t = rng.uniform(-3.1, 3.1)
        phi, ang = rng.uniform(-np.pi, np.pi), rng.uniform(-2.5, 2.5)
        axis = [np.cos(phi), np.sin(phi), 0.0]
        q = np_qmul(axis_angle_quat(axis, ang), axis_angle_quat([0, 0, 1], t))
        scale = rng.uniform(0.9, 1.1)  # non-unit qpos quaternions are normalized first
        tz, sy, sx = map(float, rot.twist_swing(jnp.asarray(scale * q, jnp.float32)))
        assert abs(tz - t) < 1e-4
        assert yzx_residual(axis_angle_mat(axis, ang), sy, sx) < 1e-4
        # The twist of S Rz(t) is exactly Rz(t).
        np.testing.assert_allclose(
            rot.yaw_twist(jnp.asarray(q)), axis_angle_quat([0, 0, 1], t), atol=ATOL
        )


def test_gimbal_lock_sets_third_angle_to_zero():
    # A half turn about the horizontal axis (1, 1, 0) maps x to y, so the middle 'yzx' angle is
    # pi/2 and only sy - sx is defined; like scipy, sx is set to 0.
    axis = np.array([1.0, 1.0, 0.0])
    q = jnp.asarray(axis_angle_quat(axis, np.pi), jnp.float32)
    tz, sy, sx = map(float, rot.twist_swing(q))
    assert np.isfinite([tz, sy, sx]).all() and sx == 0.0
    assert yzx_residual(axis_angle_mat(axis, np.pi), sy, sx) < 1e-4


def test_degenerate_twist_no_nan():
    for q in ([0.0, 1.0, 0.0, 0.0], [0.0, 0.6, 0.8, 0.0], [0.0, 0.0, 0.0, 0.0]):
        q = jnp.asarray(q, jnp.float32)
        np.testing.assert_allclose(rot.yaw_twist(q), [1.0, 0.0, 0.0, 0.0])
        out = np.array(rot.twist_swing(q))
        assert np.isfinite(out).all() and out[0] == 0.0
    # Half turn about x: swing = q, and Rx(pi) = Rx(sx) Rz(b) Ry(sy) must hold.
    tz, sy, sx = map(float, rot.twist_swing(jnp.array([0.0, 1.0, 0.0, 0.0])))
    assert yzx_residual(rx(np.pi), sy, sx) < 1e-4


def test_jit_vmap_batch_agree():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(16, 4)).astype(np.float32)
    eager = np.array([rot.twist_swing(jnp.asarray(qi)) for qi in q])
    batched = np.stack(jax.jit(rot.twist_swing)(jnp.asarray(q)), -1)
    vmapped = np.stack(jax.vmap(rot.twist_swing)(jnp.asarray(q)), -1)
    np.testing.assert_allclose(batched, eager, atol=1e-6)
    np.testing.assert_allclose(vmapped, eager, atol=1e-6)


@pytest.mark.skipif(importlib.util.find_spec("scipy") is None, reason="scipy not installed")
def test_matches_scipy_twist_swing():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    for q in rng.normal(size=(100, 4)):
        q /= np.linalg.norm(q)
        r = Rotation.from_quat([q[1], q[2], q[3], q[0]])  # scipy order is (x, y, z, w)
        twist = Rotation.from_quat(np.array([0.0, 0.0, q[3], q[0]]) / np.hypot(q[0], q[3]))
        sy, _, sx = (r * twist.inv()).as_euler("yzx")
        tz = twist.as_rotvec()[2]
        ours = np.array(rot.twist_swing(jnp.asarray(q, jnp.float32)), np.float64)
        np.testing.assert_allclose(ours, [tz, sy, sx], atol=1e-4)
