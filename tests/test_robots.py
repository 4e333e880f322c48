"""Robot models and features against MuJoCo C and hand-typed reference values.

Every expected value here comes from the hsd3 reference (sections 2.1-2.3 and 1.2), typed in by
hand, or is computed independently from `mujoco.MjData` with numpy/scipy. Only four MJX functions
are compiled (one forward pass and one control step per robot), each once per module.
"""

import copy
import functools

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy.spatial.transform import Rotation

from hsdjax.envs import physics
from hsdjax.envs.core import RobotEnv
from hsdjax.robots import HUMANOID, WALKER, get_robot

ROBOTS = pytest.mark.parametrize("name", ["walker", "humanoid"])
CONTROL_DT = 0.025  # reference: one control step is 0.025 s for both robots

# The published code's bodies whose cfrc_ext enters S^p, in order.
BODIES = {
    "walker": [
        "torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot",
    ],
    "humanoid": [
        "torso", "head", "lower_waist", "pelvis",
        "right_thigh", "right_shin", "right_foot", "left_thigh", "left_shin", "left_foot",
        "right_upper_arm", "right_lower_arm", "right_hand",
        "left_upper_arm", "left_lower_arm", "left_hand",
    ],
}  # fmt: skip

# The published HumanoidPC actuators, (kp, centre deg, halfrange deg).
PD_TABLE = {
    "abdomen_y": (40, -22.5, 52.5),
    "abdomen_z": (40, 0, 45),
    "abdomen_x": (40, 0, 35),
    "right_hip_x": (40, -10, 15),
    "right_hip_z": (40, -12.5, 47.5),
    "right_hip_y": (120, -45, 65),
    "right_knee": (80, -79, 81),
    "right_ankle_x": (20, 0, 50),
    "right_ankle_y": (20, 0, 50),
    "left_hip_x": (40, -10, 15),
    "left_hip_z": (40, -12.5, 47.5),
    "left_hip_y": (120, -50, 70),
    "left_knee": (80, -79, 81),
    "left_ankle_x": (20, 0, 50),
    "left_ankle_y": (20, 0, 50),
    "right_shoulder1": (20, -12.5, 72.5),
    "right_shoulder2": (20, -12.5, 72.5),
    "right_elbow": (40, -20, 70),
    "left_shoulder1": (20, 12.5, 72.5),
    "left_shoulder2": (20, 12.5, 72.5),
    "left_elbow": (40, -20, 70),
}


def body_id(m, name):
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    assert i >= 0, name
    return i


def joint_id(m, name):
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    assert i >= 0, name
    return i


def to_mjx(m, d):
    return mjx.put_data(m, d, impl="jax")


def high_precision(m):
    """A model copy whose constraint solver converges, so C and MJX agree on contact forces."""
    m = copy.copy(m)
    m.opt.iterations = 100
    m.opt.ls_iterations = 50
    m.opt.tolerance = 1e-12
    return m


@functools.cache
def compiled(name):
    """(forward, control step) of MJX for one robot, jitted once for the whole module."""
    robot = get_robot(name)
    m_hi = high_precision(robot.mj_model)
    mx_hi = mjx.put_model(m_hi, impl="jax")

    @jax.jit
    def forward(d):
        d = physics.with_contact_forces(mx_hi, mjx.forward(mx_hi, d))
        cfrc = physics.contact_forces(d)
        return cfrc, robot.proprioception(d, cfrc), d.actuator_force

    env = RobotEnv(robot)

    @jax.jit
    def control_step(d, ctrl):
        d, _ = env.physics_step(d, ctrl)
        return d.qpos, d.qvel, physics.contact_forces(d), d.xpos, robot.goal_features(d)

    return m_hi, forward, control_step


def c_states(name, seed):
    """States of MuJoCo C in ground contact: just landed, and after random control (fallen)."""
    m = get_robot(name).mj_model
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[0 if name == "walker" else 2] += 0.05
    d.qvel[:] = 0.1 * rng.standard_normal(m.nv)
    while d.ncon == 0:
        mujoco.mj_step(m, d)
    for _ in range(5):
        mujoco.mj_step(m, d)
    landed = copy.copy(d)
    for _ in range(80):
        d.ctrl[:] = rng.uniform(-1, 1, m.nu)
        for _ in range(5):
            mujoco.mj_step(m, d)
    while d.ncon == 0:
        mujoco.mj_step(m, d)
    d.ctrl[:] = rng.uniform(-1, 1, m.nu)
    return [landed, copy.copy(d)]


