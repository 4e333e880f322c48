"""Networks for HSD-3 and its baselines (flax linen): D2RL skip MLPs, tanh-Gaussian policy, critics.

Shapes follow the published HSD-3 code (spec section 4): 4 hidden ReLU layers whose layers 2..4 see
concat[h, x] (dense input concatenation as in D2RL, not residual sums), a Gaussian head with
separate mean / log-std layers and log-std clamped to [-5, 2], a twin critic with a zero-initialized
output layer and a single critic whose output weights start in U(+-0.003).

Linear layers are initialized like ``torch.nn.Linear`` (kernel and bias U(+-1/sqrt(fan_in))) so the
starting point matches the published PyTorch models. Parameters are always float32; ``matmul_dtype``
(``None`` = float32, or ``jnp.bfloat16``) only sets the dtype that matmul operands are cast to,
with float32 accumulation and float32 activations between layers: bf16 matmuls are the main speed
lever on H100/H200 (see performance_anchors.md), and keeping everything else in float32 keeps the
optimizer and the TD targets exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

Array = jax.Array
Initializer = Callable[..., Array]

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_VALID_MATMUL_DTYPES = (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16))


def check_matmul_dtype(matmul_dtype: Any) -> None:
    """Raise ValueError unless ``matmul_dtype`` is None, float32 or bfloat16."""
    if matmul_dtype is None:
        return
    try:
        ok = jnp.dtype(matmul_dtype) in _VALID_MATMUL_DTYPES
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(
            f"matmul_dtype must be None, jnp.float32 or jnp.bfloat16, got {matmul_dtype!r}"
        )


def matmul(spec: str, x: Array, w: Array, matmul_dtype: Any = None) -> Array:
    """``jnp.einsum(spec, x, w)`` in float32, or with both operands in ``matmul_dtype`` (e.g.
    bfloat16) accumulating in float32."""
    if matmul_dtype is None or jnp.dtype(matmul_dtype) == jnp.float32:
        return jnp.einsum(spec, x, w)
    return jnp.einsum(
        spec, x.astype(matmul_dtype), w.astype(matmul_dtype), preferred_element_type=jnp.float32
    )


def uniform_init(bound: float) -> Initializer:
    """U(-bound, bound) initializer (flax signature: key, shape, dtype)."""

    def init(key: Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Dense(nn.Module):
    """Linear layer with float32 params and an optional lower-precision matmul.

    ``kernel_init`` / ``bias_init`` default to torch.nn.Linear's U(+-1/sqrt(fan_in)); the bias
    default needs fan_in, which is why this is not ``nn.Dense``.
    """

    features: int
    matmul_dtype: Any = None
    kernel_init: Initializer | None = None
    bias_init: Initializer | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        check_matmul_dtype(self.matmul_dtype)
        fan_in = x.shape[-1]
        default = uniform_init(1.0 / math.sqrt(fan_in))
        kernel = self.param(
            "kernel", self.kernel_init or default, (fan_in, self.features), jnp.float32
        )
        bias = self.param("bias", self.bias_init or default, (self.features,), jnp.float32)
        return matmul("...i,io->...o", x.astype(jnp.float32), kernel, self.matmul_dtype) + bias


class SkipMLP(nn.Module):
    """D2RL trunk: h1 = relu(W1 x); h_k = relu(W_k concat[h_{k-1}, x]) for k = 2..depth.

    ``init_groups``: layers 2..depth start in U(+-1/sqrt(init_groups * fan_in)), as one group of
    the published ``GroupedLinear`` (its torch init counts the fan-in of the whole masked weight,
    all groups together); 1 is torch.nn.Linear's init.
    """

    hidden: int
    depth: int = 4
    matmul_dtype: Any = None
    init_groups: int = 1

    @nn.compact
    def __call__(self, x: Array) -> Array:
        if self.depth < 1:
            raise ValueError(f"SkipMLP depth must be >= 1, got {self.depth}")
        x = x.astype(jnp.float32)
        h = nn.relu(Dense(self.hidden, self.matmul_dtype, name="dense_0")(x))
        grouped = None
        if self.init_groups != 1:
            grouped = uniform_init(1.0 / math.sqrt(self.init_groups * (self.hidden + x.shape[-1])))
        for i in range(1, self.depth):
            h = nn.relu(
                Dense(self.hidden, self.matmul_dtype, grouped, grouped, name=f"dense_{i}")(
                    jnp.concatenate([h, x], axis=-1)
                )
            )
        return h


class TanhGaussianPolicy(nn.Module):
    """Gaussian policy head on a SkipMLP; returns pre-tanh (mean, log_std), log_std clipped."""

    action_dim: int
    hidden: int
    depth: int = 4
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX
    matmul_dtype: Any = None

    @nn.compact
    def __call__(self, obs: Array) -> tuple[Array, Array]:
        h = SkipMLP(self.hidden, self.depth, self.matmul_dtype, name="trunk")(obs)
        mean = Dense(self.action_dim, self.matmul_dtype, name="mean")(h)
        log_std = Dense(self.action_dim, self.matmul_dtype, name="log_std")(h)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def tanh_log_det_jacobian(u: Array) -> Array:
    """Elementwise log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), finite for any u."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def sample_tanh_gaussian(key: Array, mean: Array, log_std: Array) -> tuple[Array, Array]:
    """Reparameterized a = tanh(mean + std * eps); log_prob summed over the last axis.

    The tanh correction uses ``tanh_log_det_jacobian`` of the pre-tanh sample, so it stays exact
    when the action saturates at +-1 (where log(1 - a^2) would be -inf).
    """
    eps = jax.random.normal(key, mean.shape, jnp.float32)
    u = mean + jnp.exp(log_std) * eps
    gauss = -0.5 * jnp.square(eps) - log_std - 0.5 * math.log(2.0 * math.pi)
    log_prob = jnp.sum(gauss - tanh_log_det_jacobian(u), axis=-1)
    return jnp.tanh(u), log_prob


