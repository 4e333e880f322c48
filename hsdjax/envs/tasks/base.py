"""What the seven benchmark tasks share (appendix A, reference section 3.1).

A task is the robot in a scene built with `mujoco.MjSpec` from the robot's MJCF, plus a course:
every parameter of the episode's obstacles (positions, heights, lengths) drawn at reset and kept
in `state.task.course`, so rewards and observations see the whole course. Only a small fixed
pool of obstacle geoms exists in the model. Before each control step the pool is moved to the
obstacles near the torso by writing `geom_pos` / `geom_size` of a per-environment copy of the
model fields (under `vmap` the copy is batched: a few floats per environment), so the cost of a
step does not depend on the length of the course. Obstacle i always occupies pool slot
i mod K, so a geom the robot touches never jumps while it is within reach. Hurdles and Limbo,
whose obstacles are at least 2.5 m apart, have one slot: the obstacle nearest to the torso, which
switches midway between two (>= 1.25 m from both, 1.5 m at the default spacing), where no robot
geom low enough for a hurdle or high enough for a bar reaches; every pool geom costs one contact
pair per robot geom in every step, touched or not. Stairs and Gaps, whose pieces can be 0.5 m
long, hold the pieces from the one under the robot's rearmost point on (`robot_extent`), not
around the torso: a leg stretched forward reaches more than a step ahead.

Why model fields rather than mocap bodies: obstacles change size as well as position (Gaps'
platforms, Stairs' steps), which mocap cannot express, and MJX reads `geom_size` at run time
(box vertices are built from it in every collision call; `geom_rbound` is only read by the
optional broad phase, which we leave off). Pool geoms are children of the world body, so they
never collide with the floor or with each other.

Episode rules common to all tasks: a fall or a physics error (or Gaps' lava) gives reward -1
and ends the episode (terminal); the time limit (1000 steps, GoalWall 250) ends it without
being terminal (bootstrap). `info["score"]` is the task reward without the fall penalty (the
published evaluation metric; 0 on a step that falls), `info["episode_score"]` its running sum.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from hsdjax._mjx import mjx
from hsdjax.envs import physics
from hsdjax.envs.core import EnvSpec, Observation, RobotEnv, State, tree_where
from hsdjax.robots import Robot

CORRIDOR_HALF_WIDTH = 8.0  # as published: obstacles and side walls span y in [-8, 8]
BACK_WALL_X = -4.0
PARK_Z = -50.0  # pool geoms with no obstacle to show wait here, out of everyone's reach
OBSTACLE_RGBA = (0.8, 0.3, 0.3, 1.0)
# How far beyond its bounding spheres a robot geom may move within one control step: the pool is
# placed once per control step (5 substeps, 25 ms), for the robot's extent at the step's start.
EXTENT_SLACK = 0.1
# Contact bits: robot geoms have contype 1 / conaffinity 0 (no self-collision); the corridor's
# walls only meet the robot's trunk (bit 4), so they cost a few contact pairs, not one per geom.
WALL_BIT = 4
TRUNK_GEOMS = {"walker": ("torso",), "humanoid": ("torso", "butt")}


def axis_quat(axis, degrees: float) -> list[float]:
    """The unit quaternion (w, x, y, z) of a rotation by `degrees` about `axis`."""
    half = np.deg2rad(degrees) / 2
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return [float(np.cos(half)), *(float(a) for a in np.sin(half) * axis)]


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Hyper-parameters every task has; tasks extend it with their course parameters."""

    episode_length: int = 1000

    def validate(self) -> None:
        if not (isinstance(self.episode_length, int) and self.episode_length >= 1):
            raise ValueError(f"episode_length={self.episode_length!r} must be an int >= 1")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not np.isfinite(v):
                raise ValueError(f"{f.name}={v!r} must be finite")


