"""Limbo (appendix A): bars to pass under, +1 per bar passed.

Bars are capsules of radius 0.1 across the corridor at x_i (spaced as hurdles). Bar i's lower
edge is at H_i ~ U(1.2, 1.5) m for the Walker (appendix A) and U(1.0, 1.3) m for the Humanoid,
as the published code draws it. Appendix A gives U(0.9, 1.2) for the Humanoid, which its own
validity rule rules out: the Humanoid is valid while its torso body is at least 0.9 m high
(appendix B.2), and its torso capsule (radius 0.07, centred on that body) then reaches at least
0.97 m in any orientation, so the 23% of such bars whose lower edge is below 0.97 m could not be
passed without falling (`--env bar_height=0.9,1.2` restores the range). Touching a bar is not
penalized.
S^+ = [distance to the next bar, the height of its top (H + 0.2), 1 if not yet cleared]; past
the last bar it reads [1, 2, flag], as published.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from hsdjax.envs.tasks.base import (
    CORRIDOR_HALF_WIDTH,
    ObstacleLine,
    TaskConfig,
    check_range,
    sample_line,
    uniform,
)  # fmt: skip
from hsdjax.envs.tasks.hurdles import FIRST_OFFSET, POOL

BAR_RADIUS = 0.1
BAR_HEIGHT = {"walker": (1.2, 1.5), "humanoid": (1.0, 1.3)}  # lower edge (module doc)


@dataclasses.dataclass(frozen=True)
class LimboConfig(TaskConfig):
    num_obstacles: int = 200
    spacing: tuple[float, float] = (3.0, 6.0)
    bar_height: tuple[float, float] = (1.2, 1.5)  # lower edge; `for_robot` sets the Humanoid's

    @classmethod
    def for_robot(cls, robot: str) -> LimboConfig:
        return cls(bar_height=BAR_HEIGHT[robot])

    def validate(self) -> None:
        super().validate()
        check_range("spacing", self.spacing, minimum=2.5)
        check_range("bar_height", self.bar_height, minimum=0.0)
        if not (isinstance(self.num_obstacles, int) and self.num_obstacles >= 1):
            raise ValueError(f"num_obstacles={self.num_obstacles!r} must be an int >= 1")


@struct.dataclass
class BarCourse:
    x: jax.Array  # (N,) bar positions, increasing
    height: jax.Array  # (N,) lower edge H


def bar_geom(x: jax.Array, height: jax.Array) -> jax.Array:
    """Centre of the capsule of a bar at x whose lower edge is at `height` (its size is fixed)."""
    return jnp.stack([x, jnp.zeros_like(x), height + BAR_RADIUS], -1)


def bar_top(height: jax.Array) -> jax.Array:
    return height + 2 * BAR_RADIUS


class Limbo(ObstacleLine):
    name = "limbo"
    extra_layout = (("next_bar_distance", 1), ("next_bar_top", 1), ("not_cleared", 1))

    def build(self, spec, robot) -> None:
        self.add_pool(spec, "bar", POOL, mujoco.mjtGeom.mjGEOM_CAPSULE,
                      (BAR_RADIUS, CORRIDOR_HALF_WIDTH, 0))  # fmt: skip

    def sample_course(self, key):
        c = self.config
        k_x, k_h = jax.random.split(key)
        x = sample_line(k_x, c.num_obstacles, FIRST_OFFSET, c.spacing)
        return BarCourse(x, uniform(k_h, c.num_obstacles, c.bar_height))

    def arrange(self, model, course, x, extent):  # obstacles >= 3 m apart: follows the torso
        i = self.nearest(course.x, self.passed(course, x), x)[None]
        return self.place(model, self.pool_ids, bar_geom(course.x[i], course.height[i]))

    def extra(self, data, course, progress):
        x, j, last, i = self.next_obstacle(data, course)
        dx = jnp.where(last, 1.0, course.x[j] - x)
        top = jnp.where(last, 2.0, bar_top(course.height[j]))
        return jnp.stack([dx, top, (i >= progress).astype(jnp.float32)])