def deterministic_action(mean: Array) -> Array:
    """The policy's evaluation action: tanh of the Gaussian mean (as in the published code)."""
    return jnp.tanh(mean)


class _QTower(nn.Module):
    """One critic of TwinQ: SkipMLP + Dense(1) with zero-initialized kernel and bias; layers
    2..depth initialized as one of ``init_groups`` groups of the published GroupedLinear."""

    hidden: int
    depth: int = 4
    matmul_dtype: Any = None
    init_groups: int = 1

    @nn.compact
    def __call__(self, x: Array) -> Array:
        h = SkipMLP(self.hidden, self.depth, self.matmul_dtype, self.init_groups, name="trunk")(x)
        zeros = nn.initializers.zeros_init()
        q = Dense(1, self.matmul_dtype, kernel_init=zeros, bias_init=zeros, name="out")(h)
        return q[..., 0]


class TwinQ(nn.Module):
    """Twin critic Q_j(obs, action), j = 1, 2, as one batched computation; returns (2, batch).

    The towers are independent (own params, own init keys) but vmapped, so each layer is one
    batched matmul for both critics: the same function as the published grouped-linear fusion.
    Zero-initialized outputs make Q start at exactly 0. The published GroupedLinear layers
    (2..depth) draw U(+-1/sqrt(fan_in)) with fan_in = num_critics * (hidden + n_in), the width of
    the fused, block-masked weight; each tower's layers start in that range too.
    """

    hidden: int
    depth: int = 4
    matmul_dtype: Any = None
    num_critics: int = 2

    @nn.compact
    def __call__(self, obs: Array, action: Array) -> Array:
        x = jnp.concatenate([obs, action], axis=-1)
        towers = nn.vmap(
            _QTower,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        tower = towers(self.hidden, self.depth, self.matmul_dtype, self.num_critics, name="towers")
        return tower(x)


class SkipQ(nn.Module):
    """Single critic Q(obs, action) -> (batch,), for the reachability/controllability estimate.

    Output kernel starts in U(+-0.003) (bias keeps the torch default), as in the published code.
    """

    hidden: int
    depth: int = 4
    matmul_dtype: Any = None

    @nn.compact
    def __call__(self, obs: Array, action: Array) -> Array:
        x = jnp.concatenate([obs, action], axis=-1)
        h = SkipMLP(self.hidden, self.depth, self.matmul_dtype, name="trunk")(x)
        q = Dense(1, self.matmul_dtype, kernel_init=uniform_init(0.003), name="out")(h)
        return q[..., 0]


def param_count(params: Any) -> int:
    """Total number of parameters in a pytree (for logging and sanity checks)."""
    return int(sum(np.prod(p.shape) for p in jax.tree.leaves(params)))