@struct.dataclass
class TaskState:
    course: Any  # the episode's obstacle parameters (task-specific pytree)
    progress: jax.Array  # int32: obstacles (steps, platforms) passed so far, a running maximum
    score: jax.Array  # float32: sum of the task reward without the fall penalty, this episode


class TaskEnv(RobotEnv):
    """Base of the benchmark tasks. Subclasses define the scene, the course and the rewards.

    Subclass hooks:
      build(spec): add the task's geoms and bodies to the robot's `MjSpec`.
      sample_course(key): the course pytree of one episode.
      arrange(model, course, x, extent): the model with the pool geoms placed for torso x and
        the robot's `robot_extent` (default: as is).
      passed(course, x): how many rewarded positions lie behind torso x (default 0).
      extra(data, course, progress): S^+.
      outcome(data, course, events, features): (task reward, ended, failed) of a step beyond
        the obstacle count: the task ends the episode (terminal), failing it like a fall
        (reward -1) if `failed` (default: nothing).
      monitor(model, data): booleans folded over the physics substeps (default none) by
        combine_events(seen, new) (default: OR).
      surface_height(course, x): ground height under x (Stairs; default 0).
    """

    name: str = ""
    extra_layout: tuple[tuple[str, int], ...] = ()
    walls: bool = True  # the corridor: side walls (Humanoid; the Walker is planar), back wall

    def __init__(self, robot: Robot, config: TaskConfig):
        config.validate()
        self.config = config
        self._pool_names: list[str] = []
        super().__init__(robot, self.scene_spec(robot).compile())
        m = self.mj_model
        self.pool_ids = self.geom_ids(self._pool_names)
        self.robot_nq, self.robot_nv = robot.mj_model.nq, robot.mj_model.nv
        if robot.mj_model.nbody > m.nbody or any(
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i)
            != mujoco.mj_id2name(robot.mj_model, mujoco.mjtObj.mjOBJ_BODY, i)
            for i in range(robot.mj_model.nbody)
        ):
            raise AssertionError("task bodies must come after the robot's in the body tree")
        self._robot_geoms = np.flatnonzero(
            (m.geom_bodyid > 0) & (m.geom_bodyid < robot.mj_model.nbody)
        )
        self._robot_rbound = m.geom_rbound[self._robot_geoms].astype(np.float32)
        self.spec = EnvSpec(
            robot=robot.name,
            task=self.name,
            proprio_size=robot.proprio_size,
            extra_size=sum(n for _, n in self.extra_layout),
            goal_feature_size=robot.goal_space.dim,
            action_size=robot.action_size,
            action_low=-1.0,
            action_high=1.0,
            goal_space=robot.goal_space,
            episode_length=config.episode_length,
            control_dt=robot.control_dt,
            extra_layout=self.extra_layout,
        )

    # -- scene helpers ---------------------------------------------------------------------------

    def scene_spec(self, robot: Robot) -> mujoco.MjSpec:
        """The task's scene, uncompiled: the robot's XML, the corridor walls, `build`."""
        spec = mujoco.MjSpec.from_file(str(robot.xml))
        spec.modelname = f"{robot.name}_{self.name}"
        if self.walls:
            self._add_walls(spec, robot.name)
        self.build(spec, robot)
        return spec

    @staticmethod
    def _add_walls(spec: mujoco.MjSpec, robot_name: str) -> None:
        for name in TRUNK_GEOMS[robot_name]:
            spec.geom(name).contype = spec.geom(name).contype | WALL_BIT
        w = CORRIDOR_HALF_WIDTH
        # A plane collides along its local z; these rotations turn it to face into the corridor.
        walls = [("wall_back", (BACK_WALL_X, 0, 0), axis_quat((0, 1, 0), 90))]  # normal +x
        if robot_name != "walker":  # the planar Walker stays at y = 0: side walls would only cost
            walls.append(("wall_left", (0, w, 0), axis_quat((1, 0, 0), 90)))  # normal -y
            walls.append(("wall_right", (0, -w, 0), axis_quat((1, 0, 0), -90)))  # normal +y
        for name, pos, quat in walls:
            spec.worldbody.add_geom(
                name=name, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[100, 2, 0.1], pos=pos,
                quat=quat, contype=0, conaffinity=WALL_BIT, rgba=[1, 1, 1, 0],
            )  # fmt: skip

    def add_pool(self, spec: mujoco.MjSpec, prefix: str, count: int, geom_type, size) -> None:
        """Adds `count` parked obstacle geoms to the world body; in order, they make up
        `self.pool_ids` (pool slots) once the model is compiled."""
        names = self._pool_names
        for i in range(count):
            name = f"{prefix}{i}"
            # A capsule's axis is its local z: turned about x, it lies across the corridor.
            capsule = geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE
            spec.worldbody.add_geom(
                name=name, type=geom_type, size=list(size), pos=[0, 0, PARK_Z],
                quat=axis_quat((1, 0, 0), 90) if capsule else [1, 0, 0, 0],
                contype=1, conaffinity=1, condim=3, rgba=list(OBSTACLE_RGBA),
            )  # fmt: skip
            names.append(name)

    def geom_ids(self, names) -> np.ndarray:
        m = self.mj_model
        return np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names])

    @staticmethod
    def place(model: mjx.Model, ids: np.ndarray, pos: jax.Array, size: jax.Array | None = None):
        """`model` with geoms `ids` moved to `pos` (K, 3) and, if given, resized to `size`."""
        updates = {"geom_pos": model.geom_pos.at[ids].set(pos)}
        if size is not None:
            updates["geom_size"] = model.geom_size.at[ids].set(size)
        return model.replace(**updates)

    @staticmethod
    def nearest(positions: jax.Array, n_behind_x: jax.Array, x: jax.Array) -> jax.Array:
        """Index of the obstacle nearest to x among the sorted `positions` (of which `n_behind_x`
        lie behind x): a one-slot pool holds it and switches midway between two obstacles."""
        last = positions.shape[0] - 1
        ahead = jnp.minimum(n_behind_x, last)
        behind = jnp.maximum(n_behind_x - 1, 0)
        closer_behind = x - positions[behind] < positions[ahead] - x
        use_behind = (n_behind_x > 0) & ((n_behind_x > last) | closer_behind)
        return jnp.where(use_behind, behind, ahead)

    @staticmethod
    def window(n_behind_x: jax.Array, count: int, behind: int, total: int):
        """Obstacle index per pool slot: slot j holds the i = j (mod K) of the K obstacles from
        `n_behind_x - behind` on; `valid` is False where that index is outside [0, total)."""
        lo = n_behind_x - behind
        slots = jnp.arange(count)
        idx = lo + jnp.mod(slots - lo, count)
        return idx, (idx >= 0) & (idx < total)

    # -- hooks (defaults) ------------------------------------------------------------------------

    def build(self, spec: mujoco.MjSpec, robot: Robot) -> None:
        raise NotImplementedError

    def sample_course(self, key: jax.Array) -> Any:
        raise NotImplementedError

    def arrange(self, model: mjx.Model, course: Any, x: jax.Array, extent: jax.Array) -> mjx.Model:
        return model

    def passed(self, course: Any, x: jax.Array) -> jax.Array:
        return jnp.zeros((), jnp.int32)

    def extra(self, data: mjx.Data, course: Any, progress: jax.Array) -> jax.Array:
        raise NotImplementedError

    def outcome(self, data, course, events, features):
        no = jnp.zeros((), bool)
        return jnp.zeros((), jnp.float32), no, no

    monitor = None
    combine_events = staticmethod(physics.any_substep)

    def surface_height(self, course: Any, x: jax.Array) -> jax.Array:
        return jnp.zeros((), jnp.float32)

    def task_initial_state(self, key, qpos, qvel) -> tuple[jax.Array, jax.Array]:
        """(qpos, qvel) of the task's own joints (ball, pole); default: the model's qpos0, 0."""
        return qpos, qvel

    # -- robot state in the scene ----------------------------------------------------------------

    def torso_x(self, data: mjx.Data) -> jax.Array:
        return data.xpos[self.robot.body_ids[0], 0]

    def robot_extent(self, data: mjx.Data) -> jax.Array:
        """[rearmost, foremost] world x that a robot geom may touch before the next control
        step, (..., 2): each geom's centre -/+ its bounding radius and `EXTENT_SLACK`. Pools of
        short pieces (Stairs, Gaps) place the pieces under this span, not around the torso: a
        leg can reach further ahead of the torso than a step is long."""
        x = data.geom_xpos[..., self._robot_geoms, 0]
        reach = self._robot_rbound + EXTENT_SLACK
        return jnp.stack([jnp.min(x - reach, axis=-1), jnp.max(x + reach, axis=-1)], axis=-1)

    def goal_features(self, data: mjx.Data, course: Any) -> jax.Array:
        """S^g; on uneven ground (Stairs) the torso height is taken above the surface under it."""
        features = self.robot.goal_features(data)
        if type(self).surface_height is TaskEnv.surface_height:
            return features
        z = self.robot.height_feature
        return features.at[z].add(-self.surface_height(course, self.torso_x(data)))

    def observe(self, data, course, progress, features) -> Observation:
        proprio = self.proprioception(data)
        if type(self).surface_height is not TaskEnv.surface_height:
            # S^p's first entry is the torso height (Walker rootz; Humanoid z after x, y).
            z = self.robot.height_feature
            proprio = proprio.at[0].set(features[z])
        return Observation(proprio, self.extra(data, course, progress), features)

    def initial_data(self, key: jax.Array) -> mjx.Data:
        k_robot, k_task = jax.random.split(key)
        robot_qpos, robot_qvel = self.robot.noisy_initial_state(k_robot)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32).at[: self.robot_nq].set(robot_qpos)
        qvel = jnp.zeros(self.mj_model.nv, jnp.float32).at[: self.robot_nv].set(robot_qvel)
        qpos, qvel = self.task_initial_state(k_task, qpos, qvel)
        data = self._template.replace(qpos=qpos, qvel=qvel)
        data, _ = physics.control_step(self.model, data, self._zero_action, self.substeps)
        return data

    # -- the contract ----------------------------------------------------------------------------

    def reset(self, key: jax.Array) -> State:
        k_data, k_course, key = jax.random.split(key, 3)
        data, init_data = self.initial_pair(jax.random.split(k_data, 2))
        course = self.sample_course(k_course)
        task = TaskState(course, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32))
        features = self.goal_features(data, course)
        obs = self.observe(data, course, task.progress, features)
        zero = jnp.zeros((), jnp.float32)
        return State(
            data=data, obs=obs, next_obs=obs, reward=zero, done=zero, terminal=zero, reset=zero,
            task=task, init_data=init_data, init_used=jnp.zeros((), bool),
            steps=jnp.zeros((), jnp.int32), key=key,
            info=self._info(zero, zero, False, False, False, task.progress),
        )  # fmt: skip

    def step(self, state: State, action: jax.Array) -> State:
        self.check_action(action)
        key, k_course = jax.random.split(state.key)
        action = jnp.clip(action, -1.0, 1.0)
        task: TaskState = state.task
        course = task.course

        model = self.arrange(self.model, course, self.torso_x(state.data),
                             self.robot_extent(state.data))  # fmt: skip
        data, events = physics.control_step(model, state.data, action, self.substeps,
                                            self.monitor, self.combine_events)  # fmt: skip
        features = self.goal_features(data, course)
        physics_ok, fallen = self.is_valid(data, features)
        invalid = fallen | ~physics_ok

        progress = jnp.maximum(task.progress, self.passed(course, self.torso_x(data)))
        task_reward, ended, failed = self.outcome(data, course, events, features)
        score = (progress - task.progress).astype(jnp.float32) + task_reward
        # A fall, a failure or a physics error scores 0 (the README's deviations: published, a
        # fall step still scores what it passed), so `episode_score` is the sum of `score`.
        penalized = invalid | failed
        score = jnp.where(~penalized & jnp.isfinite(score), score, 0.0)
        reward = jnp.where(penalized, -1.0, score)
        terminal = invalid | ended | failed
        reset = terminal | (state.steps + 1 >= self.config.episode_length)
        episode_score = task.score + score
        next_task = TaskState(course, progress, episode_score)
        next_obs = self.observe(data, course, progress, features)

        # On reset: the cached initial state and a fresh course.
        fresh = TaskState(
            self.sample_course(k_course), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
        )
        task_out = tree_where(reset, fresh, next_task)
        data_out = tree_where(reset, state.init_data, data)
        features_out = self.goal_features(data_out, task_out.course)
        obs = self.observe(data_out, task_out.course, task_out.progress, features_out)
        next_obs = tree_where(physics_ok, next_obs, obs)  # no NaN leaves `step`

        as_float = lambda b: b.astype(jnp.float32)  # noqa: E731
        return State(
            data=data_out, obs=obs, next_obs=next_obs, reward=reward.astype(jnp.float32),
            done=as_float(reset), terminal=as_float(terminal), reset=as_float(reset),
            task=task_out, init_data=state.init_data, init_used=state.init_used | reset,
            steps=jnp.where(reset, 0, state.steps + 1), key=key,
            info=self._info(score, episode_score, fallen, ~physics_ok, ended | failed, progress),
        )  # fmt: skip

    @staticmethod
    def _info(score, episode_score, fallen, physics_error, ended, progress) -> dict:
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return {
            "score": f(score),  # this step's task reward without the fall penalty
            "episode_score": f(episode_score),  # its sum over the episode so far (the metric)
            "fallen": f(fallen),
            "physics_error": f(physics_error),
            "task_ended": f(ended),  # Gaps' lava, PoleBalance's falling pole, GoalWall's wall hit
            "progress": jnp.asarray(progress, jnp.int32),
        }


