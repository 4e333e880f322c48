"""Hurdles (appendix A): boxes across the corridor, +1 per hurdle passed.

Hurdle i stands at x_i (x_0 = 1 + U(3, 6), then spacing U(3, 6)) with half-height h ~ U(0.1,
0.3) and its centre at h/2 + 0.01, the published geometry: its top is at 1.5 h + 0.01, in [0.16,
0.46] m, and the box reaches below the floor. S^+ = [distance from the torso to the next hurdle,
its true top height, 1 if not yet cleared] (the published code observes 2h instead: see the
reference's decision list); past the last hurdle it reads [10, 0.1, flag].
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from hsdjax.envs.tasks.base import (
    CORRIDOR_HALF_WIDTH,
    PARK_Z,
    ObstacleLine,
    TaskConfig,
    check_range,
    sample_line,
    uniform,
)  # fmt: skip

HURDLE_HALF_THICKNESS = 0.05
FIRST_OFFSET = 1.0  # x_0 = 1 + U(spacing)
POOL = 1  # the hurdle nearest to the torso (`TaskEnv.nearest`): spacing >= 2.5 m


@dataclasses.dataclass(frozen=True)
class HurdlesConfig(TaskConfig):
    num_obstacles: int = 200
    spacing: tuple[float, float] = (3.0, 6.0)
    half_height: tuple[float, float] = (0.1, 0.3)  # h; the top is at 1.5 h + 0.01

    def validate(self) -> None:
        super().validate()
        check_range("spacing", self.spacing, minimum=2.5)  # the pool assumes obstacles this apart
        check_range("half_height", self.half_height, minimum=1e-3)
        if not (isinstance(self.num_obstacles, int) and self.num_obstacles >= 1):
            raise ValueError(f"num_obstacles={self.num_obstacles!r} must be an int >= 1")


@struct.dataclass
class HurdleCourse:
    x: jax.Array  # (N,) hurdle centres along the corridor, increasing
    half_height: jax.Array  # (N,) h


def hurdle_top(half_height: jax.Array) -> jax.Array:
    return 1.5 * half_height + 0.01


def hurdle_geom(x: jax.Array, half_height: jax.Array):
    """(pos, size) of the box of a hurdle at x with half-height h."""
    pos = jnp.stack([x, jnp.zeros_like(x), half_height / 2 + 0.01], -1)
    size = jnp.stack([jnp.full_like(x, HURDLE_HALF_THICKNESS),
                      jnp.full_like(x, CORRIDOR_HALF_WIDTH), half_height], -1)  # fmt: skip
    return pos, size


def parked(pos: jax.Array, valid: jax.Array) -> jax.Array:
    return jnp.where(valid[:, None], pos, jnp.array([0.0, 0.0, PARK_Z]))


class Hurdles(ObstacleLine):
    name = "hurdles"
    extra_layout = (("next_hurdle_distance", 1), ("next_hurdle_height", 1), ("not_cleared", 1))

    def build(self, spec, robot) -> None:
        c = self.config
        size = (HURDLE_HALF_THICKNESS, CORRIDOR_HALF_WIDTH, c.half_height[1])
        self.add_pool(spec, "hurdle", POOL, mujoco.mjtGeom.mjGEOM_BOX, size)

    def sample_course(self, key):
        c = self.config
        k_x, k_h = jax.random.split(key)
        x = sample_line(k_x, c.num_obstacles, FIRST_OFFSET, c.spacing)
        return HurdleCourse(x, uniform(k_h, c.num_obstacles, c.half_height))

    def arrange(self, model, course, x, extent):  # obstacles >= 3 m apart: follows the torso
        i = self.nearest(course.x, self.passed(course, x), x)[None]
        pos, size = hurdle_geom(course.x[i], course.half_height[i])
        return self.place(model, self.pool_ids, pos, size)

    def extra(self, data, course, progress):
        x, j, last, i = self.next_obstacle(data, course)
        dx = jnp.where(last, 10.0, course.x[j] - x)
        top = jnp.where(last, 0.1, hurdle_top(course.half_height[j]))
        return jnp.stack([dx, top, (i >= progress).astype(jnp.float32)])
