"""HSD-3 high level: its hyper-parameters, the batch it learns from and its state."""

from __future__ import annotations

import math
from typing import Any

import jax
import optax
from flax import struct

from hsdjax.agents import sac
from hsdjax.nets import (
    check_matmul_dtype,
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