# -- model facts --------------------------------------------------------------------------------


def test_walker_model_facts():
    m = WALKER.mj_model
    assert (m.nq, m.nv, m.nu) == (9, 9, 6)
    assert abs(m.body_subtreemass[0] - 28.5) < 0.1
    assert abs(m.opt.timestep * WALKER.substeps - CONTROL_DT) < 1e-9
    assert abs(WALKER.control_dt - CONTROL_DT) < 1e-9
    ranges = {"hip": (-20, 100), "knee": (-150, 0), "ankle": (-45, 45)}
    gears = {"hip": 100, "knee": 50, "ankle": 20}
    for side in ("left", "right"):
        for part, (lo, hi) in ranges.items():
            j = joint_id(m, f"{side}_{part}")
            assert m.jnt_limited[j]
            np.testing.assert_allclose(m.jnt_range[j], np.radians([lo, hi]), atol=1e-9)
            np.testing.assert_allclose(m.dof_damping[m.jnt_dofadr[j]], 0.1)
            np.testing.assert_allclose(m.dof_armature[m.jnt_dofadr[j]], 0.01)
            a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{side}_{part}")
            assert m.actuator_trnid[a, 0] == j
            assert m.actuator_gear[a, 0] == gears[part]
            np.testing.assert_array_equal(m.actuator_ctrlrange[a], [-1, 1])
    for root in ("rootz", "rootx", "rooty"):
        j = joint_id(m, root)
        assert m.dof_damping[m.jnt_dofadr[j]] == 0 and m.dof_armature[m.jnt_dofadr[j]] == 0
    # Torque motors: joint torque = gear * u, whatever the state.
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0 + 0.05
    d.qvel[:] = 0.3
    d.ctrl[:] = [0.3, -1.0, 0.7, 1.0, -0.2, 0.0]
    mujoco.mj_forward(m, d)
    dofs = [
        m.jnt_dofadr[joint_id(m, n)]
        for n in ("right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle")
    ]
    np.testing.assert_allclose(d.qfrc_actuator[dofs], [30, -50, 14, 100, -10, 0], atol=1e-9)
    # The torso starts at (0, 0, 1.3), qpos = (rootz, rootx, rooty) = (1.3, 0, 0).
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.xpos[body_id(m, "torso")], [0, 0, 1.3], atol=1e-9)
    np.testing.assert_allclose(d.qpos[:3], [1.3, 0, 0], atol=1e-9)


def test_humanoid_model_facts():
    m = HUMANOID.mj_model
    assert (m.nq, m.nv, m.nu) == (28, 27, 21)
    assert abs(m.body_subtreemass[0] - 40.8) < 0.1
    assert abs(HUMANOID.control_dt - CONTROL_DT) < 1e-9
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, m.nbody)] == (
        BODIES["humanoid"]
    )
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.xpos[body_id(m, "torso")], [0, 0, 1.3], atol=1e-9)
    assert sorted(PD_TABLE) == sorted(
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)
    )
    for a in range(m.nu):
        np.testing.assert_array_equal(m.actuator_ctrlrange[a], [-1, 1])
        kp = PD_TABLE[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)][0]
        np.testing.assert_allclose(m.actuator_forcerange[a], [-kp, kp])


def pd_force(name, u, q):
    kp, centre, half = PD_TABLE[name]
    return np.clip(kp * (np.radians(centre) + np.radians(half) * u - q), -kp, kp)


def test_humanoid_actuators_are_pd_servos():
    """force == clip(kp (centre + halfrange u - q), -kp, kp), no velocity term."""
    m = HUMANOID.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(m.nu)]
    joints = [joint_id(m, n) for n in names]
    assert all(m.actuator_trnid[a, 0] == j for a, j in enumerate(joints))
    saturated = 0
    for trial in range(6):
        d.qpos[:] = m.qpos0
        for j in joints:
            lo, hi = m.jnt_range[j]
            d.qpos[m.jnt_qposadr[j]] = rng.uniform(lo - 0.1, hi + 0.1)
        d.qvel[:] = rng.normal(0, 2.0, m.nv)
        d.ctrl[:] = rng.uniform(-1, 1, m.nu) if trial else 0.0  # u = 0: centre of the range
        if trial == 5:
            d.ctrl[:] = rng.choice([-1.0, 1.0], m.nu)
        mujoco.mj_forward(m, d)
        for a, (n, j) in enumerate(zip(names, joints, strict=True)):
            expected = pd_force(n, d.ctrl[a], d.qpos[m.jnt_qposadr[j]])
            saturated += abs(expected) == PD_TABLE[n][0]
            np.testing.assert_allclose(
                d.actuator_force[a], expected, rtol=1e-4, atol=1e-3, err_msg=n
            )
    assert saturated > 5  # the clamp at +-kp was exercised


