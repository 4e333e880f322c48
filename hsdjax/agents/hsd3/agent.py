"""HSD-3 high level: the agent (acting, the TD target, one update) and its constructors."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn

from hsdjax.agents import sac
from hsdjax.agents.hsd3.config import (
    DISALLOWED_LOGIT,
    HSD3Config,
    HSD3State,
)
from hsdjax.agents.hsd3.losses import (
    actor_loss,
    alpha_c_loss,
    alpha_d_loss,
    as_batch,
    categorical_entropy,
    critic_target,
    sample_subgoals,
)
from hsdjax.agents.hsd3.networks import (
    SubgoalPolicy,
    SubsetGoalCritic,
    TaskPolicy,
    all_subsets_q,
)
from hsdjax.agents.sac import critic_loss, polyak_update
from hsdjax.goal_spaces import GoalSpace
from hsdjax.nets import (
    deterministic_action,
)

Array = jax.Array
PyTree = Any


@dataclasses.dataclass(frozen=True, eq=False)
class HSD3:
    """HSD-3 high-level networks, optimizers and update functions; state lives in ``HSD3State``."""

    config: HSD3Config
    obs_size: int
    masks: Array  # (N, n) 0/1 feature masks of the goal spaces (goal_space.subsets)
    target_entropy_d: float
    target_entropy_c: float
    task_policy: nn.Module
    subgoal_policy: nn.Module
    critic: nn.Module
    policy_optimizer: optax.GradientTransformation
    critic_optimizer: optax.GradientTransformation
    alpha_optimizer: optax.GradientTransformation
    # Data parallelism: inside shard_map/pmap over this axis, gradients (and metrics) are averaged
    # across devices, so every device applies the same update to its replicated parameters.
    axis_name: str | None = None

    @property
    def num_subsets(self) -> int:
        return int(self.masks.shape[0])

    @property
    def goal_dim(self) -> int:
        return int(self.masks.shape[1])

    def _mean(self, tree: PyTree) -> PyTree:
        return sac.axis_mean(tree, self.axis_name)

    def gradient_step(self, objective, params: PyTree, optimizer, opt_state):
        return sac.gradient_step(objective, params, optimizer, opt_state, self.axis_name)

    def init(
        self, key: Array, allowed: Array | None = None, uniform: bool | Array | None = None
    ) -> HSD3State:
        """Fresh parameters; the target critic starts as a copy of the online critic.

        ``allowed`` (N,): the goal spaces F may take (default all; see ``HSD3State.allowed``);
        ``uniform``: see ``HSD3State.uniform`` (default from ``config.task_choice``).
        """
        k_task, k_goal, k_critic = jax.random.split(key, 3)
        obs = jnp.zeros((1, self.obs_size), jnp.float32)
        policy_params = {
            "task": self.task_policy.init(k_task, obs),
            "subgoal": self.subgoal_policy.init(k_goal, obs),
        }
        critic_params = self.critic.init(
            k_critic,
            obs,
            jnp.zeros((1, self.num_subsets), jnp.float32),
            jnp.zeros((1, self.goal_dim), jnp.float32),
            jnp.zeros((1,), jnp.float32),
        )
        log_alpha_d = jnp.asarray(math.log(self.config.init_alpha_d), jnp.float32)
        log_alpha_c = jnp.full((self.num_subsets,), math.log(self.config.init_alpha_c), jnp.float32)
        return HSD3State(
            policy_params=policy_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.array, critic_params),
            log_alpha_d=log_alpha_d,
            log_alpha_c=log_alpha_c,
            policy_opt_state=self.policy_optimizer.init(policy_params),
            critic_opt_state=self.critic_optimizer.init(critic_params),
            alpha_opt_state=self.alpha_optimizer.init({"d": log_alpha_d, "c": log_alpha_c}),
            step=jnp.zeros((), jnp.int32),
            allowed=self.check_allowed(allowed),
            uniform=jnp.asarray(self._uniform(uniform), jnp.float32),
        )

    def _uniform(self, uniform: bool | Array | None) -> bool | Array:
        return self.config.task_choice == "uniform" if uniform is None else uniform

    def _is_uniform(self, uniform: bool | Array | None) -> Array:
        """Whether F is uniform (HSD-Bandit), as a boolean array for ``jnp.where``."""
        return jnp.asarray(self._uniform(uniform)) > 0

    def check_allowed(self, allowed: Array | None) -> Array:
        """``allowed`` as an (N,) float32 0/1 mask (all ones for None)."""
        if allowed is None:
            return jnp.ones((self.num_subsets,), jnp.float32)
        allowed = jnp.asarray(allowed, jnp.float32)
        if allowed.shape != (self.num_subsets,):
            raise ValueError(
                f"allowed must have shape ({self.num_subsets},), one entry per goal space; "
                f"got {allowed.shape}"
            )
        return allowed

    def task_logits(
        self,
        policy_params: PyTree,
        obs: Array,
        allowed: Array | None,
        uniform: bool | Array | None = None,
    ) -> Array:
        """pi_f's logits (..., N) restricted to the allowed goal spaces; constant (uniform over
        them) where ``uniform`` (default from ``config.task_choice``)."""
        allowed = self.check_allowed(allowed) > 0
        logits = self.task_policy.apply(policy_params["task"], obs).astype(jnp.float32)
        logits = jnp.where(self._is_uniform(uniform), 0.0, logits)
        return jnp.where(allowed, logits, DISALLOWED_LOGIT)

    @staticmethod
    def log_num_choices(allowed: Array) -> Array:
        return jnp.log(jnp.maximum(jnp.sum(allowed), 1.0))

    # -- acting ----------------------------------------------------------------------------------

    def act(
        self,
        policy_params: PyTree,
        obs: Array,
        key: Array,
        deterministic: bool | Array = False,
        allowed: Array | None = None,
        uniform: bool | Array | None = None,
    ) -> tuple[Array, Array]:
        """(subset F int32 (...,), goal (..., n) in [-1, 1], 0 outside F) for obs (..., obs_size).

        Sampled: F ~ pi_f, g ~ head F of pi_g. Deterministic: argmax logits and tanh(mean) of that
        head (the published evaluation policy). F is restricted to ``allowed`` (default all).
        """
        k_subset, k_goal = jax.random.split(key)
        logits = self.task_logits(policy_params, obs, allowed, uniform)
        mean, log_std = self.subgoal_policy.apply(policy_params["subgoal"], obs)
        sampled_goals, _ = sample_subgoals(k_goal, mean, log_std, self.masks)
        mean_goals = jnp.where(self.masks > 0, deterministic_action(mean), 0.0)
        subset = jnp.where(
            deterministic,
            jnp.argmax(logits, axis=-1),
            jax.random.categorical(k_subset, logits, axis=-1),
        ).astype(jnp.int32)
        goals = jnp.where(deterministic, mean_goals, sampled_goals)
        goal = jnp.take_along_axis(goals, subset[..., None, None], axis=-2)[..., 0, :]
        return subset, goal

    def random_action(
        self, key: Array, batch_shape: tuple[int, ...] = (), allowed: Array | None = None
    ) -> tuple[Array, Array]:
        """Warm-up action: F uniform over the allowed goal spaces, g ~ U[-1, 1]^n masked to F."""
        k_subset, k_goal = jax.random.split(key)
        uniform = jnp.where(self.check_allowed(allowed) > 0, 0.0, DISALLOWED_LOGIT)
        subset = jax.random.categorical(k_subset, uniform, shape=batch_shape).astype(jnp.int32)
        goal = jax.random.uniform(k_goal, (*batch_shape, self.goal_dim), minval=-1.0, maxval=1.0)
        return subset, jnp.where(self.masks[subset] > 0, goal, 0.0)

    # -- losses ----------------------------------------------------------------------------------

    def _loss_logits(self, logits: Array, subset: Array, state) -> Array:
        """The discrete distribution the losses take the expectation under: pi_f's, or for
        HSD-Bandit (``state.uniform``) the transition's own goal space F (one-hot): the bandit
        holds one F for a whole evaluation episode, so, as in the published agent (hsdb), each
        transition bootstraps with and trains the head of its own F, not an average over heads."""
        own = jnp.where(jnp.arange(self.num_subsets) == subset[..., None], 0.0, DISALLOWED_LOGIT)
        return jnp.where(self._is_uniform(state.uniform), own, logits)

    def _loss_log_n(self, state) -> Array:
        """log N_allowed of the losses' entropy term; 0 for HSD-Bandit (one F per transition)."""
        log_n = self.log_num_choices(state.allowed)
        return jnp.where(self._is_uniform(state.uniform), 0.0, log_n)

    def _all_subsets(
        self, policy_params: PyTree, critic_params: PyTree, obs: Array, key: Array, state,
        subset: Array,
    ):  # fmt: skip
        """The losses' logits (B, N) (``_loss_logits``), per-head goals/log-probs (B, N, n)/(B, N)
        and Q (K, B, N) at time 0 for every goal space F (the full expectation over F); ``subset``
        (B,) is the transitions' F."""
        logits = self.task_logits(policy_params, obs, state.allowed, state.uniform)
        logits = self._loss_logits(logits, subset, state)
        mean, log_std = self.subgoal_policy.apply(policy_params["subgoal"], obs)
        goals, log_prob_c = sample_subgoals(key, mean, log_std, self.masks)
        q = all_subsets_q(
            self.critic, critic_params, obs, goals, jnp.zeros(goals.shape[:-1], jnp.float32)
        )
        return logits, goals, log_prob_c, q

    def td_target(self, state: HSD3State, batch: Any, key: Array) -> Array:
        """Critic target y (B,) with g^F ~ pi_g(s') drawn with ``key`` and the target critic."""
        batch = as_batch(batch)
        logits, _, log_prob_c, q = self._all_subsets(
            state.policy_params, state.target_critic_params, batch.next_obs, key, state,
            batch.action_subset,
        )  # fmt: skip
        return critic_target(
            batch.reward.astype(jnp.float32),
            batch.discount.astype(jnp.float32),
            batch.terminal,
            logits,
            q,
            log_prob_c,
            jnp.exp(state.log_alpha_c),
            jnp.exp(state.log_alpha_d),
            self._loss_log_n(state),
        )

    def update(
        self, state: HSD3State, batch: Any, key: Array
    ) -> tuple[HSD3State, dict[str, Array]]:
        """One gradient step each: critic, then both policies (against the new critic), then the
        temperatures (on the pre-update policies' probabilities), then Polyak.

        ``key`` is split into (g' sampling for the target, g sampling for the actor loss).
        """
        batch = as_batch(batch)
        k_target, k_actor = jax.random.split(key)
        alpha_c = jnp.exp(state.log_alpha_c)
        alpha_d = jnp.exp(state.log_alpha_d)
        target = self.td_target(state, batch, k_target)
        log_n = self._loss_log_n(state)
        onehot = jax.nn.one_hot(batch.action_subset, self.num_subsets, dtype=jnp.float32)
        goal = jnp.where(self.masks[batch.action_subset] > 0, batch.action_goal, 0.0)

        def critic_objective(params: PyTree) -> tuple[Array, Array]:
            q = self.critic.apply(params, batch.obs, onehot, goal, batch.time)
            return critic_loss(q, target), q

        critic_params, critic_opt_state, c_loss, q = self.gradient_step(
            critic_objective, state.critic_params, self.critic_optimizer, state.critic_opt_state
        )

        def actor_objective(params: PyTree) -> tuple[Array, tuple[Array, Array]]:
            logits, _, log_prob_c, q_pi = self._all_subsets(
                params, critic_params, batch.obs, k_actor, state, batch.action_subset
            )
            loss = actor_loss(logits, q_pi, log_prob_c, alpha_c, alpha_d, log_n)
            return loss, (logits, log_prob_c)

        policy_params, policy_opt_state, a_loss, (logits, log_prob_c) = self.gradient_step(
            actor_objective, state.policy_params, self.policy_optimizer, state.policy_opt_state
        )
        probs = jax.nn.softmax(logits, axis=-1)
        entropy_d = categorical_entropy(logits)

        def temperature_objective(log_alpha: dict[str, Array]) -> tuple[Array, tuple]:
            loss_c = alpha_c_loss(log_alpha["c"], probs, log_prob_c, self.target_entropy_c)
            # target_d = factor * log(number of allowed goal spaces): target_entropy_d for all N.
            target_d = self.config.target_entropy_factor_d * self.log_num_choices(state.allowed)
            loss_d = alpha_d_loss(log_alpha["d"], entropy_d, target_d)
            loss_d = (1.0 - state.uniform) * loss_d  # no discrete policy: alpha_d stays put
            return loss_c + loss_d, (loss_c, loss_d)

        log_alpha, alpha_opt_state, _, (loss_c, loss_d) = self.gradient_step(
            temperature_objective,
            {"d": state.log_alpha_d, "c": state.log_alpha_c},
            self.alpha_optimizer,
            state.alpha_opt_state,
        )

        new_state = HSD3State(
            policy_params=policy_params,
            critic_params=critic_params,
            target_critic_params=polyak_update(
                state.target_critic_params, critic_params, self.config.tau
            ),
            log_alpha_d=log_alpha["d"],
            log_alpha_c=log_alpha["c"],
            policy_opt_state=policy_opt_state,
            critic_opt_state=critic_opt_state,
            alpha_opt_state=alpha_opt_state,
            step=state.step + 1,
            allowed=state.allowed,
            uniform=state.uniform,
        )
        metrics = self._mean(
            {
                "critic_loss": c_loss,
                "actor_loss": a_loss,
                "alpha_c_loss": loss_c,
                "alpha_d_loss": loss_d,
                "alpha_d": alpha_d,
                "alpha_c_mean": jnp.mean(alpha_c),
                "entropy_d": jnp.mean(entropy_d),
                # Per-dimension continuous entropy estimate, weighted by pi_f and over all heads.
                "entropy_c": -jnp.mean(jnp.sum(probs * log_prob_c, axis=-1)),
                "entropy_c_all_heads": -jnp.mean(log_prob_c),
                "q_mean": jnp.mean(q),
                "target_mean": jnp.mean(target),
            }
        )
        return new_state, metrics

    def scan_update(
        self, state: HSD3State, batches: Any, key: Array
    ) -> tuple[HSD3State, dict[str, Array]]:
        """``update`` over a stacked batch (leading axis k = number of steps) in one ``lax.scan``;
        returns the metrics averaged over the k steps."""
        batches = jax.tree.map(jnp.asarray, batches)
        num = jax.tree.leaves(batches)[0].shape[0]

        def step(carry: HSD3State, xs: tuple[Any, Array]) -> tuple[HSD3State, dict[str, Array]]:
            batch, k = xs
            return self.update(carry, batch, k)

        state, metrics = jax.lax.scan(step, state, (batches, jax.random.split(key, num)))
        return state, jax.tree.map(jnp.mean, metrics)


