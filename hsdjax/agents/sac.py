"""Soft Actor-Critic as pure functions over explicit state (Haarnoja et al. 2018, auto temperature).

Used by the low-level skill pre-training (Algorithm 1: "standard SAC update" with goal inputs as
part of the observation), the flat SAC baseline, and, through the pure pieces (``critic_target``,
``polyak_update``, the loss helpers, ``sample_tanh_gaussian``), the HSD-3 high level, whose
factorized action space needs its own losses.

Conventions:
- ``terminal = 1`` means the episode really ended (an invalid state): do NOT bootstrap. Goals that
  end by horizon or by being reached are not terminal; in pre-training the critic bootstraps at
  the successor under the goal being pursued (the environment's ``next_obs``, not the post-reset
  observation with the new goal; a deliberate deviation listed in the README).
- Polyak averaging is ``target <- (1 - tau) target + tau online`` (tau 0.005 = the published
  code's polyak 0.995).
- Defaults follow the appendix's Table 3 (all learning rates 1e-3, initial alpha 0.1, hidden 1024,
  4 layers). The published configs use 1e-4; pass it explicitly to match them.
  The discount default 0.99 suits the high level and baselines; pre-training uses 1 - 1/72.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

from hsdjax.nets import (
    TanhGaussianPolicy,
    TwinQ,
    check_matmul_dtype,
    deterministic_action,
    sample_tanh_gaussian,
)

Array = jax.Array
PyTree = Any

BATCH_KEYS = ("obs", "action", "reward", "next_obs", "terminal")


def _static(default: Any) -> Any:
    return struct.field(pytree_node=False, default=default)


def check_real_numbers(config: Any, names: tuple[str, ...]) -> None:
    """Each field in `names` is a real number: a bool (`True` passes `0 < tau <= 1`) or a string
    is named here rather than tripping a comparison or slipping through one."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"{name} must be a number, got {value!r}")


