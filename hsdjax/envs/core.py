"""The environment contract shared by the pre-training environment and the benchmark tasks.

Every environment is a pair of pure functions over a `State` pytree:

    state = env.reset(key)           # works under jax.jit and jax.vmap
    state = env.step(state, action)  # resets itself when the episode (or goal) ends

`state.obs` is what the agent acts on next. `state.next_obs` is the observation of the state the
last action reached, before any reset: the s' of the transition. The flags tell a learner how to
use it: `done` (a goal or episode ended, `obs` starts a new one), `terminal` (s' is absorbing, an
invalid state: do not bootstrap) and `reset` (the simulation was reset). A goal that ended by
being reached or by its horizon is done but not terminal: bootstrap from `next_obs`.

Resets are cheap: each environment carries a ready initial state (`init_data`, drawn with fresh
noise and already advanced by the reset's zero-control step), and `step` swaps it in with a
select instead of simulating a reset for every environment at every step. A batch of environments
then replaces the initial states it consumed with `maybe_refresh_initial_states`, which
simulates resets only for (up to) `count` environments that did reset; see its docstring.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from hsdjax._mjx import mjx
from hsdjax.envs import physics
from hsdjax.goal_spaces import GoalSpace
from hsdjax.robots import Robot

# A velocity this large (rad/s or m/s) only arises from a diverging simulation.
MAX_ABS_QVEL = 1e3


@struct.dataclass
class Observation:
    proprio: jax.Array  # S^p: joint positions (no global x/y), velocities, clipped contact forces
    extra: jax.Array  # S^+: task-specific (pre-training: relative goal and goal-space mask)
    goal_features: jax.Array  # S^g: the robot's goal-space features in raw units


@struct.dataclass
class State:
    data: mjx.Data
    obs: Observation
    next_obs: Observation
    reward: jax.Array
    done: jax.Array
    terminal: jax.Array
    reset: jax.Array
    task: Any
    init_data: mjx.Data
    init_used: jax.Array  # bool: a reset consumed init_data since it was last refreshed
    steps: jax.Array  # control steps since the simulation was last reset
    key: jax.Array
    info: dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Sizes and bounds of an environment; `extra_layout` names the parts of S^+ in order."""

    robot: str
    task: str
    proprio_size: int
    extra_size: int
    goal_feature_size: int
    action_size: int
    action_low: float
    action_high: float
    goal_space: GoalSpace
    episode_length: int  # control steps until a simulation reset at the latest
    control_dt: float
    extra_layout: tuple[tuple[str, int], ...]

    @property
    def observation_size(self) -> int:
        """Size of concat([proprio, extra]), the policies' input."""
        return self.proprio_size + self.extra_size


def tree_where(cond: jax.Array, on_true: Any, on_false: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(cond, a, b), on_true, on_false)