def check_range(name: str, lo_hi: tuple[float, float], minimum: float = 0.0) -> None:
    lo, hi = lo_hi
    if not (minimum <= lo <= hi):
        raise ValueError(
            f"{name}={lo_hi!r} must be an interval (low, high) with {minimum} <= low <= high"
        )


def sample_line(key: jax.Array, count: int, first: float, spacing: tuple[float, float]):
    """Positions x_0 = first + U(spacing), x_(i+1) = x_i + U(spacing)."""
    gaps = jax.random.uniform(key, (count,), minval=spacing[0], maxval=spacing[1])
    return first + jnp.cumsum(gaps)


def count_behind(positions: jax.Array, x: jax.Array) -> jax.Array:
    """How many of the sorted `positions` lie strictly behind x (Python's bisect_left)."""
    return jnp.searchsorted(positions, x, side="left").astype(jnp.int32)


def uniform(key: jax.Array, count: int, interval: tuple[float, float]) -> jax.Array:
    return jax.random.uniform(key, (count,), minval=interval[0], maxval=interval[1])


class ObstacleLine(TaskEnv):
    """A course of obstacles at increasing `course.x` (Hurdles, Limbo, HurdlesLimbo): +1 for each
    one the torso passes; S^+ describes the next one."""

    def passed(self, course, x):
        return count_behind(course.x, x)

    def next_obstacle(self, data, course):
        """(torso x, index of the next obstacle clipped to the last, whether none is left,
        the unclipped index)."""
        x = self.torso_x(data)
        i = self.passed(course, x)
        n = course.x.shape[0]
        return x, jnp.minimum(i, n - 1), i >= n, i
