"""PoleBalance (appendix A): keep a pole upright on the robot, +1 per step.

A capsule pole (0.5 m, 0.5 kg) is attached to the top of the robot's topmost body: the
Walker's torso through a hinge about y, the Humanoid's head through a ball joint (limited to
90 degrees). The head has no joint of its own, so the pole is a child of the torso placed at the
head's top; that keeps it last in the body tree and every robot index unchanged. At reset the
pole's joint position and velocity get N(0, 0.01) noise. Each step is worth 1 while the pole's
vertical extent is at least 80% of its length; the step on which it drops below ends the
episode with 0 (a fall still gives -1). S^+ is the pole joint's position and velocity
(Walker: angle, angular velocity; Humanoid: quaternion, angular velocity), the real velocity
where the published code reads the position twice.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from hsdjax.envs.tasks.base import TaskConfig, TaskEnv
from hsdjax.rotations import quat_mul

POLE_MOUNT = {"walker": 0.3, "humanoid": 0.19 + 0.09}  # torso top; head centre + head radius
POLE_RADIUS = {"walker": 0.05, "humanoid": 0.02}
# The robots' joint default (the published pole inherits it). Without it the thin Humanoid pole's
# tiny inertia about its own axis makes the ball joint spin up at the 5 ms physics step.
POLE_ARMATURE = 0.01


@dataclasses.dataclass(frozen=True)
class PoleBalanceConfig(TaskConfig):
    pole_length: float = 0.5
    pole_mass: float = 0.5
    noise: float = 0.01  # std of the pole joint's start position and velocity
    upright_fraction: float = 0.8  # the pole falls when its vertical extent drops below this

    def validate(self) -> None:
        super().validate()
        if not (self.pole_length > 0 and self.pole_mass > 0 and self.noise >= 0):
            raise ValueError("pole_length and pole_mass must be > 0 and noise >= 0")
        if not 0 < self.upright_fraction < 1:
            raise ValueError(f"upright_fraction={self.upright_fraction!r} must be in (0, 1)")


@struct.dataclass
class NoCourse:
    pass


class PoleBalance(TaskEnv):
    name = "pole_balance"
    walls = False  # the published task has no corridor (only the obstacle courses do)

    def __init__(self, robot, config):
        self.planar = robot.name == "walker"
        self.extra_layout = (
            (("pole_angle", 1), ("pole_angular_velocity", 1))
            if self.planar
            else (("pole_quaternion", 4), ("pole_angular_velocity", 3))
        )
        super().__init__(robot, config)
        m = self.mj_model
        self.pole_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pole")
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "pole")
        self.pole_qpos, self.pole_dof = int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])

    def build(self, spec, robot) -> None:
        c = self.config
        pole = spec.body("torso").add_body(name="pole", pos=[0, 0, POLE_MOUNT[robot.name]])
        if self.planar:
            pole.add_joint(name="pole", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0],
                           damping=0.1, armature=POLE_ARMATURE, limited=False)  # fmt: skip
        else:
            pole.add_joint(name="pole", type=mujoco.mjtJoint.mjJNT_BALL, damping=0.1,
                           armature=POLE_ARMATURE, limited=True,
                           range=[0, 90 if spec.compiler.degree else jnp.pi / 2])  # fmt: skip
        pole.add_geom(
            name="pole", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[POLE_RADIUS[robot.name], 0, 0],
            fromto=[0, 0, 0, 0, 0, c.pole_length], mass=c.pole_mass, contype=1, conaffinity=0,
            rgba=[0.9, 0.8, 0.2, 1],
        )  # fmt: skip

    def task_initial_state(self, key, qpos, qvel):
        k_pos, k_vel = jax.random.split(key)
        a, d, s = self.pole_qpos, self.pole_dof, self.config.noise
        if self.planar:
            qpos = qpos.at[a].add(s * jax.random.normal(k_pos))
            return qpos, qvel.at[d].set(s * jax.random.normal(k_vel))
        rotvec = s * jax.random.normal(k_pos, (3,))
        angle = jnp.linalg.norm(rotvec) + 1e-12
        dq = jnp.concatenate([jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * rotvec / angle])
        qpos = qpos.at[a : a + 4].set(quat_mul(dq, qpos[a : a + 4]))
        return qpos, qvel.at[d : d + 3].set(s * jax.random.normal(k_vel, (3,)))

    def sample_course(self, key):
        return NoCourse()

    def pole_upright(self, data) -> jax.Array:
        """Vertical extent of the pole over its length: the world z of its axis."""
        return data.xmat[self.pole_body][2, 2]

    def outcome(self, data, course, events, features):
        alive = self.pole_upright(data) >= self.config.upright_fraction
        return alive.astype(jnp.float32), ~alive, jnp.zeros((), bool)

    def extra(self, data, course, progress):
        a, d = self.pole_qpos, self.pole_dof
        if self.planar:
            return jnp.stack([data.qpos[a], data.qvel[d]])
        return jnp.concatenate([data.qpos[a : a + 4], data.qvel[d : d + 3]])
