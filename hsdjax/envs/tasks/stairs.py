"""Stairs (appendix A): 10 steps up, a platform, 10 steps down.

From x = 3 the course packs, without gaps, 10 steps of heights 0.2, 0.4, ..., 2.0, a 6 m
platform at 2.0 m and 10 steps of heights 2.0, 1.8, ..., 0.2 (the first one flush with the
platform, as published). Each of the 20 steps has a length drawn from U(0.5, 1.0); +1 when the
torso passes a step's centre for the first time (at most 20).

The torso height in S^p (its first entry), in S^g and in the fall test is measured above the
surface under the torso, computed from the known course geometry (the published code casts a
ray). S^+ = [distance to the next step's centre, to the one after it (10 if none), 1 if not yet
cleared]; past the last step it reads [10, 20, flag].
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
    TaskConfig,
    TaskEnv,
    check_range,
    count_behind,
)  # fmt: skip
from hsdjax.envs.tasks.hurdles import parked

# Pieces within reach of the robot: from the one under its rearmost point (`robot_extent`) on.
# Steps are at least 0.5 m long, so 5 pieces cover at least 2 m from that point, the span of a
# robot in a wide stride. Counted from the torso instead, 5 pieces left only 1 m either side of
# its piece, and a leg stretched forward at the end of a short step reached a riser not placed.
POOL = 5


@dataclasses.dataclass(frozen=True)
class StairsConfig(TaskConfig):
    num_steps: int = 10  # each way
    step_height: float = 0.2
    step_length: tuple[float, float] = (0.5, 1.0)
    platform_length: float = 6.0
    start: float = 3.0

    def validate(self) -> None:
        super().validate()
        check_range("step_length", self.step_length, minimum=0.3)
        if not (isinstance(self.num_steps, int) and self.num_steps >= 1):
            raise ValueError(f"num_steps={self.num_steps!r} must be an int >= 1")
        if not self.step_height > 0 or not self.platform_length > 0:
            raise ValueError(
                f"step_height={self.step_height!r} and platform_length="
                f"{self.platform_length!r} must be > 0"
            )
        # The robot stands at x = 0: a course from behind x = 1 starts it on or inside a step,
        # and every step is a fall (start=-10: the torso is under the platform's surface).
        if not self.start >= 1.0:
            raise ValueError(
                f"start={self.start!r} must be >= 1.0 (m): the robot starts at x = 0, in front of "
                "the first step"
            )


@struct.dataclass
class StairsCourse:
    start: jax.Array  # (P,) x where each piece begins: up steps, the platform, down steps
    length: jax.Array  # (P,)
    height: jax.Array  # (P,) top of each piece above the floor
    centres: jax.Array  # (2 * num_steps,) centres of the rewarded steps (platform excluded)


class Stairs(TaskEnv):
    name = "stairs"
    extra_layout = (("next_step_distance", 1), ("second_step_distance", 1), ("not_cleared", 1))

    @property
    def num_pieces(self) -> int:
        return 2 * self.config.num_steps + 1

    def build(self, spec, robot) -> None:
        c = self.config
        longest = max(c.step_length[1], c.platform_length) / 2
        self.add_pool(spec, "step", POOL, mujoco.mjtGeom.mjGEOM_BOX,
                      (longest, CORRIDOR_HALF_WIDTH, c.num_steps * c.step_height / 2))  # fmt: skip

    def sample_course(self, key):
        c = self.config
        n = c.num_steps
        steps = jax.random.uniform(key, (2 * n,), minval=c.step_length[0],
                                   maxval=c.step_length[1])  # fmt: skip
        length = jnp.concatenate([steps[:n], jnp.array([c.platform_length]), steps[n:]])
        start = c.start + jnp.concatenate([jnp.zeros(1), jnp.cumsum(length)[:-1]])
        up = c.step_height * jnp.arange(1, n + 1)
        height = jnp.concatenate([up, up[-1:], up[::-1]])
        is_step = np.arange(2 * n + 1) != n
        centres = (start + length / 2)[is_step]
        return StairsCourse(start, length, height, centres)

    def passed(self, course, x):
        return count_behind(course.centres, x)

    def surface_height(self, course, x):
        p = count_behind(course.start, x) - 1
        q = jnp.clip(p, 0, self.num_pieces - 1)
        on = (p >= 0) & (x < course.start[q] + course.length[q])
        return jnp.where(on, course.height[q], 0.0)

    def arrange(self, model, course, x, extent):
        rearmost = count_behind(course.start, extent[0]) - 1  # -1: behind the first step
        idx, valid = self.window(rearmost, POOL, 0, self.num_pieces)
        j = jnp.clip(idx, 0, self.num_pieces - 1)
        length, height = course.length[j], course.height[j]
        pos = jnp.stack([course.start[j] + length / 2, jnp.zeros_like(length), height / 2], -1)
        size = jnp.stack([length / 2, jnp.full_like(length, CORRIDOR_HALF_WIDTH), height / 2], -1)
        return self.place(model, self.pool_ids, parked(pos, valid), size)

    def extra(self, data, course, progress):
        x = self.torso_x(data)
        n = course.centres.shape[0]
        i = self.passed(course, x)
        c = lambda k: course.centres[jnp.minimum(k, n - 1)] - x  # noqa: E731
        first = jnp.where(i < n, c(i), 10.0)
        second = jnp.where(i + 1 < n, c(i + 1), jnp.where(i < n, 10.0, 20.0))
        return jnp.stack([first, second, (i >= progress).astype(jnp.float32)])
