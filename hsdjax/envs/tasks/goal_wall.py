"""GoalWall (appendix A): kick a ball into a target on a wall, 250 steps.

A ball (radius 0.15 m, 0.1 kg) lies 2.5 m ahead of the Walker (1 m ahead of the Humanoid); a
wall stands 4 m behind the ball with a circular target of 0.8 m diameter centred 1 m above the
ground. The Walker's ball moves in the sagittal plane only (slides along x and z, hinge about
y); the Humanoid's is free. At reset the ball's position gets N(0, 0.01) noise and its rotation
N(0, 0.1). The episode ends when the ball first touches the wall (checked at every physics
substep): reward 1 if the ball's centre is at that substep within 0.4 m of the target's centre,
else 0. No reward if the torso is past the line 2.5 m before the wall.

The wall collides with the ball only (the robot cannot score once past the line, and robot-wall
contacts would add one contact pair per robot geom). S^+ = [ball x - torso x, (Humanoid: ball y
- torso y,) ball z, (Walker: ball pitch wrapped to [-pi, pi],) ball velocities (Walker: vx, vz,
wy; Humanoid: 6)].

Contacts. The published ball has condim 6 and priority 1, so every contact it makes gets 6
dimensions (10 constraint rows each, against 4 for condim 3). Here only the ball-floor contact
keeps them, as an explicit pair with the parameters that priority gave it (same rolling ball);
ball-robot contacts have condim 3 (sliding friction 0.7 as published, no torsional or rolling
friction 0.005), which puts them in the robot's capped condim-3 group instead of a group of
their own, one candidate per robot geom (Humanoid: 19); the ball-wall pair is condim 1, since
its first contact ends the episode. That took the Humanoid's candidate contacts from 45 to 26.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from hsdjax.envs.tasks.base import TaskConfig, TaskEnv, axis_quat
from hsdjax.rotations import quat_mul

BALL_RADIUS = 0.15
BALL_MASS = 0.1
BALL_START_Z = 0.25  # dropped onto the floor at reset, as published
WALL_DISTANCE = 4.0  # from the ball's start
LINE_BEFORE_WALL = 2.5
TARGET_HEIGHT = 1.0
TARGET_RADIUS = 0.4
BALL_FRICTION = (0.7, 0.005, 0.005)  # sliding, torsional, rolling (published)
BALL_SOLREF = (-10000.0, -30.0)  # direct stiffness and damping (published)
BALL_DISTANCE = {"walker": 2.5, "humanoid": 1.0}


@dataclasses.dataclass(frozen=True)
class GoalWallConfig(TaskConfig):
    episode_length: int = 250
    ball_distance: float = 2.5  # `for_robot` sets the Humanoid's 1 m
    position_noise: float = 0.01  # std of the ball's start position
    rotation_noise: float = 0.1  # std of the ball's start rotation (rad)

    @classmethod
    def for_robot(cls, robot: str) -> GoalWallConfig:
        return cls(ball_distance=BALL_DISTANCE[robot])

    def validate(self) -> None:
        super().validate()
        if not self.ball_distance > 0.5:
            raise ValueError(f"ball_distance={self.ball_distance!r} must be > 0.5 (m)")
        if self.position_noise < 0 or self.rotation_noise < 0:
            raise ValueError("position_noise and rotation_noise must be >= 0")


@struct.dataclass
class NoCourse:
    wall_x: jax.Array  # kept in the state for the observation's consumers and the renderer


class GoalWall(TaskEnv):
    name = "goal_wall"
    walls = False  # the published task has no corridor (only the obstacle courses do)

    def __init__(self, robot, config):
        self.planar = robot.name == "walker"
        self.extra_layout = (
            (("ball_dx", 1), ("ball_z", 1), ("ball_pitch", 1), ("ball_velocity", 3))
            if self.planar
            else (("ball_dx", 1), ("ball_dy", 1), ("ball_z", 1), ("ball_velocity", 6))
        )
        super().__init__(robot, config)
        m = self.mj_model
        self.ball_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ball")
        self.ball_geom, self.wall_geom = self.geom_ids(["ball", "wall"])
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "ball_x" if self.planar else "ball")
        self.ball_qpos, self.ball_dof = int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
        self.wall_x = config.ball_distance + WALL_DISTANCE
        self.line_x = self.wall_x - LINE_BEFORE_WALL

    def build(self, spec, robot) -> None:
        c = self.config
        wall_x = c.ball_distance + WALL_DISTANCE
        ball = spec.worldbody.add_body(name="ball", pos=[c.ball_distance, 0, BALL_START_Z])
        if robot.name == "walker":
            slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
            for name, jt, axis in (("ball_x", slide, (1, 0, 0)), ("ball_z", slide, (0, 0, 1)),
                                   ("ball_pitch", hinge, (0, 1, 0))):  # fmt: skip
                ball.add_joint(name=name, type=jt, axis=list(axis), damping=0, armature=0,
                               limited=False)  # fmt: skip
        else:
            ball.add_freejoint(name="ball")
        # Robot geoms (contype 1) meet the ball through its conaffinity; with priority 1 the
        # ball's condim 3, friction and solref hold for those contacts.
        ball_geom = ball.add_geom(
            name="ball", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[BALL_RADIUS, 0, 0],
            mass=BALL_MASS, condim=3, friction=list(BALL_FRICTION), solref=list(BALL_SOLREF),
            priority=1, contype=0, conaffinity=1, rgba=[0.9, 0.9, 0.9, 1],
        )  # fmt: skip
        spec.worldbody.add_geom(
            name="wall", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 3, 0.1], pos=[wall_x, 0, 1],
            quat=axis_quat((0, 1, 0), -90),  # the plane's normal (local z) faces -x
            contype=0, conaffinity=0, rgba=[0.5, 0.5, 0.6, 1],
        )  # fmt: skip
        # The ball meets world geoms (the floor, the wall) only through these pairs.
        spec.add_exclude(bodyname1="world", bodyname2="ball")
        slide, spin, roll = BALL_FRICTION
        spec.add_pair(
            name="ball_floor", geomname1="ball", geomname2="floor", condim=6,
            friction=[slide, slide, spin, roll, roll], solref=list(BALL_SOLREF),
            solimp=list(ball_geom.solimp),
        )  # fmt: skip
        spec.add_pair(name="ball_wall", geomname1="ball", geomname2="wall", condim=1,
                      solref=list(BALL_SOLREF), solimp=list(ball_geom.solimp))  # fmt: skip
        spec.worldbody.add_site(
            name="target", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[TARGET_RADIUS, 0.01, 0],
            pos=[wall_x - 0.02, 0, TARGET_HEIGHT], quat=axis_quat((0, 1, 0), 90),
            rgba=[0.2, 0.8, 0.2, 1],
        )  # fmt: skip
        spec.worldbody.add_site(name="line", type=mujoco.mjtGeom.mjGEOM_BOX,
                                size=[0.02, 3, 0.005], pos=[wall_x - LINE_BEFORE_WALL, 0, 0.005],
                                rgba=[1, 1, 1, 1])  # fmt: skip

    def task_initial_state(self, key, qpos, qvel):
        c = self.config
        k_pos, k_rot = jax.random.split(key)
        a = self.ball_qpos
        if self.planar:  # x and z slides (offsets from the body's position), pitch hinge
            shift = c.position_noise * jax.random.normal(k_pos, (2,))
            noise = jnp.concatenate([shift, c.rotation_noise * jax.random.normal(k_rot, (1,))])
            return qpos.at[a : a + 3].add(noise), qvel
        pos = qpos[a : a + 3] + c.position_noise * jax.random.normal(k_pos, (3,))
        rotvec = c.rotation_noise * jax.random.normal(k_rot, (3,))
        angle = jnp.linalg.norm(rotvec) + 1e-12
        dq = jnp.concatenate([jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * rotvec / angle])
        quat = quat_mul(dq, qpos[a + 3 : a + 7])
        return qpos.at[a : a + 3].set(pos).at[a + 3 : a + 7].set(quat), qvel

    def sample_course(self, key):
        return NoCourse(jnp.asarray(self.wall_x, jnp.float32))

    @property
    def monitor(self):
        ball, wall, ball_body = int(self.ball_geom), int(self.wall_geom), self.ball_body

        def wall_hit(model, data):
            c = data._impl.contact
            pair = ((c.geom[:, 0] == ball) & (c.geom[:, 1] == wall)) | (
                (c.geom[:, 0] == wall) & (c.geom[:, 1] == ball)
            )
            hit = jnp.any(pair & (c.dist < 0))
            p = data.xpos[ball_body]
            inside = jnp.hypot(p[1], p[2] - TARGET_HEIGHT) <= TARGET_RADIUS
            return {"hit": hit, "in_target": hit & inside}

        return wall_hit

    @staticmethod
    def combine_events(seen, new):
        # Where the ball was at its first wall contact decides, as published: a ball that
        # touches outside the target and slides into it later in the same step does not score.
        in_target = jnp.where(seen["hit"], seen["in_target"], new["in_target"])
        return {"hit": seen["hit"] | new["hit"], "in_target": in_target}

    def outcome(self, data, course, events, features):
        scored = events["in_target"] & (self.torso_x(data) <= self.line_x)
        return scored.astype(jnp.float32), events["hit"], jnp.zeros((), bool)

    def extra(self, data, course, progress):
        torso = data.xpos[self.robot.body_ids[0]]
        q, v = data.qpos, data.qvel
        a, d = self.ball_qpos, self.ball_dof
        ball = data.xpos[self.ball_body]
        if self.planar:
            pitch = jnp.mod(q[a + 2] + jnp.pi, 2 * jnp.pi) - jnp.pi
            return jnp.concatenate([jnp.stack([ball[0] - torso[0], ball[2], pitch]), v[d : d + 3]])
        rel = jnp.stack([ball[0] - torso[0], ball[1] - torso[1], ball[2]])
        return jnp.concatenate([rel, v[d : d + 6]])


def scene_model(env: GoalWall, published_ball_condim: int | None = None) -> mujoco.MjModel:
    """`env`'s MuJoCo model built again: as the environment has it (None), or with the published
    ball (as published: priority 1 and `published_ball_condim` for every contact it makes, no
    pairs), for comparisons with the published contacts (tests, `benchmarks/goal_wall_ball.py`).
    Geom, body and joint ids are the same in both."""
    spec = env.scene_spec(env.robot)
    if published_ball_condim is not None:
        for element in [*spec.pairs, *spec.excludes]:
            spec.delete(element)
        ball = spec.geom("ball")
        ball.condim, ball.contype, ball.conaffinity = published_ball_condim, 3, 1
        spec.geom("wall").conaffinity = 2  # the ball's contype bit 2: the wall meets it only
    return spec.compile()