# -- goal features ------------------------------------------------------------------------------


def walker_features_reference(m, d):
    """z, x, pitch and the feet's (x, z) in the torso frame, from MjData."""
    torso = body_id(m, "torso")
    rot = d.xmat[torso].reshape(3, 3)

    def foot(name):
        return ((d.xpos[body_id(m, name)] - d.xpos[torso]) @ rot)[[0, 2]]

    root = [d.qpos[joint_id(m, j)] for j in ("rootz", "rootx", "rooty")]
    return np.concatenate([root, foot("left_foot"), foot("right_foot")])


def test_walker_goal_features_match_mujoco_c():
    m = WALKER.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    torso = body_id(m, "torso")
    for _ in range(8):
        d.qpos[:] = m.qpos0 + rng.uniform(-0.6, 0.6, m.nq)
        d.qpos[1] += rng.uniform(-5, 5)
        mujoco.mj_kinematics(m, d)
        # qpos of the root slides is the torso's world position.
        root = [d.qpos[joint_id(m, j)] for j in ("rootx", "rootz")]
        np.testing.assert_allclose(d.xpos[torso][[0, 2]], root, atol=1e-9)
        got = np.asarray(WALKER.goal_features(to_mjx(m, d)))
        np.testing.assert_allclose(got, walker_features_reference(m, d), atol=1e-5)


def random_quat(rng):
    q = rng.standard_normal(4)
    return q / np.linalg.norm(q)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def humanoid_features_reference(m, d):
    """x, z, yaw, pitch and feet in the pelvis' yaw frame, from MjData."""
    w, x, y, z = d.qpos[3:7]
    q = Rotation.from_quat([x, y, z, w])
    twist = Rotation.from_quat(np.array([0, 0, z, w]) / np.hypot(z, w))
    swing = q * twist.inv()
    tz = wrap(2 * np.arctan2(z, w))
    sy, _, sx = swing.as_euler("yzx")
    pelvis = body_id(m, "pelvis")
    pw, _, _, pz = d.xquat[pelvis]
    yaw = 2 * np.arctan2(pz, pw)
    r_yaw = Rotation.from_euler("z", yaw).as_matrix()

    def foot(name):
        return r_yaw.T @ (d.xpos[body_id(m, name)] - d.xpos[pelvis])

    head = [d.qpos[0], d.qpos[2], tz, sy]
    return np.concatenate([head, foot("left_foot"), foot("right_foot")]), sx


def goal_features_reference(name, m, d):
    if name == "walker":
        return walker_features_reference(m, d)
    return humanoid_features_reference(m, d)[0]


def test_humanoid_goal_features_match_mujoco_c():
    m = HUMANOID.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(2)
    for trial in range(12):
        d.qpos[:] = m.qpos0 + rng.uniform(-0.3, 0.3, m.nq)
        d.qpos[:3] += rng.uniform(-4, 4, 3)
        d.qpos[3:7] = random_quat(rng)
        if trial == 0:  # q = swing * twist = Ry(0.4) Rz(2.5): yaw 2.5, pitch 0.4
            d.qpos[3:7] = np.roll(
                (Rotation.from_euler("y", 0.4) * Rotation.from_euler("z", 2.5)).as_quat(), 1
            )
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.xquat[body_id(m, "torso")], d.qpos[3:7], atol=1e-9)
        expected, _ = humanoid_features_reference(m, d)
        got = np.asarray(HUMANOID.goal_features(to_mjx(m, d)), np.float64)
        assert got.shape == (10,)
        angles = [2, 3]  # compare yaw and pitch modulo 2 pi
        others = [0, 1, 4, 5, 6, 7, 8, 9]
        np.testing.assert_allclose(got[others], expected[others], atol=1e-4)
        np.testing.assert_allclose(wrap(got[angles] - expected[angles]), 0, atol=1e-4)
        if trial == 0:
            np.testing.assert_allclose(got[2:4], [2.5, 0.4], atol=1e-4)


