"""HSD-3 high level: the networks pi_f, pi_g and Q(s, F, g, time), and Q for every goal space at
once (appendix D.1; the derivation in docs/hsd3.md)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from hsdjax.nets import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Dense,
    SkipMLP,
    TwinQ,
    matmul,
)

Array = jax.Array
PyTree = Any


class TaskPolicy(nn.Module):
    """pi_f: SkipMLP trunk -> logits over the ``num_subsets`` goal spaces."""

    num_subsets: int
    hidden: int
    depth: int = 4
    matmul_dtype: Any = None

    @nn.compact
    def __call__(self, obs: Array) -> Array:
        h = SkipMLP(self.hidden, self.depth, self.matmul_dtype, name="trunk")(obs)
        return Dense(self.num_subsets, self.matmul_dtype, name="logits")(h)


class SubgoalPolicy(nn.Module):
    """pi_g: SkipMLP trunk -> per-head pre-tanh (mean, log_std), each (..., N, n), log_std clipped.

    Masking to each head's subset is done by ``sample_subgoals`` / ``HSD3.act``.
    """

    num_subsets: int
    goal_dim: int
    hidden: int
    depth: int = 4
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX
    matmul_dtype: Any = None

    @nn.compact
    def __call__(self, obs: Array) -> tuple[Array, Array]:
        h = SkipMLP(self.hidden, self.depth, self.matmul_dtype, name="trunk")(obs)
        shape = (*h.shape[:-1], self.num_subsets, self.goal_dim)
        size = self.num_subsets * self.goal_dim
        mean = Dense(size, self.matmul_dtype, name="mean")(h).reshape(shape)
        log_std = Dense(size, self.matmul_dtype, name="log_std")(h).reshape(shape)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def plain_action_input(subset_onehot: Array, goal: Array, time: Array) -> Array:
    """concat[goal, one_hot, time]: every goal space shares the same n goal inputs."""
    time = jnp.asarray(time, jnp.float32)[..., None]
    return jnp.concatenate([goal, subset_onehot, time], axis=-1)


def critic_action_input(subset_onehot: Array, goal: Array, time: Array) -> Array:
    """The critic's action features concat[one_hot (x) goal, one_hot, time].

    subset_onehot (..., N), goal (..., n), time (...) -> (..., N*n + N + 1); the outer product puts
    the goal into the chosen goal space's own channel of n numbers, all other channels are 0.
    """
    expanded = subset_onehot[..., :, None] * goal[..., None, :]
    expanded = expanded.reshape(*expanded.shape[:-2], -1)
    time = jnp.asarray(time, jnp.float32)[..., None]
    return jnp.concatenate([expanded, subset_onehot, time], axis=-1)


class SubsetGoalCritic(nn.Module):
    """Twin Q(s, F, g, time) -> (num_critics, ...) on ``critic_action_input`` (``TwinQ``)."""

    hidden: int
    depth: int = 4
    matmul_dtype: Any = None
    num_critics: int = 2
    channels: bool = True  # False: `plain_action_input`

    @nn.compact
    def __call__(self, obs: Array, subset_onehot: Array, goal: Array, time: Array) -> Array:
        build = critic_action_input if self.channels else plain_action_input
        action = build(subset_onehot, goal, time)
        obs = jnp.broadcast_to(obs, (*action.shape[:-1], obs.shape[-1]))
        critic = TwinQ(self.hidden, self.depth, self.matmul_dtype, self.num_critics, name="twin")
        return critic(obs, action)


def all_subsets_q(
    critic: SubsetGoalCritic, params: PyTree, obs: Array, goals: Array, time: Array
) -> Array:
    """Q_k(s, F, g^F, time) for every goal space F at once: (num_critics, B, N).

    The same function as ``critic.apply(params, obs[:, None], eye(N), goals, time)`` (same
    parameters), at about 40% of its arithmetic. Every layer of the D2RL trunk multiplies the
    input concat[obs, action features] by its kernel; written as obs @ W_obs + action @ W_act,
    the obs term is shared by the N rows of a state and computed once, and F's action features
    (g^F in F's channel, one_hot(F), time) reduce to g^F @ W_chan[F] + W_onehot[F] + time W_time,
    so nothing multiplies the N*n + N inputs that are 0. obs (B, d); goals (B, N, n), 0 outside
    F; time (B, N).
    """
    tower = params["params"]["twin"]["towers"]
    dense = [tower["trunk"][f"dense_{i}"] for i in range(critic.depth)]
    num_subsets, goal_dim = goals.shape[-2:]
    obs_size = obs.shape[-1]
    dtype = critic.matmul_dtype
    obs = obs.astype(jnp.float32)
    goals = goals.astype(jnp.float32)
    time = jnp.asarray(time, jnp.float32)

    def input_term(kernel: Array) -> Array:
        """[obs, action features of every F] @ kernel for kernel (K, d + d_act, H): (K, B, N, H)."""
        w_obs, w_act = kernel[:, :obs_size], kernel[:, obs_size:]
        goal_rows = num_subsets * goal_dim if critic.channels else goal_dim
        w_goal, w_onehot, w_time = (
            w_act[:, :goal_rows],
            w_act[:, goal_rows : goal_rows + num_subsets],
            w_act[:, goal_rows + num_subsets],
        )
        if critic.channels:  # g^F meets only channel F's rows
            w_goal = w_goal.reshape(w_goal.shape[0], num_subsets, goal_dim, -1)
            # A sum of n broadcast products, not a dot: XLA fuses it with the adds below, where
            # a dot batched over F would be N tiny matmuls plus transposes of (K, B, N, H).
            goal_term = jnp.sum(goals[None, :, :, :, None] * w_goal[:, None], axis=-2)
        else:
            goal_term = matmul("bfj,kjh->kbfh", goals, w_goal, dtype)
        obs_term = matmul("bd,kdh->kbh", obs, w_obs, dtype)[:, :, None, :]
        time_term = time[None, :, :, None] * w_time[:, None, None, :]
        return obs_term + goal_term + w_onehot[:, None, :, :] + time_term

    def bias(layer: dict) -> Array:
        return layer["bias"][:, None, None, :]

    h = nn.relu(input_term(dense[0]["kernel"]) + bias(dense[0]))
    hidden = h.shape[-1]
    for layer in dense[1:]:
        kernel = layer["kernel"]  # rows: [h, obs, action features], as SkipMLP concatenates
        h = nn.relu(
            matmul("kbfh,khg->kbfg", h, kernel[:, :hidden], dtype)
            + input_term(kernel[:, hidden:])
            + bias(layer)
        )
    out = tower["out"]
    q = matmul("kbfh,kho->kbfo", h, out["kernel"], dtype)[..., 0]
    return q + out["bias"][:, 0, None, None]
