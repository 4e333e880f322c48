"""The high-to-low interface of HSD-3 (Algorithm 2; the published translation to the low level).

A high-level action is a goal-space index F (into ``goal_space.subsets``, the 31 unions of
primitives) and a goal g in [-1, 1]^n, 0 outside F's mask. The skill policy pre-trained by
Algorithm 1 takes concat[S^p, (omega^F)^-1(g) - s^g masked to F, mask of F]; this module builds
exactly that input, with the SAME functions the pre-training environment uses for its goals
(``goal_spaces.project_goal``, the map behind ``PretrainEnv.sample_goal`` / ``gs.sample_goal``,
and ``goal_spaces.relative_goal``, used by ``PretrainEnv.observe``), so the skill sees the kind of
input it was trained on.

Back-projection (Algorithm 2, line 9): the absolute raw target is (omega^F)^-1(g) = Psi^-1 (g - b)
on F; delta features (the torso x of both robots, ``goal_space.delta``) are displacements from the
current value: target = s^g + g (h - l) / 2. Features outside F keep their current value (they are
masked out of the skill's input anyway).

Per-step update within an option. The appendix writes the low-level goal as a relative quantity
that is moved along with the robot:

    desired_goal_(t+1) = desired_goal_t + s^g_t - s^g_(t+1)                          (A)

Here the option keeps its ABSOLUTE raw target fixed and recomputes the relative goal each step:

    relative_t = target - s^g_t   (masked to F, twist features wrapped to [-pi, pi))  (B)

The two agree: with relative_t = target - s^g_t, (A) gives
relative_t + s^g_t - s^g_(t+1) = target - s^g_(t+1) = relative_(t+1), and both start from
relative_0 = (omega^F)^-1(g) - s^g_0 = target - s^g_0. For twist features (Humanoid yaw) the
wrap is applied to the result of either form, and wrap(x + 2 pi k) = wrap(x), so (A) followed by
a wrap equals (B) as well. ``update_relative_goal`` implements (A) for tests and comparisons;
training and evaluation use (B) (``Option`` + ``skill_input``), which does not accumulate
rounding errors over the option.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from hsdjax import goal_spaces as gs
from hsdjax.envs.core import Observation
from hsdjax.goal_spaces import GoalSpace
from hsdjax.rotations import wrap_angle

Array = jax.Array


def subset_mask(goal_space: GoalSpace, subset: Array) -> Array:
    """The (..., n) 0/1 feature mask of goal-space index ``subset`` (int, any batch shape)."""
    return goal_space.subsets[jnp.asarray(subset, jnp.int32)]


def backproject(goal_space: GoalSpace, features: Array, subset: Array, g: Array) -> Array:
    """Absolute raw target (omega^F)^-1(g) for goal-space index ``subset`` and g in [-1, 1]^n.

    features: the robot's current s^g (raw units, ``state.obs.goal_features``), (..., n).
    Delta features get the current value added; features outside F keep their current value.
    This is ``goal_spaces.project_goal``, the same map the pre-training environment applies to
    its uniformly drawn goals (``goal_spaces.sample_goal``).
    """
    return gs.project_goal(goal_space, g, features, subset_mask(goal_space, subset))


def relative_goal(goal_space: GoalSpace, features: Array, target: Array, mask: Array) -> Array:
    """The skill's goal input target - s^g on F (twist wrapped), 0 elsewhere: formulation (B)."""
    return gs.relative_goal(goal_space, features, target, mask)


def update_relative_goal(
    goal_space: GoalSpace, relative: Array, features_prev: Array, features_now: Array, mask: Array
) -> Array:
    """The appendix's per-step update (A): relative + s^g_prev - s^g_now, masked, twist wrapped.

    Equal to ``relative_goal(goal_space, features_now, target, mask)`` when ``relative`` is
    ``relative_goal(goal_space, features_prev, target, mask)`` (see the module docstring).
    """
    moved = relative + features_prev - features_now
    moved = jnp.where(goal_space.twist, wrap_angle(moved), moved)
    return jnp.where(mask != 0, moved, 0.0)


def skill_observation(proprio: Array, relative: Array, mask: Array) -> Array:
    """The low-level policy input concat[S^p, relative goal, mask of F].

    The layout of the pre-training environment's observation: ``PretrainEnv.observe`` builds
    Observation(proprio, extra = concat[relative_goal, mask]) and the policy reads
    concat[proprio, extra] (``hsdjax.train.pretrain.policy_input``).
    """
    return jnp.concatenate([proprio, relative, mask], axis=-1)


def high_level_observation(obs: Observation) -> Array:
    """The high-level policy input concat[task S^+, S^p] (the published code's absolute x is not
    fed)."""
    return jnp.concatenate([obs.extra, obs.proprio], axis=-1)


@struct.dataclass
class Option:
    """The high-level action being executed: (F, g), its fixed absolute target and the in-option
    step index of the next low-level step (0: a new action is chosen before that step)."""

    subset: Array  # int32 (...,)
    goal: Array  # (..., n) normalized g in [-1, 1], 0 outside F
    mask: Array  # (..., n) 0/1 mask of F
    target: Array  # (..., n) absolute raw target, fixed for the option
    step: Array  # int32 (...,)


def start_option(goal_space: GoalSpace, features: Array, subset: Array, goal: Array) -> Option:
    """A new option (F, g) taken at goal features s^g = ``features``, with step 0."""
    subset = jnp.asarray(subset, jnp.int32)
    mask = subset_mask(goal_space, subset)
    goal = jnp.where(mask > 0, goal, 0.0)
    target = backproject(goal_space, features, subset, goal)
    return Option(subset, goal, mask, target, jnp.zeros(subset.shape, jnp.int32))


def skill_input(goal_space: GoalSpace, option: Option, obs: Observation) -> Array:
    """The skill's observation for the current step of ``option`` in state ``obs``."""
    rel = relative_goal(goal_space, obs.goal_features, option.target, option.mask)
    return skill_observation(obs.proprio, rel, option.mask)


def skill_action(skill, obs: Array, params=None) -> Array:
    """Deterministic low-level action tanh(mean) of a loaded skill (``agents.skill.Skill``).

    ``params`` (default ``skill.params``) lets a jitted caller pass the skill's parameters as an
    argument instead of baking them into the program as constants; the result equals
    ``skill.act(obs)``.
    """
    if params is None:
        return skill.act(obs)
    mean, _ = skill.policy.apply(params, jnp.asarray(obs, jnp.float32))
    return jnp.tanh(mean)


__all__ = [
    "Option",
    "backproject",
    "high_level_observation",
    "relative_goal",
    "skill_action",
    "skill_input",
    "skill_observation",
    "start_option",
    "subset_mask",
    "update_relative_goal",
]
