"""HurdlesLimbo (appendix A): hurdles and limbo bars in alternation.

Obstacle i is a hurdle for even i (geometry of `hurdles`) and a bar for odd i (geometry of
`limbo`), spaced U(3, 6) as in both. S^+ = [type (0 hurdle, 1 bar), distance to the next
obstacle, its height, 1 if not yet cleared], where the height is the hurdle's true top or the
bar's top (H + 0.2), one convention with the other two tasks (the published code observes h +
0.02 for hurdles here). Past the last obstacle it reads [0, 10, 0.1, flag].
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
from hsdjax.envs.tasks.hurdles import (
    FIRST_OFFSET,
    HURDLE_HALF_THICKNESS,
    hurdle_geom,
    hurdle_top,
    parked,
)  # fmt: skip
from hsdjax.envs.tasks.limbo import BAR_HEIGHT, BAR_RADIUS, bar_geom, bar_top

# Slot j of the pool of two holds the obstacles i = j (mod 2): slot 0 the hurdles, slot 1 the bars.
POOL = 2


@dataclasses.dataclass(frozen=True)
class HurdlesLimboConfig(TaskConfig):
    num_obstacles: int = 200
    spacing: tuple[float, float] = (3.0, 6.0)
    half_height: tuple[float, float] = (0.1, 0.3)  # hurdles' h
    bar_height: tuple[float, float] = (1.2, 1.5)  # bars' lower edge

    @classmethod
    def for_robot(cls, robot: str) -> HurdlesLimboConfig:
        return cls(bar_height=BAR_HEIGHT[robot])

    def validate(self) -> None:
        super().validate()
        check_range("spacing", self.spacing, minimum=2.5)
        check_range("half_height", self.half_height, minimum=1e-3)
        check_range("bar_height", self.bar_height, minimum=0.0)
        if not (isinstance(self.num_obstacles, int) and self.num_obstacles >= 2):
            raise ValueError(f"num_obstacles={self.num_obstacles!r} must be an int >= 2")


@struct.dataclass
class MixedCourse:
    x: jax.Array  # (N,) obstacle positions, increasing
    size: jax.Array  # (N,) h for hurdles (even i), the lower edge H for bars (odd i)


class HurdlesLimbo(ObstacleLine):
    name = "hurdles_limbo"
    extra_layout = (("next_obstacle_type", 1), ("next_obstacle_distance", 1),
                    ("next_obstacle_height", 1), ("not_cleared", 1))  # fmt: skip

    def build(self, spec, robot) -> None:
        c = self.config
        self.add_pool(spec, "hurdle", 1, mujoco.mjtGeom.mjGEOM_BOX,
                      (HURDLE_HALF_THICKNESS, CORRIDOR_HALF_WIDTH, c.half_height[1]))  # fmt: skip
        self.add_pool(spec, "bar", 1, mujoco.mjtGeom.mjGEOM_CAPSULE,
                      (BAR_RADIUS, CORRIDOR_HALF_WIDTH, 0))  # fmt: skip

    def sample_course(self, key):
        c = self.config
        k_x, k_h, k_b = jax.random.split(key, 3)
        n = c.num_obstacles
        x = sample_line(k_x, n, FIRST_OFFSET, c.spacing)
        h, b = uniform(k_h, n, c.half_height), uniform(k_b, n, c.bar_height)
        return MixedCourse(x, jnp.where(jnp.arange(n) % 2 == 0, h, b))

    def arrange(self, model, course, x, extent):  # obstacles >= 3 m apart: follows the torso
        idx, valid = self.window(self.passed(course, x), POOL, 1, self.config.num_obstacles)
        hurdle, bar = idx[0], idx[1]  # even and odd index of the window
        h_pos, h_size = hurdle_geom(course.x[hurdle][None], course.size[hurdle][None])
        b_pos = bar_geom(course.x[bar][None], course.size[bar][None])
        pos = parked(jnp.concatenate([h_pos, b_pos]), valid)
        size = jnp.concatenate([h_size, model.geom_size[self.pool_ids[1:]]])
        return self.place(model, self.pool_ids, pos, size)

    def extra(self, data, course, progress):
        x, j, last, i = self.next_obstacle(data, course)
        is_bar = j % 2 == 1
        height = jnp.where(is_bar, bar_top(course.size[j]), hurdle_top(course.size[j]))
        kind = jnp.where(last, 0.0, is_bar.astype(jnp.float32))
        dx = jnp.where(last, 10.0, course.x[j] - x)
        height = jnp.where(last, 0.1, height)
        return jnp.stack([kind, dx, height, (i >= progress).astype(jnp.float32)])
