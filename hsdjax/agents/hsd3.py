"""The HSD-3 high-level agent (Algorithm 2): networks and pure SAC updates for the factorized
action (F, g) of a goal space's index F and a goal g in that space (appendix D.1).

No environment and no training loop here: the loop builds ``HSD3Batch`` batches and calls
``HSD3.update``. SD and HSD-Bandit are data in the state (``allowed``, ``uniform``), not
compile-time switches. The derivation of the losses, the choices where the appendix and the
published code differ, and the variants are in ``docs/hsd3.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

from hsdjax.agents import sac
from hsdjax.agents.sac import critic_loss, polyak_update
from hsdjax.goal_spaces import GoalSpace
from hsdjax.nets import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Dense,
    SkipMLP,
    TwinQ,
    check_matmul_dtype,
    deterministic_action,
    matmul,
    sample_tanh_gaussian,
)

Array = jax.Array
PyTree = Any

BATCH_KEYS = (
    "obs",
    "action_subset",
    "action_goal",
    "reward",
    "discount",
    "terminal",
    "next_obs",
    "time",
)


TASK_CHOICES = ("learned", "uniform")
CRITIC_INPUTS = ("channels", "plain")

# Logit of a goal space that is not allowed: finite, so p * log p stays 0 (not nan) where p = 0.
DISALLOWED_LOGIT = -1e9


def _static(default: Any) -> Any:
    return struct.field(pytree_node=False, default=default)


@struct.dataclass
class HSD3Config:
    """HSD-3 high-level hyper-parameters (frozen, static under jit); published Walker defaults."""

    hidden: int = _static(256)
    depth: int = _static(4)
    discount: float = _static(0.99)  # gamma: the training loop's bootstrap factors are powers of it
    tau: float = _static(0.005)  # target <- (1 - tau) target + tau online
    task_lr: float = _static(3e-4)  # pi_f (goal-space choice); Humanoid: 1e-4
    subgoal_lr: float = _static(3e-4)  # pi_g (goal in the chosen space)
    critic_lr: float = _static(1e-4)
    alpha_lr: float = _static(1e-4)  # Adam for both alpha_d and alpha_c
    init_alpha_d: float = _static(1.0)
    init_alpha_c: float = _static(1.0)  # every entry of the per-goal-space vector
    target_entropy_factor_d: float = _static(0.5)  # target_d = factor * log N
    target_entropy_factor_c: float = _static(1.0)  # target_c = -factor (per active dimension)
    matmul_dtype: Any = _static(None)  # None/float32, or jnp.bfloat16 for bf16 matmuls
    # How `init` sets ``HSD3State.uniform``: "learned" (HSD-3, SD: pi_f and the factorized
    # losses) or "uniform" (HSD-Bandit: F uniform over the allowed spaces, pi_f, alpha_d unused).
    task_choice: str = _static("learned")
    # The critic's goal input: one channel per goal space (HSD-3, HSD-Bandit per appendix E) or
    # "plain" concat[g, one_hot(F), time] (the published HSD-Bandit's critic).
    critic_input: str = _static("channels")

    def __post_init__(self) -> None:
        for name in ("hidden", "depth"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        sac.check_real_numbers(self, (
            "discount", "tau", "task_lr", "subgoal_lr", "critic_lr", "alpha_lr", "init_alpha_d",
            "init_alpha_c", "target_entropy_factor_d", "target_entropy_factor_c",
        ))  # fmt: skip
        if not (isinstance(self.discount, int | float) and 0.0 <= self.discount <= 1.0):
            raise ValueError(f"discount must be in [0, 1], got {self.discount!r}")
        if not (isinstance(self.tau, int | float) and 0.0 < self.tau <= 1.0):
            raise ValueError(f"tau must be in (0, 1], got {self.tau!r}")
        for name in (
            "task_lr",
            "subgoal_lr",
            "critic_lr",
            "alpha_lr",
            "init_alpha_d",
            "init_alpha_c",
        ):
            self._check_positive(name)
        if not (
            isinstance(self.target_entropy_factor_d, int | float)
            and 0.0 <= self.target_entropy_factor_d <= 1.0
        ):
            raise ValueError(
                "target_entropy_factor_d must be in [0, 1] (the discrete entropy is at most "
                f"log N), got {self.target_entropy_factor_d!r}"
            )
        if not (
            isinstance(self.target_entropy_factor_c, int | float)
            and math.isfinite(self.target_entropy_factor_c)
        ):
            raise ValueError(
                f"target_entropy_factor_c must be a finite number, got "
                f"{self.target_entropy_factor_c!r}"
            )
        check_matmul_dtype(self.matmul_dtype)
        if self.task_choice not in TASK_CHOICES:
            raise ValueError(f"task_choice={self.task_choice!r}; valid: {list(TASK_CHOICES)}")
        if self.critic_input not in CRITIC_INPUTS:
            raise ValueError(f"critic_input={self.critic_input!r}; valid: {list(CRITIC_INPUTS)}")

    def _check_positive(self, name: str) -> None:
        value = getattr(self, name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name} must be a finite positive number, got {value!r}")
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite positive number, got {value!r}")


@struct.dataclass
class HSD3Batch:
    """A batch of high-level transitions (leading axis B on every field).

    obs / next_obs: (B, obs_size) high-level observations (task features + robot observation).
    action_subset: (B,) int, the goal-space index F. action_goal: (B, n), the goal in [-1, 1]^n
    (coordinates outside F are ignored: they are masked again before entering the critic).
    reward: (B,), the (possibly discounted-sum) reward. discount: (B,), the bootstrap factor.
    terminal: (B,), 1 = do not bootstrap. time: (B,), the in-option step index of ``obs``.
    """

    obs: Array
    action_subset: Array
    action_goal: Array
    reward: Array
    discount: Array
    terminal: Array
    next_obs: Array
    time: Array


@struct.dataclass
class HSD3State:
    """Everything that changes during training (a pytree: scan/jit/checkpoint friendly).

    ``policy_params`` is ``{"task": pi_f params, "subgoal": pi_g params}`` (what ``act`` takes).
    """

    policy_params: PyTree
    critic_params: PyTree
    target_critic_params: PyTree
    log_alpha_d: Array  # ()
    log_alpha_c: Array  # (N,)
    policy_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    step: Array
    # (N,) 1 for goal spaces F may take, 0 otherwise (all ones for HSD-3; one-hot for SD). Data,
    # not a compile-time constant, so runs with different goal spaces vmap into one program.
    allowed: Array
    # () 1: F uniform over the allowed goal spaces instead of pi_f (HSD-Bandit's training), 0: pi_f.
    uniform: Array


# ------------------------------------------------------------------------------------------------
# Networks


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


# ------------------------------------------------------------------------------------------------
# Pure pieces: distributions and the loss math on plain arrays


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


# ------------------------------------------------------------------------------------------------
# The agent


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
