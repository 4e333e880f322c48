"""Tests for hsdjax.nets: shapes, D2RL skip wiring, critic init, tanh-Gaussian log-prob, bf16."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import nets

OBS, ACT, H, B = 5, 3, 32, 7


def _inputs(seed: int = 0) -> tuple[jax.Array, jax.Array]:
    k1, k2 = jax.random.split(jax.random.key(seed))
    return jax.random.normal(k1, (B, OBS)), jax.random.uniform(k2, (B, ACT), minval=-1, maxval=1)


def test_skip_mlp_shapes_and_concatenation():
    x, _ = _inputs()
    mlp = nets.SkipMLP(H)
    params = mlp.init(jax.random.key(0), x)["params"]
    assert params["dense_0"]["kernel"].shape == (OBS, H)
    for i in (1, 2, 3):
        assert params[f"dense_{i}"]["kernel"].shape == (H + OBS, H)
    assert "dense_4" not in params
    h = mlp.apply({"params": params}, x)
    assert h.shape == (B, H)
    assert bool(jnp.all(h >= 0))
    # Skip wiring: layer k sees concat[h, x], so recompute by hand.
    ref = jax.nn.relu(x @ params["dense_0"]["kernel"] + params["dense_0"]["bias"])
    for i in (1, 2, 3):
        p = params[f"dense_{i}"]
        ref = jax.nn.relu(jnp.concatenate([ref, x], -1) @ p["kernel"] + p["bias"])
    np.testing.assert_allclose(h, ref, rtol=1e-5, atol=1e-5)


def test_policy_shapes_and_log_std_clip():
    x, _ = _inputs()
    pi = nets.TanhGaussianPolicy(ACT, H)
    params = pi.init(jax.random.key(0), x)
    mean, log_std = pi.apply(params, x * 1e4)  # huge inputs push log_std past both bounds
    assert mean.shape == log_std.shape == (B, ACT)
    assert float(log_std.min()) >= -5.0 and float(log_std.max()) <= 2.0
    assert float(log_std.min()) == -5.0 or float(log_std.max()) == 2.0
    single_mean, _ = pi.apply(params, x[0])
    assert single_mean.shape == (ACT,)


def test_twin_q_zero_init_shape_and_independent_towers():
    x, a = _inputs()
    q = nets.TwinQ(H)
    params = q.init(jax.random.key(0), x, a)
    out = q.apply(params, x, a)
    assert out.shape == (2, B)
    assert bool(jnp.all(out == 0.0))
    towers = params["params"]["towers"]
    assert towers["trunk"]["dense_0"]["kernel"].shape == (2, OBS + ACT, H)
    for i in (1, 2, 3):
        assert towers["trunk"][f"dense_{i}"]["kernel"].shape == (2, H + OBS + ACT, H)
    assert towers["out"]["kernel"].shape == (2, H, 1)
    k0 = towers["trunk"]["dense_0"]["kernel"]
    assert not np.allclose(k0[0], k0[1])  # split_rngs: towers get different init


def test_twin_q_matches_two_separate_towers():
    x, a = _inputs()
    q = nets.TwinQ(H)
    params = q.init(jax.random.key(0), x, a)
    # Give the output layers non-zero weights so the check is not trivially 0 == 0.
    params = jax.tree.map(lambda p: p + 0.1, params)
    out = q.apply(params, x, a)
    xa = jnp.concatenate([x, a], -1)
    for j in range(2):
        tower = jax.tree.map(lambda p, j=j: p[j], params["params"]["towers"])
        h = nets.SkipMLP(H).apply({"params": tower["trunk"]}, xa)
        ref = (h @ tower["out"]["kernel"] + tower["out"]["bias"])[:, 0]
        np.testing.assert_allclose(out[j], ref, rtol=1e-5, atol=1e-5)


def test_skip_q_shape_and_output_init():
    x, a = _inputs()
    q = nets.SkipQ(H)
    params = q.init(jax.random.key(0), x, a)
    assert q.apply(params, x, a).shape == (B,)
    k = params["params"]["out"]["kernel"]
    assert k.shape == (H, 1)
    assert float(jnp.abs(k).max()) <= 0.003 and float(jnp.abs(k).max()) > 0


def test_tanh_gaussian_log_prob_matches_numpy_reference():
    k1, k2, k3 = jax.random.split(jax.random.key(1), 3)
    mean = jax.random.normal(k1, (64, ACT))
    log_std = jax.random.uniform(k2, (64, ACT), minval=-2.0, maxval=0.5)
    action, log_prob = nets.sample_tanh_gaussian(k3, mean, log_std)
    assert action.shape == (64, ACT) and log_prob.shape == (64,)
    a = np.asarray(action, np.float64)
    m, s = np.asarray(mean, np.float64), np.exp(np.asarray(log_std, np.float64))
    keep = np.all(np.abs(a) < 0.999, axis=-1)  # atanh is ill-conditioned near +-1
    assert keep.sum() > 32
    u = np.arctanh(a)
    ref = np.sum(
        -0.5 * ((u - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi) - np.log(1 - a**2), -1
    )
    np.testing.assert_allclose(np.asarray(log_prob)[keep], ref[keep], rtol=1e-4, atol=1e-3)


def test_tanh_log_prob_finite_when_saturated():
    mean = jnp.full((4, ACT), 30.0)
    _, log_prob = nets.sample_tanh_gaussian(jax.random.key(0), mean, jnp.full((4, ACT), -5.0))
    assert bool(jnp.all(jnp.isfinite(log_prob)))
    np.testing.assert_allclose(
        nets.tanh_log_det_jacobian(jnp.array([0.0, 1.0, -3.0])),
        np.log(1 - np.tanh([0.0, 1.0, -3.0]) ** 2),
        rtol=1e-5,
    )


def test_deterministic_action_is_tanh_mean():
    m = jnp.linspace(-3, 3, 7)
    np.testing.assert_allclose(nets.deterministic_action(m), np.tanh(m), rtol=1e-6)


def test_bf16_matmuls_close_to_float32_and_params_float32():
    x, a = _inputs()
    for f32, b16, args in (
        (
            nets.TanhGaussianPolicy(ACT, H),
            nets.TanhGaussianPolicy(ACT, H, matmul_dtype=jnp.bfloat16),
            (x,),
        ),
        (nets.SkipQ(H), nets.SkipQ(H, matmul_dtype=jnp.bfloat16), (x, a)),
    ):
        params = f32.init(jax.random.key(0), *args)
        params16 = b16.init(jax.random.key(0), *args)
        assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(params16))
        out, out16 = (
            jax.tree.leaves(f32.apply(params, *args)),
            jax.tree.leaves(b16.apply(params, *args)),
        )
        for o, o16 in zip(out, out16, strict=True):
            assert o16.dtype == jnp.float32
            # Relative to how much the output varies over the inputs: a fresh critic's output
            # layer starts in U(+-0.003), so its outputs differ by ~1e-3 (bf16 errs by ~0.5% of
            # that, the policy by ~0.4% of its spread); a fixed tolerance would pass anything.
            spread = float(np.ptp(np.asarray(o)))
            assert spread > 0 and float(np.abs(o16 - o).max()) <= 0.02 * spread
    q16 = nets.TwinQ(H, matmul_dtype=jnp.bfloat16)
    p = q16.init(jax.random.key(0), x, a)
    assert q16.apply(p, x, a).shape == (2, B)


def test_bad_matmul_dtype_raises():
    x, _ = _inputs()
    with pytest.raises(ValueError, match="matmul_dtype"):
        nets.SkipMLP(H, matmul_dtype=jnp.float16).init(jax.random.key(0), x)


def test_twin_q_hidden_init_matches_published_grouped_linear():
    # The published SkipDoubleQNetwork fuses both critics: layers 2..4 are GroupedLinear with a
    # (2H, 2(H + n_in)) weight whose torch init (kaiming_uniform a=sqrt(5), bias 1/sqrt(fan_in))
    # draws U(+-1/sqrt(2(H + n_in))); layer 1 is a plain Linear(n_in, 2H): U(+-1/sqrt(n_in)).
    hidden, n_in = 256, OBS + ACT
    x, a = _inputs()
    params = nets.TwinQ(hidden).init(jax.random.key(0), x, a)["params"]["towers"]["trunk"]
    for i in range(4):
        bound = n_in**-0.5 if i == 0 else (2 * (hidden + n_in)) ** -0.5
        for name in ("kernel", "bias"):
            w = np.asarray(params[f"dense_{i}"][name])
            assert float(np.abs(w).max()) <= bound, (i, name)
            assert float(np.abs(w).max()) > 0.95 * bound, (i, name)  # the whole range is used
    # The policy trunk keeps torch.nn.Linear's init (fan-in of one layer).
    trunk = nets.SkipMLP(hidden).init(jax.random.key(0), x)["params"]
    assert float(np.abs(trunk["dense_1"]["kernel"]).max()) > (2 * (hidden + OBS)) ** -0.5
