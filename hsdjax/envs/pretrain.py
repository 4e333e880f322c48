"""The skill pre-training environment: Algorithm 1's STEP_ENV (appendix C, reference section 1).

The robot stands on a floor. Each goal draws a goal space F uniformly from the 31 unions of the
robot's primitive feature groups and a goal g ~ U[-1, 1]^F in normalized space (delta features,
torso x, as displacements from the current position). The policy sees its proprioception S^p and,
as S^+, the relative goal (omega^F)^-1(g) - s^g masked to F (raw units) followed by the mask of F.

Reward is the decrease of the normalized distance to the goal minus a control cost,
d(s_t, g) - d(s_t+1, g) - zeta ||a||^2, or -1 on an invalid state (a fall or a physics error).
A goal ends when reached (d < epsilon_g), after `horizon` steps, or with probability
`resample_prob` per step; the next goal is drawn at once and the simulation goes on (done, not
terminal: bootstrap). The simulation resets on an invalid state (terminal) or after
`reset_interval` goals.

Deviation from the published code, on purpose: there, the transition that ends the 100th goal is
marked terminal because its successor observation already belongs to the reset simulation. Here
`next_obs` is the true successor under the goal being pursued, so only invalid states are
terminal and every other transition bootstraps.
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hsdjax import goal_spaces as gs
from hsdjax.envs.core import EnvSpec, Observation, RobotEnv, State, tree_where
from hsdjax.robots import Robot


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Table 3's environment hyper-parameters; `for_robot` gives each robot's defaults.

    ctrl_cost: zeta. The Walker's is the published code's 0.001 (Table 3 says 0.01, at which
        walking toward an x goal costs about what it earns); the Humanoid's 0 in both.
    horizon: h, steps per goal at most.
    goal_threshold: epsilon_g, normalized distance under which a goal counts as reached.
    resample_prob: epsilon_r, per-step probability of ending the goal early.
    reset_interval: n_r, goals between simulation resets.
    subsets: indices (into `goal_space.subsets`) of the goal spaces to sample from; None is all.
    """

    ctrl_cost: float = 0.0
    horizon: int = 72
    goal_threshold: float = 0.1
    resample_prob: float = 0.0
    reset_interval: int = 100
    subsets: tuple[int, ...] | None = None

    @staticmethod
    def for_robot(name: str) -> PretrainConfig:
        if name == "walker":
            return PretrainConfig(ctrl_cost=0.001, resample_prob=0.0)
        return PretrainConfig(ctrl_cost=0.0, resample_prob=0.01)

    def validate(self, subset_labels: tuple[str, ...]) -> None:
        """Raises ValueError naming the bad field; `subset_labels` are the robot's goal spaces."""
        checks = [
            ("ctrl_cost", self.ctrl_cost >= 0, "must be >= 0"),
            ("horizon", _is_int(self.horizon) and self.horizon >= 1, "must be an int >= 1"),
            ("goal_threshold", 0 < self.goal_threshold < np.inf, "must be finite and > 0"),
            ("resample_prob", 0 <= self.resample_prob < 1, "must be in [0, 1)"),
            (
                "reset_interval",
                _is_int(self.reset_interval) and self.reset_interval >= 1,
                "must be an int >= 1",
            ),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"{name}={getattr(self, name)!r} {why}")
        if self.subsets is not None:
            n = len(subset_labels)
            listed = isinstance(self.subsets, tuple | list) and len(self.subsets) > 0
            if not listed or not all(_is_int(i) and 0 <= i < n for i in self.subsets):
                valid = ", ".join(f"{i}={label}" for i, label in enumerate(subset_labels))
                raise ValueError(
                    f"subsets={self.subsets!r}: expected a non-empty tuple of goal-space indices "
                    f"in [0, {n}): {valid}"
                )


