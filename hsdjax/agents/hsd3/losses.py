"""HSD-3 high level: the factorized SAC loss math on plain arrays (appendix D.1, docs/hsd3.md)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from hsdjax.agents.hsd3.config import (
    BATCH_KEYS,
    HSD3Batch,
)
from hsdjax.nets import (
    sample_tanh_gaussian,
)

Array = jax.Array
PyTree = Any


def masked_mean_log_prob(per_dim_log_prob: Array, mask: Array) -> Array:
    """sum over F's active dims of the per-dim log-probs / |F|; (..., N, n), (N, n) -> (..., N).

    ``jnp.where`` (not a product) drops masked dims, so even a non-finite value there cannot leak.
    """
    active = mask > 0
    total = jnp.sum(jnp.where(active, per_dim_log_prob, 0.0), axis=-1)
    return total / jnp.maximum(jnp.sum(active, axis=-1), 1).astype(jnp.float32)


def sample_subgoals(key: Array, mean: Array, log_std: Array, masks: Array) -> tuple[Array, Array]:
    """One reparameterized goal per head: (goals (..., N, n) masked to 0, lp (..., N)).

    lp is the per-dimension tanh-Gaussian log-prob averaged over each head's active dims
    (``masked_mean_log_prob``). ``masks`` is ``goal_space.subsets`` (N, n).
    """
    # A trailing axis of size 1 makes sample_tanh_gaussian's sum over the last axis a no-op, so it
    # returns per-dimension log-probs (tanh Jacobian included).
    goal, per_dim = sample_tanh_gaussian(key, mean[..., None], log_std[..., None])
    goal = jnp.where(masks > 0, goal[..., 0], 0.0)
    return goal, masked_mean_log_prob(per_dim, masks)


def categorical_entropy(logits: Array) -> Array:
    """H = -sum_F p_F log p_F over the last axis, from logits (finite for any finite logits)."""
    log_p = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.sum(jnp.exp(log_p) * log_p, axis=-1)


def soft_value(
    logits: Array,
    q: Array,
    log_prob_c: Array,
    alpha_c: Array,
    alpha_d: Array | float,
    log_num_choices: Array | float | None = None,
) -> Array:
    """V = sum_F p_F (min_k q_k[F] - alpha_c[F] lp_F) + alpha_d (H - log N), shape (B,).

    logits (B, N); q (num_critics, B, N); log_prob_c (B, N); alpha_c (N,); alpha_d scalar.
    ``log_num_choices``: log of the number of allowed goal spaces (default log N). With fewer
    allowed (SD: one), the uniform policy over them keeps the term at 0 instead of adding the
    constant -alpha_d log N to every reward.
    """
    log_n = math.log(logits.shape[-1]) if log_num_choices is None else log_num_choices
    probs = jax.nn.softmax(logits, axis=-1)
    per_subset = jnp.min(q, axis=0) - alpha_c * log_prob_c
    per_subset = jnp.where(probs > 0, per_subset, 0.0)  # a disallowed F's Q never leaks in
    entropy = categorical_entropy(logits)
    return jnp.sum(probs * per_subset, axis=-1) + alpha_d * (entropy - log_n)


def critic_target(
    reward: Array,
    discount: Array,
    terminal: Array,
    next_logits: Array,
    next_q: Array,
    next_log_prob_c: Array,
    alpha_c: Array,
    alpha_d: Array | float,
    log_num_choices: Array | float | None = None,
) -> Array:
    """y = reward + discount (1 - terminal) V(s') with ``soft_value``; gradient-stopped, (B,)."""
    not_done = 1.0 - terminal.astype(jnp.float32)
    value = soft_value(next_logits, next_q, next_log_prob_c, alpha_c, alpha_d, log_num_choices)
    return jax.lax.stop_gradient(reward + discount * not_done * value)


def actor_loss(
    logits: Array,
    q: Array,
    log_prob_c: Array,
    alpha_c: Array,
    alpha_d: Array | float,
    log_num_choices: Array | float | None = None,
) -> Array:
    """mean_B [sum_F p_F (alpha_c[F] lp_F - min_k q_k[F]) - alpha_d (H - log N)] = -mean_B V.

    Shapes as in ``soft_value``; the temperatures are constants here.
    """
    alpha_c = jax.lax.stop_gradient(alpha_c)
    alpha_d = jax.lax.stop_gradient(alpha_d)
    return -jnp.mean(soft_value(logits, q, log_prob_c, alpha_c, alpha_d, log_num_choices))


def alpha_c_loss(log_alpha_c: Array, probs: Array, log_prob_c: Array, target_c: float) -> Array:
    """-mean_B sum_F p_F alpha_c[F] (lp_F + target_c); only log_alpha_c (N,) gets gradients.

    ``target_c`` is the target per-dimension entropy (-1). An entropy -lp_F above it makes
    (lp_F + target_c) negative: the loss then grows with alpha_c[F], so gradient descent lowers it
    (and raises it in the opposite case).
    """
    weight = jax.lax.stop_gradient(probs * (log_prob_c + target_c))
    return -jnp.mean(jnp.sum(jnp.exp(log_alpha_c) * weight, axis=-1))


def alpha_d_loss(log_alpha_d: Array, entropy: Array, target_d: float) -> Array:
    """alpha_d (mean_B H - target_d): lowers alpha_d when the entropy is above its target."""
    return jnp.exp(log_alpha_d) * jax.lax.stop_gradient(jnp.mean(entropy) - target_d)


def as_batch(batch: Any) -> HSD3Batch:
    """An ``HSD3Batch`` from itself or a mapping with ``BATCH_KEYS``; checks the (B,) fields."""
    if isinstance(batch, HSD3Batch):
        fields = {k: getattr(batch, k) for k in BATCH_KEYS}
    elif isinstance(batch, Mapping):
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(f"batch needs fields {BATCH_KEYS}; missing {missing}")
        fields = {k: batch[k] for k in BATCH_KEYS}
    else:
        raise ValueError(f"batch must be an HSD3Batch or a mapping, got {type(batch).__name__}")
    b = fields["obs"].shape[0]
    for name in ("action_subset", "reward", "discount", "terminal", "time"):
        if fields[name].shape != (b,):
            raise ValueError(f"batch {name} must have shape ({b},), got {fields[name].shape}")
    return HSD3Batch(**fields)