class RobotEnv:
    """Physics, reset noise and observations of one robot in a scene; tasks subclass it."""

    def __init__(self, robot: Robot, mj_model=None):
        self.robot = robot
        self.mj_model = robot.mj_model if mj_model is None else mj_model
        self.model = mjx.put_model(self.mj_model, impl="jax")
        self.substeps = robot.substeps
        self._template = mjx.make_data(self.model, impl="jax")
        self._zero_action = jnp.zeros(robot.action_size, jnp.float32)

    # -- physics -------------------------------------------------------------------------------

    def physics_step(self, data: mjx.Data, action: jax.Array, monitor=None):
        return physics.control_step(self.model, data, action, self.substeps, monitor)

    def initial_data(self, key: jax.Array) -> mjx.Data:
        """A fresh initial state: appendix A's noise, then one control step with zero action.

        Zero action is zero torque for the Walker and the centre of every joint range as PD
        target for the Humanoid, as in the published reset.
        """
        qpos, qvel = self.robot.noisy_initial_state(key)
        data = self._template.replace(qpos=qpos, qvel=qvel)
        data, _ = self.physics_step(data, self._zero_action)
        return data

    def initial_pair(self, keys: jax.Array) -> tuple[mjx.Data, mjx.Data]:
        """`initial_data` of the two `keys`: an episode's start and its cached next initial state
        (`State.init_data`), in one vectorized call, so that a compiled reset holds one copy of
        the physics instead of two (which traces and compiles faster)."""
        both = jax.vmap(self.initial_data)(keys)
        first, second = (jax.tree.map(lambda a, i=i: a[i], both) for i in (0, 1))
        return first, second

    def check_action(self, action: jax.Array) -> None:
        expected = (self.robot.action_size,)
        if action.shape != expected:
            raise ValueError(
                f"action has shape {action.shape}, expected {expected} for the "
                f"{self.robot.name} (vmap over a leading batch axis for several environments)"
            )

    def is_valid(self, data: mjx.Data, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(physics ok, fallen): physics is ok when the state and its features are finite."""
        ok = physics.is_finite_state(data, MAX_ABS_QVEL) & jnp.all(jnp.isfinite(features))
        return ok, self.robot.has_fallen(data, features)

    def proprioception(self, data: mjx.Data) -> jax.Array:
        return self.robot.proprioception(data, physics.contact_forces(data))


def refresh_initial_states(env: RobotEnv, states: State, key: jax.Array, count: int) -> State:
    """Gives up to `count` environments of a batch a new cached initial state.

    `states` is batched (leading axis N). An environment whose reset consumed its cached
    `init_data` (`init_used`) would otherwise start its next episode from the same state again.
    This simulates `count` fresh resets (appendix A's noise plus the zero-control step) and writes
    them into `count` such environments picked at random, at the cost of one vectorized physics
    step of `count` environments. The random pick spreads a backlog over the batch: a fixed order
    (the lowest indices first) left the last environments of a batch that fell often starting
    every episode from the same state. `count = N` after every step makes every reset fresh;
    `maybe_refresh_initial_states` is the schedule the trainers use.
    """
    n = states.reset.shape[0]
    count = min(count, n)
    k_order, k_fresh = jax.random.split(key)
    order = jax.random.permutation(k_order, n)
    (picked,) = jnp.nonzero(states.init_used[order], size=count, fill_value=n)
    idx = jnp.where(picked < n, order[jnp.minimum(picked, n - 1)], n)  # n: out of range, dropped
    fresh = jax.vmap(env.initial_data)(jax.random.split(k_fresh, count))
    init = jax.tree.map(lambda a, f: a.at[idx].set(f, mode="drop"), states.init_data, fresh)
    return states.replace(
        init_data=init, init_used=states.init_used.at[idx].set(False, mode="drop")
    )


def refresh_count(num_envs: int) -> int:
    """Fresh initial states drawn per refresh: half the batch (at least one).

    Half, not less: random actions reset about 6% of the environments a step, so half a batch
    covers the 8 steps of the default period, and the refresh's second trigger (`count` caches
    used) then seldom comes before the period ends. On a GPU, where a refresh of a few hundred
    environments costs most of a whole batch's step (latency), few large refreshes are cheaper
    than many small ones; on a CPU the cost follows the number of fresh states drawn."""
    return max(1, num_envs // 2)


def maybe_refresh_initial_states(
    env: RobotEnv,
    states: State,
    key: jax.Array,
    t: jax.Array,
    period: int,
    count: int,
    axis_name: str | None = None,
) -> State:
    """Refreshes `count` consumed caches at every `period`-th step `t`, and as soon as `count`
    caches are consumed (whatever the step), so that the supply of fresh states follows the rate
    of resets: a fixed schedule of `count` per `period` steps fell behind whenever episodes were
    shorter than `period * N / count` steps (random actions early on), and resets then reused
    states. An environment still starts from a used state if it resets twice before the next
    refresh, i.e. within `period` steps and before `count` others reset. One refresh costs a
    physics step of `count` environments (on a GPU about one step's latency), taken only when
    due. `axis_name`: the vmap axis of independent runs, if `states` is one run of several.
    Without it, a per-run predicate would turn `lax.cond` into a select that computes the
    refresh at every step; with it, the refresh is computed when any run is due and kept only by
    the runs that are, so each run's result is the one it would get alone.
    """
    due = refresh_due(states, t, period, count)

    def refresh(s: State) -> State:
        fresh = refresh_initial_states(env, s, key, count)
        if axis_name is None:
            return fresh
        return jax.tree.map(lambda new, old: jnp.where(due, new, old), fresh, s)

    run = due if axis_name is None else jax.lax.psum(due.astype(jnp.int32), axis_name) > 0
    return jax.lax.cond(run, refresh, lambda s: s, states)


def refresh_due(states: State, t: jax.Array, period: int, count: int) -> jax.Array:
    """Whether `maybe_refresh_initial_states` refreshes at step `t`: the period's last step, or
    `count` caches consumed."""
    return (t % period == period - 1) | (jnp.sum(states.init_used) >= count)
