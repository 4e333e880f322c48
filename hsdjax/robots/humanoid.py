"""The position-controlled Humanoid (appendix B.2): 21 PD-servo joints, 10 goal features."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hsdjax._mjx import mjx
from hsdjax.goal_spaces import humanoid_goal_space
from hsdjax.robots.base import ASSETS, Robot
from hsdjax.rotations import quat_conj, quat_rotate, twist_swing, yaw_twist

BODIES = (
    "torso", "head", "lower_waist", "pelvis",
    "right_thigh", "right_shin", "right_foot", "left_thigh", "left_shin", "left_foot",
    "right_upper_arm", "right_lower_arm", "right_hand",
    "left_upper_arm", "left_lower_arm", "left_hand",
)  # fmt: skip
TORSO, PELVIS, RIGHT_FOOT, LEFT_FOOT = 1, 4, 7, 10  # body ids in assets/humanoid.xml
FALL_HEIGHT = 0.9  # appendix B.2: valid while the torso is at least 0.9 m above ground


def goal_features(data: mjx.Data) -> jax.Array:
    """S^g: [x, height, yaw, pitch (swing about y), left foot xyz, right foot xyz].

    Yaw and pitch come from the twist-and-swing decomposition of the root orientation. Feet are
    relative to the pelvis and expressed in the pelvis' yaw frame: we apply the inverse of the
    pelvis' z-twist (the published code applies the forward rotation; see the reference's
    decision list).
    """
    q = data.qpos
    yaw, pitch, _ = twist_swing(q[3:7])
    unyaw = quat_conj(yaw_twist(data.xquat[PELVIS]))

    def foot(body: int) -> jax.Array:
        return quat_rotate(unyaw, data.xpos[body] - data.xpos[PELVIS])

    root = jnp.stack([q[0], q[2], yaw, pitch])
    return jnp.concatenate([root, foot(LEFT_FOOT), foot(RIGHT_FOOT)])


def has_fallen(data: mjx.Data, features: jax.Array) -> jax.Array:
    del data
    return features[1] < FALL_HEIGHT


HUMANOID = Robot(
    name="humanoid",
    xml=ASSETS / "humanoid.xml",
    substeps=5,
    goal_space=humanoid_goal_space(),
    bodies=BODIES,
    delta_qpos=(0, 1),
    free_quat=3,
    goal_features=goal_features,
    has_fallen=has_fallen,
    height_feature=1,
)