def test_humanoid_feet_use_inverse_yaw():
    """Turning the whole humanoid about z leaves the (pelvis-yaw frame) foot features unchanged."""
    m = HUMANOID.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    d.qpos[:] = m.qpos0 + rng.uniform(-0.3, 0.3, m.nq)
    d.qpos[3:7] = [1, 0, 0, 0]
    mujoco.mj_kinematics(m, d)
    base = np.asarray(HUMANOID.goal_features(to_mjx(m, d)))
    pelvis = body_id(m, "pelvis")
    # With the root unrotated the pelvis is (nearly) unyawed: features ~ world-frame offsets.
    lf = d.xpos[body_id(m, "left_foot")] - d.xpos[pelvis]
    pw, _, _, pz = d.xquat[pelvis]
    lf_local = Rotation.from_euler("z", 2 * np.arctan2(pz, pw)).as_matrix().T @ lf
    np.testing.assert_allclose(base[4:7], lf_local, atol=1e-5)
    for yaw in (0.7, -1.2, 3.0):
        d.qpos[3:7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        mujoco.mj_kinematics(m, d)
        got = np.asarray(HUMANOID.goal_features(to_mjx(m, d)))
        np.testing.assert_allclose(got[4:], base[4:], atol=1e-5)
        np.testing.assert_allclose(wrap(got[2] - yaw), 0, atol=1e-5)
        np.testing.assert_allclose(got[3], base[3], atol=1e-5)


# -- proprioception and contact forces -----------------------------------------------------------


def proprio_reference(name, m, d):
    keep = {"walker": [0, 2, 3, 4, 5, 6, 7, 8], "humanoid": list(range(2, 28))}[name]
    ids = [body_id(m, b) for b in BODIES[name]]
    return np.concatenate([d.qpos[keep], d.qvel, np.clip(d.cfrc_ext[ids], -1, 1).ravel()])


@ROBOTS
def test_proprioception_and_contact_forces_match_mujoco_c(name):
    robot = get_robot(name)
    m_hi, forward, _ = compiled(name)
    size = {"walker": 59, "humanoid": 149}[name]
    assert robot.proprio_size == size
    for d in c_states(name, seed=4):
        assert d.ncon > 0
        d_c = copy.copy(d)
        mujoco.mj_forward(m_hi, d_c)
        mujoco.mj_rnePostConstraint(m_hi, d_c)
        assert np.abs(d_c.cfrc_ext).max() > 10  # in real contact
        cfrc, proprio, act_force = (np.asarray(x) for x in forward(to_mjx(m_hi, d)))
        scale = np.abs(d_c.cfrc_ext).max()
        np.testing.assert_allclose(cfrc, d_c.cfrc_ext, atol=1e-3 * scale)
        expected = proprio_reference(name, m_hi, d_c)
        assert proprio.shape == expected.shape == (size,)
        np.testing.assert_allclose(proprio, expected, atol=5e-3)
        np.testing.assert_allclose(act_force, d_c.actuator_force, rtol=1e-4, atol=1e-3)


# -- fall test ----------------------------------------------------------------------------------


def fallen(robot, qpos):
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    dx = to_mjx(m, d)
    return bool(robot.has_fallen(dx, robot.goal_features(dx)))


def test_walker_fall_rule():
    q0 = WALKER.mj_model.qpos0.copy()

    def q(z=1.3, pitch=0.0):
        out = q0.copy()
        out[0], out[2] = z, pitch
        return out

    assert not fallen(WALKER, q())
    assert not fallen(WALKER, q(z=0.95))
    assert not fallen(WALKER, q(pitch=1.3))
    assert not fallen(WALKER, q(pitch=-1.3))
    assert fallen(WALKER, q(z=0.85))
    assert fallen(WALKER, q(pitch=1.5))
    assert fallen(WALKER, q(pitch=-1.5))
    assert fallen(WALKER, q(z=0.5, pitch=2.0))


def test_humanoid_fall_rule():
    q0 = HUMANOID.mj_model.qpos0.copy()

    def q(z, quat=(1, 0, 0, 0)):
        out = q0.copy()
        out[2], out[3:7] = z, quat
        return out

    assert not fallen(HUMANOID, q(1.3))
    assert not fallen(HUMANOID, q(0.95))
    assert fallen(HUMANOID, q(0.85))
    assert fallen(HUMANOID, q(0.3))
    lying = (np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0)
    assert not fallen(HUMANOID, q(1.2, lying))  # rotations are not restricted
    assert fallen(HUMANOID, q(0.5, lying))


# -- reset noise --------------------------------------------------------------------------------


@ROBOTS
def test_reset_noise_distribution(name):
    robot = get_robot(name)
    m = robot.mj_model
    keys = jax.random.split(jax.random.key(5), 4000)
    qpos, qvel = (np.asarray(x, np.float64) for x in jax.vmap(robot.noisy_initial_state)(keys))
    assert qpos.shape == (4000, m.nq) and qvel.shape == (4000, m.nv)
    noise = qpos - m.qpos0
    plain = np.arange(m.nq)
    if name == "humanoid":
        plain = np.r_[0:3, 7:28]
        quat = qpos[:, 3:7]
        np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1, atol=1e-5)
        assert quat[:, 0].min() > 0.95 and np.abs(quat[:, 1:]).max() < 0.1 / 0.9 + 1e-6
        # Normalization keeps the sign pattern of the noise: (0.1 U) / norm.
        assert np.abs(quat[:, 1:].mean(0)).max() < 0.01
    n = noise[:, plain]
    assert np.abs(n).max() <= 0.1 + 1e-6
    assert np.abs(n).max() > 0.095  # uses the whole interval
    np.testing.assert_allclose(n.mean(0), 0, atol=0.01)
    np.testing.assert_allclose(n.std(0), 0.2 / np.sqrt(12), rtol=0.1)  # U(-0.1, 0.1)
    np.testing.assert_allclose(qvel.mean(0), 0, atol=0.015)
    np.testing.assert_allclose(qvel.std(0), 0.1, rtol=0.1)
    # Entries are independent: qvel correlations are small.
    corr = np.corrcoef(qvel.T) - np.eye(m.nv)
    assert np.abs(corr).max() < 0.1
    # Different keys differ, the same key repeats.
    a = robot.noisy_initial_state(jax.random.key(9))
    b = robot.noisy_initial_state(jax.random.key(9))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


