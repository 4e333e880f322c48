"""The planar Walker (appendix B.1): 6 torque-controlled joints, 7 goal features."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hsdjax._mjx import mjx
from hsdjax.goal_spaces import walker_goal_space
from hsdjax.robots.base import ASSETS, Robot

# qpos layout of assets/walker.xml: rootz (torso height), rootx, rooty (pitch), then the legs.
ROOTZ, ROOTX, ROOTY = 0, 1, 2
BODIES = ("torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot")
TORSO, RIGHT_FOOT, LEFT_FOOT = 1, 4, 7  # body ids in assets/walker.xml
FALL_HEIGHT = 0.9  # appendix B.1: invalid below 0.9 m ...
FALL_PITCH = 1.4  # ... or with |pitch| > 1.4 rad


def goal_features(data: mjx.Data) -> jax.Array:
    """S^g: [height, x, pitch, left foot x, z, right foot x, z], feet in the torso frame."""
    torso_rot = data.xmat[TORSO]

    def foot(body: int) -> jax.Array:
        local = (data.xpos[body] - data.xpos[TORSO]) @ torso_rot  # world -> torso frame
        return local[jnp.array([0, 2])]

    q = data.qpos
    return jnp.concatenate([q[jnp.array([ROOTZ, ROOTX, ROOTY])], foot(LEFT_FOOT), foot(RIGHT_FOOT)])


def has_fallen(data: mjx.Data, features: jax.Array) -> jax.Array:
    del data
    return (features[0] < FALL_HEIGHT) | (jnp.abs(features[2]) > FALL_PITCH)


WALKER = Robot(
    name="walker",
    xml=ASSETS / "walker.xml",
    substeps=5,
    goal_space=walker_goal_space(),
    bodies=BODIES,
    delta_qpos=(ROOTX,),
    free_quat=None,
    goal_features=goal_features,
    has_fallen=has_fallen,
    height_feature=0,
)
