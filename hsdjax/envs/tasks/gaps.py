"""Gaps (appendix A): platforms separated by gaps whose floor is lava.

There is no floor. The robot starts on a platform spanning x in [-8, 4]; from x = 4 gaps of
width U(0.2, 0.7) and platforms of length U(0.5, 2.5) (Humanoid U(1.0, 2.5)) alternate, all
platform tops at z = 0. +1 when the torso passes the start of a platform for the first time.
Touching the lava at any physics substep ends the episode with reward -1 (terminal).

The published code fills every gap with a lava box whose top is 5 cm below the platforms. Here
the lava is that level, z = -0.05, tested geometrically at every substep: a robot geom's lowest
point below it inside a gap ends the episode. It is drawn as a plane that collides with nothing,
so it costs no contact pairs (a colliding plane would add one per robot geom, and would hold up
feet pressed deep into a platform). S^+ = [distance to the start of the next gap, to the start
of the next platform, 1 if that platform is not yet reached].
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from hsdjax.envs.tasks.base import (
    CORRIDOR_HALF_WIDTH,
    PARK_Z,
    TaskConfig,
    TaskEnv,
    check_range,
    count_behind,
)  # fmt: skip
from hsdjax.envs.tasks.hurdles import parked

PLATFORM_HALF_THICKNESS = 0.1
LAVA_DEPTH = 0.05
COURSE_START = 4.0
# Platforms from the one at or behind the robot's rearmost point (`robot_extent`) on: at least
# 0.7 m from one platform's start to the next, so 4 cover at least 2.1 m from that point. A
# platform missing under a foot would be lava there.
POOL = 4
PLATFORM_LENGTH = {"walker": (0.5, 2.5), "humanoid": (1.0, 2.5)}


@dataclasses.dataclass(frozen=True)
class GapsConfig(TaskConfig):
    num_platforms: int = 200
    gap_width: tuple[float, float] = (0.2, 0.7)
    platform_length: tuple[float, float] = (0.5, 2.5)  # `for_robot` sets the Humanoid's

    @classmethod
    def for_robot(cls, robot: str) -> GapsConfig:
        return cls(platform_length=PLATFORM_LENGTH[robot])

    def validate(self) -> None:
        super().validate()
        check_range("gap_width", self.gap_width, minimum=0.0)
        check_range("platform_length", self.platform_length, minimum=0.5)
        if not (isinstance(self.num_platforms, int) and self.num_platforms >= 1):
            raise ValueError(f"num_platforms={self.num_platforms!r} must be an int >= 1")


@struct.dataclass
class GapsCourse:
    gap_start: jax.Array  # (N,) where gap i begins
    platform_start: jax.Array  # (N,) where platform i (after gap i) begins
    platform_length: jax.Array  # (N,)


def lava_reached(geoms: np.ndarray, radius: np.ndarray, half_length: np.ndarray,
                 platforms: np.ndarray):  # fmt: skip
    """A substep monitor: does any robot geom reach the lava level inside a gap?

    `geoms` are the robot's capsules (`half_length` > 0) and spheres (0). A capsule's lowest
    point is on one of its two end spheres; an end counts when it dips below -LAVA_DEPTH where
    no placed `platforms` geom (the start platform, the pool) lies above its x. A foot pressed
    into a platform (noisy resets start some robots up to 7 cm deep) is standing, not in a gap.
    """
    sign = jnp.array([-1.0, 1.0])[None, :, None]

    def monitor(model, data):
        axis = data.geom_xmat[geoms][:, :, 2]  # the geoms' local z in world coordinates
        ends = data.geom_xpos[geoms][:, None] + sign * (half_length[:, None, None] * axis[:, None])
        low = ends[..., 2] - radius[:, None] < -LAVA_DEPTH
        centre, half = model.geom_pos[platforms], model.geom_size[platforms, 0]
        placed = centre[:, 2] > PARK_Z / 2
        over = jnp.any(placed & (jnp.abs(ends[..., :1] - centre[:, 0]) <= half), axis=-1)
        return {"lava": jnp.any(low & ~over)}

    return monitor


class Gaps(TaskEnv):
    name = "gaps"
    extra_layout = (("next_gap_distance", 1), ("next_platform_distance", 1), ("not_reached", 1))

    def build(self, spec, robot) -> None:
        c = self.config
        spec.delete(spec.geom("floor"))
        w = CORRIDOR_HALF_WIDTH
        spec.worldbody.add_geom(
            name="start_platform", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[(COURSE_START + 8) / 2, w, PLATFORM_HALF_THICKNESS],
            pos=[(COURSE_START - 8) / 2, 0, -PLATFORM_HALF_THICKNESS],
            contype=1, conaffinity=1, rgba=[0.6, 0.6, 0.6, 1],
        )  # fmt: skip
        spec.worldbody.add_geom(
            name="lava", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[100, w, 0.1],
            pos=[92, 0, -LAVA_DEPTH], contype=0, conaffinity=0, rgba=[1.0, 0.35, 0.05, 1],
        )  # fmt: skip
        self.add_pool(spec, "platform", POOL, mujoco.mjtGeom.mjGEOM_BOX,
                      (c.platform_length[1] / 2, w, PLATFORM_HALF_THICKNESS))  # fmt: skip

    def __init__(self, robot, config):
        super().__init__(robot, config)
        self.monitor = self._lava_monitor()  # built, and its geoms checked, when made

    def _lava_monitor(self):
        m, geoms = self.mj_model, self._robot_geoms
        kinds = {mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE}
        if not set(m.geom_type[geoms].tolist()) <= {int(k) for k in kinds}:
            raise NotImplementedError("Gaps' lava test knows capsule and sphere robot geoms only")
        capsule = m.geom_type[geoms] == mujoco.mjtGeom.mjGEOM_CAPSULE
        half_length = np.where(capsule, m.geom_size[geoms, 1], 0.0).astype(np.float32)
        platforms = np.concatenate([self.geom_ids(["start_platform"]), self.pool_ids])
        return lava_reached(geoms, m.geom_size[geoms, 0].astype(np.float32), half_length, platforms)

    def sample_course(self, key):
        c = self.config
        n = c.num_platforms
        k_gap, k_len = jax.random.split(key)
        gap = jax.random.uniform(k_gap, (n,), minval=c.gap_width[0], maxval=c.gap_width[1])
        length = jax.random.uniform(k_len, (n,), minval=c.platform_length[0],
                                    maxval=c.platform_length[1])  # fmt: skip
        period = gap + length
        gap_start = COURSE_START + jnp.concatenate([jnp.zeros(1), jnp.cumsum(period)[:-1]])
        return GapsCourse(gap_start, gap_start + gap, length)

    def passed(self, course, x):
        return count_behind(course.platform_start, x)

    def arrange(self, model, course, x, extent):
        rearmost = count_behind(course.platform_start, extent[0]) - 1  # -1: the start platform
        idx, valid = self.window(rearmost, POOL, 0, self.config.num_platforms)
        j = jnp.clip(idx, 0, self.config.num_platforms - 1)
        length = course.platform_length[j]
        pos = jnp.stack([course.platform_start[j] + length / 2, jnp.zeros_like(length),
                         jnp.full_like(length, -PLATFORM_HALF_THICKNESS)], -1)  # fmt: skip
        size = jnp.stack([length / 2, jnp.full_like(length, CORRIDOR_HALF_WIDTH),
                          jnp.full_like(length, PLATFORM_HALF_THICKNESS)], -1)  # fmt: skip
        return self.place(model, self.pool_ids, parked(pos, valid), size)

    def outcome(self, data, course, events, features):
        return jnp.zeros((), jnp.float32), events["lava"], events["lava"]

    def extra(self, data, course, progress):
        x = self.torso_x(data)
        n = self.config.num_platforms
        g = count_behind(course.gap_start, x)
        p = self.passed(course, x)
        dg = jnp.where(g < n, course.gap_start[jnp.minimum(g, n - 1)] - x, 10.0)
        dp = jnp.where(p < n, course.platform_start[jnp.minimum(p, n - 1)] - x, 10.0)
        return jnp.stack([dg, dp, (p >= progress).astype(jnp.float32)])