# -- MJX vs C dynamics --------------------------------------------------------------------------


@ROBOTS
def test_control_step_matches_mujoco_c(name):
    """One hsdjax control step == round(0.025 s / timestep) mj_step calls of MuJoCo C, with body
    poses of the new qpos: the published environments read features after dm_control's step,
    whose mj_step1 recomputes positions (mj_step alone leaves them one substep behind)."""
    robot = get_robot(name)
    m = robot.mj_model
    _, _, control_step = compiled(name)
    n_sub = round(CONTROL_DT / m.opt.timestep)
    rng = np.random.default_rng(6)
    airborne = mujoco.MjData(m)
    airborne.qpos[:] = m.qpos0
    airborne.qpos[0 if name == "walker" else 2] += 0.3
    airborne.qvel[:] = rng.normal(0, 0.5, m.nv)
    airborne.ctrl[:] = rng.uniform(-1, 1, m.nu)
    for d in [airborne, *c_states(name, seed=7)]:
        mujoco.mj_forward(m, d)
        out = control_step(to_mjx(m, d), d.ctrl)
        qpos, qvel, cfrc, xpos, features = (np.asarray(x) for x in out)
        d_c = copy.copy(d)
        for _ in range(n_sub):
            mujoco.mj_step(m, d_c)
        mujoco.mj_rnePostConstraint(m, d_c)
        np.testing.assert_allclose(qpos, d_c.qpos, atol=1e-3)
        np.testing.assert_allclose(qvel, d_c.qvel, atol=2e-2)
        scale = max(np.abs(d_c.cfrc_ext).max(), 1.0)
        np.testing.assert_allclose(cfrc, d_c.cfrc_ext, atol=2e-2 * scale)
        stale = np.abs(d_c.xpos - xpos).max()
        mujoco.mj_kinematics(m, d_c)
        np.testing.assert_allclose(xpos, d_c.xpos, atol=2e-3)
        assert stale > 5 * np.abs(d_c.xpos - xpos).max()  # the step's poses are the new ones
        reference = goal_features_reference(name, m, d_c)
        np.testing.assert_allclose(wrap(features - reference), 0, atol=5e-3)
        assert np.abs(d_c.qpos - d.qpos).max() > 1e-3  # the state actually moved