def _is_int(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


@struct.dataclass
class Goal:
    subset: jax.Array  # int32 index into goal_space.subsets
    mask: jax.Array  # (n,) 0/1 mask of F
    target: jax.Array  # (n,) absolute goal in raw feature units
    steps: jax.Array  # int32 control steps since this goal was drawn
    count: jax.Array  # int32 goals drawn since the last simulation reset, this one included


class PretrainEnv(RobotEnv):
    def __init__(self, robot: Robot, config: PretrainConfig):
        super().__init__(robot)
        self.goal_space = robot.goal_space
        masks = self.goal_space.subsets
        config.validate(gs.subset_names(self.goal_space))
        # numpy integers pass validation; plain ints keep the config JSON-serializable.
        subsets = None if config.subsets is None else tuple(int(i) for i in config.subsets)
        self.config = dataclasses.replace(
            config,
            horizon=int(config.horizon),
            reset_interval=int(config.reset_interval),
            subsets=subsets,
        )
        config = self.config
        allowed = range(masks.shape[0]) if config.subsets is None else config.subsets
        self._allowed = jnp.asarray(tuple(allowed), jnp.int32)
        self._masks = masks
        n = self.goal_space.dim
        self.spec = EnvSpec(
            robot=robot.name,
            task="pretrain",
            proprio_size=robot.proprio_size,
            extra_size=2 * n,
            goal_feature_size=n,
            action_size=robot.action_size,
            action_low=-1.0,
            action_high=1.0,
            goal_space=self.goal_space,
            episode_length=config.reset_interval * config.horizon,
            control_dt=robot.control_dt,
            extra_layout=(("relative_goal", n), ("goal_space_mask", n)),
        )

    # -- goals ---------------------------------------------------------------------------------

    def sample_goal(self, key: jax.Array, features: jax.Array, count: jax.Array) -> Goal:
        k_space, k_goal = jax.random.split(key)
        subset = jax.random.choice(k_space, self._allowed)
        mask = self._masks[subset]
        target = gs.sample_goal(self.goal_space, k_goal, features, mask)
        return Goal(subset, mask, target, jnp.zeros((), jnp.int32), count)

    def observe(self, data, features: jax.Array, goal: Goal) -> Observation:
        relative = gs.relative_goal(self.goal_space, features, goal.target, goal.mask)
        extra = jnp.concatenate([relative, goal.mask])
        return Observation(self.proprioception(data), extra, features)

    # -- the contract --------------------------------------------------------------------------

    def reset(self, key: jax.Array) -> State:
        k_data, k_init, k_goal, key = jax.random.split(key, 4)
        data, init_data = self.initial_pair(jnp.stack([k_data, k_init]))
        features = self.robot.goal_features(data)
        goal = self.sample_goal(k_goal, features, jnp.ones((), jnp.int32))
        obs = self.observe(data, features, goal)
        zero = jnp.zeros((), jnp.float32)
        return State(
            data=data,
            obs=obs,
            next_obs=obs,
            reward=zero,
            done=zero,
            terminal=zero,
            reset=zero,
            task=goal,
            init_data=init_data,
            init_used=jnp.zeros((), bool),
            steps=jnp.zeros((), jnp.int32),
            key=key,
            info=self._info(goal, zero, False, False, False),
        )

    def step(self, state: State, action: jax.Array) -> State:
        """Algorithm 1's STEP_ENV, followed by the goal resampling and resets it asks for."""
        self.check_action(action)
        cfg = self.config
        key, k_goal, k_resample = jax.random.split(state.key, 3)
        action = jnp.clip(action, -1.0, 1.0)
        goal: Goal = state.task

        data, _ = self.physics_step(state.data, action)
        features = self.robot.goal_features(data)
        physics_ok, fallen = self.is_valid(data, features)
        invalid = fallen | ~physics_ok

        before = gs.distance(self.goal_space, state.obs.goal_features, goal.target, goal.mask)
        after = gs.distance(self.goal_space, features, goal.target, goal.mask)
        reward = before - after - cfg.ctrl_cost * jnp.sum(action * action)
        reward = jnp.where(invalid, -1.0, reward)

        reached = (after < cfg.goal_threshold) & ~invalid
        timeout = goal.steps + 1 >= cfg.horizon
        resampled = jax.random.uniform(k_resample) < cfg.resample_prob
        goal_done = reached | timeout | resampled | invalid
        cut_short = resampled & ~(reached | timeout | invalid)  # ended by chance alone
        reset = invalid | (goal_done & (goal.count >= cfg.reset_interval))
        next_obs = self.observe(data, features, goal)

        # Swap in the cached initial state on reset, then draw the next goal where one ended.
        data_out = tree_where(reset, state.init_data, data)
        features_out = jnp.where(reset, self.robot.goal_features(state.init_data), features)
        count = jnp.where(reset, 1, goal.count + 1)
        new_goal = self.sample_goal(k_goal, features_out, count)
        goal_out = tree_where(goal_done, new_goal, goal.replace(steps=goal.steps + 1))
        obs = self.observe(data_out, features_out, goal_out)
        # A diverged simulation's successor is not finite; it is terminal, so any finite
        # observation does in its place and none of its NaNs leave this function.
        next_obs = tree_where(physics_ok, next_obs, obs)

        as_float = lambda b: b.astype(jnp.float32)  # noqa: E731
        return State(
            data=data_out,
            obs=obs,
            next_obs=next_obs,
            reward=jnp.where(jnp.isfinite(reward), reward, -1.0).astype(jnp.float32),
            done=as_float(goal_done),
            terminal=as_float(invalid),
            reset=as_float(reset),
            task=goal_out,
            init_data=state.init_data,
            init_used=state.init_used | reset,
            steps=jnp.where(reset, 0, state.steps + 1),
            key=key,
            info=self._info(goal, after, reached, fallen, ~physics_ok, cut_short),
        )

    def _info(
        self, goal: Goal, distance, reached, fallen, physics_error, cut_short=False
    ) -> dict[str, jax.Array]:
        """Per-step diagnostics about the goal that the last action pursued. `cut_short`: the
        goal ended only by the random resample (`resample_prob`), not reached, timed out or
        failed: the controllability estimate bootstraps through it, as published."""
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return {
            "goal_space": goal.subset,
            "distance": jnp.where(jnp.isfinite(distance), distance, 0.0).astype(jnp.float32),
            "reached": f(reached),
            "fallen": f(fallen),
            "physics_error": f(physics_error),
            "cut_short": f(cut_short),
        }