@struct.dataclass
class SACConfig:
    """SAC hyper-parameters (static: they shape the networks and are closed over by jit)."""

    discount: float = _static(0.99)
    tau: float = _static(0.005)
    actor_lr: float = _static(1e-3)
    critic_lr: float = _static(1e-3)
    alpha_lr: float = _static(1e-3)
    init_alpha: float = _static(0.1)
    target_entropy: float | None = _static(None)  # None -> -action_dim
    hidden: int = _static(1024)
    depth: int = _static(4)
    matmul_dtype: Any = _static(None)  # None/float32, or jnp.bfloat16 for bf16 matmuls

    def __post_init__(self) -> None:
        check_real_numbers(
            self, ("discount", "tau", "actor_lr", "critic_lr", "alpha_lr", "init_alpha")
        )
        if self.target_entropy is not None:
            check_real_numbers(self, ("target_entropy",))
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount must be in [0, 1], got {self.discount}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite positive number, got {value}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            raise ValueError(f"target_entropy must be finite or None, got {self.target_entropy}")
        for name in ("hidden", "depth"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        check_matmul_dtype(self.matmul_dtype)


@struct.dataclass
class SACState:
    """Everything that changes during training (a pytree: scan/jit/checkpoint friendly)."""

    actor_params: PyTree
    critic_params: PyTree
    target_critic_params: PyTree
    log_alpha: Array
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    step: Array


# ------------------------------------------------------------------------------------------------
# Pure pieces (shared with the HSD-3 high level and the baselines)


def critic_target(
    reward: Array,
    terminal: Array,
    next_q: Array,
    next_log_prob: Array,
    alpha: Array | float,
    discount: float,
) -> Array:
    """Soft TD target r + discount (1 - terminal) (min_j Q_targ_j(s', a') - alpha log pi(a'|s')).

    ``next_q`` has shape (num_critics, B); the result is gradient-stopped, shape (B,).
    """
    not_done = 1.0 - terminal.astype(jnp.float32)
    soft_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
    return jax.lax.stop_gradient(reward + discount * not_done * soft_value)


def critic_loss(q: Array, target: Array) -> Array:
    """Sum over critics of the mean squared TD error; q (num_critics, B), target (B,)."""
    return jnp.sum(jnp.mean(jnp.square(q - target), axis=-1))


def actor_loss(alpha: Array | float, log_prob: Array, q: Array) -> Array:
    """mean(alpha log pi(a|s) - min_j Q_j(s, a)) with a reparameterized; alpha is a constant."""
    return jnp.mean(jax.lax.stop_gradient(alpha) * log_prob - jnp.min(q, axis=0))


def alpha_loss(log_alpha: Array, log_prob: Array, target_entropy: float) -> Array:
    """-log_alpha * mean(log pi + target_entropy): raises alpha when entropy is below target."""
    return -log_alpha * jnp.mean(jax.lax.stop_gradient(log_prob) + target_entropy)


def polyak_update(target: PyTree, online: PyTree, tau: float) -> PyTree:
    """target <- (1 - tau) target + tau online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def _batch_fields(batch: Any) -> tuple[Array, ...]:
    """(obs, action, reward, next_obs, terminal) from a dict or an attribute-style dataclass."""
    get = batch.__getitem__ if isinstance(batch, Mapping) else lambda k: getattr(batch, k)
    try:
        obs, action, reward, next_obs, terminal = (get(k) for k in BATCH_KEYS)
    except (KeyError, AttributeError) as e:
        raise ValueError(f"batch needs fields {BATCH_KEYS}; missing {e}") from None
    b = obs.shape[0]
    for name, x in (("reward", reward), ("terminal", terminal)):
        if x.shape != (b,):
            raise ValueError(f"batch {name} must have shape ({b},), got {x.shape}")
    return obs, action, reward.astype(jnp.float32), next_obs, terminal


# ------------------------------------------------------------------------------------------------
# The agent


def axis_mean(tree: PyTree, axis_name: str | None) -> PyTree:
    """`tree` averaged over the data-parallel axis (as is without one)."""
    return tree if axis_name is None else jax.lax.pmean(tree, axis_name)


def gradient_step(objective, params: PyTree, optimizer, opt_state, axis_name: str | None = None):
    """One optimizer step on ``objective(params) -> (loss, aux)``, gradients averaged over
    the data-parallel axis; returns (params, opt_state, loss, aux)."""
    (loss, aux), grads = jax.value_and_grad(objective, has_aux=True)(params)
    updates, opt_state = optimizer.update(axis_mean(grads, axis_name), opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, aux


@dataclasses.dataclass(frozen=True, eq=False)
class SAC:
    """SAC networks, optimizers and update functions; all state lives in ``SACState``.

    ``actor.apply(params, obs) -> (mean, log_std)`` and ``critic.apply(params, obs, action) ->
    (num_critics, B)`` are the only interfaces assumed, so other networks can be plugged in.
    """

    config: SACConfig
    obs_dim: int
    action_dim: int
    target_entropy: float
    actor: nn.Module
    critic: nn.Module
    actor_optimizer: optax.GradientTransformation
    critic_optimizer: optax.GradientTransformation
    alpha_optimizer: optax.GradientTransformation
    # Data parallelism: inside shard_map/pmap over this axis, gradients (and metrics) are averaged
    # across devices, so every device applies the same update to its replicated parameters.
    axis_name: str | None = None

    def _mean(self, tree: PyTree) -> PyTree:
        return axis_mean(tree, self.axis_name)

    def gradient_step(self, objective, params: PyTree, optimizer, opt_state):
        return gradient_step(objective, params, optimizer, opt_state, self.axis_name)

    def init(self, key: Array) -> SACState:
        """Fresh parameters; the target critic starts as a copy of the online critic."""
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_dim), jnp.float32)
        action = jnp.zeros((1, self.action_dim), jnp.float32)
        actor_params = self.actor.init(k_actor, obs)
        critic_params = self.critic.init(k_critic, obs, action)
        log_alpha = jnp.asarray(math.log(self.config.init_alpha), jnp.float32)
        return SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.array, critic_params),
            log_alpha=log_alpha,
            actor_opt_state=self.actor_optimizer.init(actor_params),
            critic_opt_state=self.critic_optimizer.init(critic_params),
            alpha_opt_state=self.alpha_optimizer.init(log_alpha),
            step=jnp.zeros((), jnp.int32),
        )

    def act(
        self, actor_params: PyTree, obs: Array, key: Array, deterministic: bool | Array = False
    ) -> Array:
        """Action in [-1, 1]: a tanh-Gaussian sample, or tanh(mean) when ``deterministic``."""
        mean, log_std = self.actor.apply(actor_params, obs)
        sampled, _ = sample_tanh_gaussian(key, mean, log_std)
        return jnp.where(deterministic, deterministic_action(mean), sampled)

    def td_target(self, state: SACState, batch: Any, key: Array) -> Array:
        """Critic target for ``batch`` with a' ~ pi(s') drawn with ``key`` and the target critic."""
        _, _, reward, next_obs, terminal = _batch_fields(batch)
        mean, log_std = self.actor.apply(state.actor_params, next_obs)
        next_action, next_log_prob = sample_tanh_gaussian(key, mean, log_std)
        next_q = self.critic.apply(state.target_critic_params, next_obs, next_action)
        alpha = jnp.exp(state.log_alpha)
        return critic_target(reward, terminal, next_q, next_log_prob, alpha, self.config.discount)

    def update(self, state: SACState, batch: Any, key: Array) -> tuple[SACState, dict[str, Array]]:
        """One gradient step: critic, then actor (against the new critic), then alpha, then Polyak.

        ``key`` is split into (a' sampling for the target, a sampling for the actor loss).
        """
        obs, action, _, _, _ = _batch_fields(batch)
        k_target, k_actor = jax.random.split(key)
        alpha = jnp.exp(state.log_alpha)
        target = self.td_target(state, batch, k_target)

        def critic_objective(params: PyTree) -> tuple[Array, Array]:
            q = self.critic.apply(params, obs, action)
            return critic_loss(q, target), q

        critic_params, critic_opt_state, c_loss, q = self.gradient_step(
            critic_objective, state.critic_params, self.critic_optimizer, state.critic_opt_state
        )

        def actor_objective(params: PyTree) -> tuple[Array, Array]:
            mean, log_std = self.actor.apply(params, obs)
            pi_action, log_prob = sample_tanh_gaussian(k_actor, mean, log_std)
            q_pi = self.critic.apply(critic_params, obs, pi_action)
            return actor_loss(alpha, log_prob, q_pi), log_prob

        actor_params, actor_opt_state, a_loss, log_prob = self.gradient_step(
            actor_objective, state.actor_params, self.actor_optimizer, state.actor_opt_state
        )

        def temperature_objective(log_alpha: Array) -> tuple[Array, None]:
            return alpha_loss(log_alpha, log_prob, self.target_entropy), None

        log_alpha, alpha_opt_state, _, _ = self.gradient_step(
            temperature_objective, state.log_alpha, self.alpha_optimizer, state.alpha_opt_state
        )

        new_state = SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=polyak_update(
                state.target_critic_params, critic_params, self.config.tau
            ),
            log_alpha=log_alpha,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            alpha_opt_state=alpha_opt_state,
            step=state.step + 1,
        )
        metrics = self._mean(
            {
                "critic_loss": c_loss,
                "actor_loss": a_loss,
                "alpha": alpha,
                "entropy": -jnp.mean(log_prob),
                "q_mean": jnp.mean(q),
            }
        )
        return new_state, metrics


def make_sac(
    obs_dim: int,
    action_dim: int,
    config: SACConfig | None = None,
    actor: nn.Module | None = None,
    critic: nn.Module | None = None,
    axis_name: str | None = None,
) -> SAC:
    """Build SAC; default networks are TanhGaussianPolicy / TwinQ shaped by ``config``."""
    config = SACConfig() if config is None else config
    for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if actor is None:
        actor = TanhGaussianPolicy(
            action_dim, config.hidden, config.depth, matmul_dtype=config.matmul_dtype
        )
    if critic is None:
        critic = TwinQ(config.hidden, config.depth, matmul_dtype=config.matmul_dtype)
    target_entropy = (
        -float(action_dim) if config.target_entropy is None else float(config.target_entropy)
    )
    return SAC(
        config=config,
        obs_dim=obs_dim,
        action_dim=action_dim,
        target_entropy=target_entropy,
        actor=actor,
        critic=critic,
        actor_optimizer=optax.adam(config.actor_lr),
        critic_optimizer=optax.adam(config.critic_lr),
        alpha_optimizer=optax.adam(config.alpha_lr),
        axis_name=axis_name,
    )