def _policy_labels(params: PyTree) -> PyTree:
    return {name: jax.tree.map(lambda _, n=name: n, sub) for name, sub in params.items()}


def make_hsd3(
    obs_size: int,
    goal_space: GoalSpace,
    config: HSD3Config | None = None,
    axis_name: str | None = None,
) -> HSD3:
    """Build the HSD-3 high level for ``obs_size`` observations over ``goal_space.subsets``."""
    config = HSD3Config() if config is None else config
    if isinstance(obs_size, bool) or not isinstance(obs_size, int) or obs_size < 1:
        raise ValueError(f"obs_size must be a positive int, got {obs_size!r}")
    masks = jnp.asarray(goal_space.subsets, jnp.float32)
    if masks.ndim != 2 or masks.shape[0] < 1 or masks.shape[1] != goal_space.dim:
        raise ValueError(
            f"goal_space.subsets must have shape (N, {goal_space.dim}), got {masks.shape}"
        )
    if not bool(jnp.all(jnp.sum(masks, axis=-1) >= 1)):
        raise ValueError("every goal space needs at least one active feature")
    n_subsets, goal_dim = masks.shape
    policy_optimizer = optax.multi_transform(
        {"task": optax.adam(config.task_lr), "subgoal": optax.adam(config.subgoal_lr)},
        _policy_labels,
    )
    return HSD3(
        config=config,
        obs_size=obs_size,
        masks=masks,
        target_entropy_d=float(config.target_entropy_factor_d * math.log(n_subsets)),
        target_entropy_c=-float(config.target_entropy_factor_c),
        task_policy=TaskPolicy(n_subsets, config.hidden, config.depth, config.matmul_dtype),
        subgoal_policy=SubgoalPolicy(
            n_subsets, goal_dim, config.hidden, config.depth, matmul_dtype=config.matmul_dtype
        ),
        critic=SubsetGoalCritic(
            config.hidden,
            config.depth,
            config.matmul_dtype,
            channels=config.critic_input == "channels",
        ),
        policy_optimizer=policy_optimizer,
        critic_optimizer=optax.adam(config.critic_lr),
        alpha_optimizer=optax.adam(config.alpha_lr),
        axis_name=axis_name,
    )


def init(
    config: HSD3Config | None,
    obs_size: int,
    goal_space: GoalSpace,
    key: Array,
    axis_name: str | None = None,
) -> tuple[HSD3, HSD3State]:
    """``make_hsd3`` and a fresh state in one call: returns (agent, state)."""
    agent = make_hsd3(obs_size, goal_space, config, axis_name)
    return agent, agent.init(key)
