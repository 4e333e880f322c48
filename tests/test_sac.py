"""Tests for hsdjax.agents.sac: TD targets, Polyak math, config checks, learning a 1-D problem."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import nets, replay
from hsdjax.agents import sac as sac_lib
from hsdjax.agents.sac import SACConfig, make_sac
from hsdjax.train.offpolicy import scan_updates

SMALL = SACConfig(hidden=32, depth=4)


def _batch(key: jax.Array, b: int, obs_dim: int, act_dim: int, terminal) -> dict[str, jax.Array]:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return {
        "obs": jax.random.normal(k1, (b, obs_dim)),
        "action": jax.random.uniform(k2, (b, act_dim), minval=-1, maxval=1),
        "reward": jax.random.normal(k3, (b,)),
        "next_obs": jax.random.normal(k4, (b, obs_dim)),
        "terminal": jnp.asarray(terminal),
    }


def test_critic_target_by_hand():
    y = sac_lib.critic_target(
        reward=jnp.array([1.0, 2.0]),
        terminal=jnp.array([0.0, 1.0]),
        next_q=jnp.array([[3.0, 4.0], [5.0, 0.0]]),  # min over critics: [3, 0]
        next_log_prob=jnp.array([0.5, 0.7]),
        alpha=0.2,
        discount=0.9,
    )
    np.testing.assert_allclose(y, [1.0 + 0.9 * (3.0 - 0.2 * 0.5), 2.0], rtol=1e-6)
    # Bool flags work the same way.
    y_bool = sac_lib.critic_target(
        jnp.array([1.0, 2.0]),
        jnp.array([False, True]),
        jnp.array([[3.0, 4.0], [5.0, 0.0]]),
        jnp.array([0.5, 0.7]),
        0.2,
        0.9,
    )
    np.testing.assert_allclose(y_bool, y)


def test_td_target_with_fixed_networks_terminal_vs_not():
    sac = make_sac(3, 2, SACConfig(hidden=32, discount=0.9, init_alpha=0.5))
    state = jax.jit(sac.init)(jax.random.key(0))
    # Target critic: zero output kernel (as initialized) and biases 3 and 5 -> min Q = 3 everywhere.
    target = jax.tree.map(jnp.array, state.target_critic_params)
    target["params"]["towers"]["out"]["bias"] = jnp.array([[3.0], [5.0]])
    state = state.replace(target_critic_params=target)
    terminal = jnp.array([0.0, 1.0, 0.0, 1.0])
    batch = _batch(jax.random.key(1), 4, 3, 2, terminal)
    key = jax.random.key(2)
    td_target = jax.jit(sac.td_target)
    y = td_target(state, batch, key)

    mean, log_std = jax.jit(sac.actor.apply)(state.actor_params, batch["next_obs"])
    _, log_prob = nets.sample_tanh_gaussian(key, mean, log_std)
    expected = batch["reward"] + 0.9 * (1.0 - terminal) * (3.0 - 0.5 * log_prob)
    np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(y[1::2], batch["reward"][1::2], rtol=0, atol=0)  # terminal: r only

    # With the zero-initialized critic, Q = 0 and the target is the entropy bonus alone.
    fresh = jax.jit(sac.init)(jax.random.key(0))
    y0 = td_target(fresh, batch, key)
    np.testing.assert_allclose(
        y0, batch["reward"] - 0.9 * (1.0 - terminal) * 0.5 * log_prob, rtol=1e-5, atol=1e-5
    )


def test_polyak_update_by_hand():
    t = {"a": jnp.array([1.0, 2.0]), "b": jnp.array(10.0)}
    o = {"a": jnp.array([3.0, -2.0]), "b": jnp.array(0.0)}
    out = sac_lib.polyak_update(t, o, 0.25)
    np.testing.assert_allclose(out["a"], [1.5, 1.0])
    np.testing.assert_allclose(out["b"], 7.5)


def test_update_polyak_step_counter_and_finite_metrics():
    sac = make_sac(3, 2, SACConfig(hidden=32, tau=0.1))
    s0 = jax.jit(sac.init)(jax.random.key(0))
    batch = _batch(jax.random.key(1), 16, 3, 2, jnp.zeros(16, bool))
    s1, metrics = jax.jit(sac.update)(s0, batch, jax.random.key(2))
    assert int(s1.step) == 1
    assert set(metrics) == {"critic_loss", "actor_loss", "alpha", "entropy", "q_mean"}
    assert all(bool(jnp.isfinite(v)) for v in metrics.values())
    np.testing.assert_allclose(metrics["alpha"], 0.1, rtol=1e-6)  # alpha used in this step
    expected = jax.tree.map(
        lambda t, o: 0.9 * t + 0.1 * o, s0.target_critic_params, s1.critic_params
    )
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7),
        s1.target_critic_params,
        expected,
    )
    # Every parameter group moved.
    for name in ("actor_params", "critic_params", "log_alpha"):
        moved = jax.tree.map(
            lambda a, b: bool(jnp.any(a != b)), getattr(s0, name), getattr(s1, name)
        )
        assert any(jax.tree.leaves(moved)), name


def test_act_shapes_bounds_and_deterministic():
    sac = make_sac(3, 2, SMALL)
    state = jax.jit(sac.init)(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (5, 3))
    a = sac.act(state.actor_params, obs, jax.random.key(2))
    assert a.shape == (5, 2) and bool(jnp.all(jnp.abs(a) <= 1))
    d1 = sac.act(state.actor_params, obs, jax.random.key(3), deterministic=True)
    d2 = jax.jit(sac.act)(state.actor_params, obs, jax.random.key(4), jnp.array(True))
    mean, _ = sac.actor.apply(state.actor_params, obs)
    np.testing.assert_allclose(d1, jnp.tanh(mean), rtol=1e-6)
    np.testing.assert_allclose(d2, d1, rtol=1e-6)


def test_config_validation_errors():
    with pytest.raises(ValueError, match="discount"):
        SACConfig(discount=1.5)
    with pytest.raises(ValueError, match="tau"):
        SACConfig(tau=0.0)
    with pytest.raises(ValueError, match="critic_lr"):
        SACConfig(critic_lr=-1e-3)
    with pytest.raises(ValueError, match="init_alpha"):
        SACConfig(init_alpha=0.0)
    with pytest.raises(ValueError, match="hidden"):
        SACConfig(hidden=0)
    with pytest.raises(ValueError, match="tau must be a number, got True"):
        SACConfig(tau=True)
    with pytest.raises(ValueError, match="target_entropy must be a number, got 'x'"):
        SACConfig(target_entropy="x")
    with pytest.raises(ValueError, match="matmul_dtype"):
        SACConfig(matmul_dtype=jnp.float16)
    with pytest.raises(ValueError, match="action_dim"):
        make_sac(3, 0)
    assert make_sac(3, 6, SMALL).target_entropy == -6.0
    assert make_sac(3, 6, SACConfig(hidden=32, target_entropy=-1.0)).target_entropy == -1.0
    with pytest.raises(ValueError, match="reward"):
        sac = make_sac(3, 2, SMALL)
        bad = _batch(jax.random.key(0), 4, 3, 2, jnp.zeros(4))
        bad["reward"] = bad["reward"][:, None]
        jax.eval_shape(
            sac.update, jax.eval_shape(sac.init, jax.random.key(0)), bad, jax.random.key(1)
        )


def _bandit_replay(n: int) -> replay.ReplayState:
    """1-D contextual bandit: obs ~ U(-1, 1), uniform random actions, r = -(a - 0.5 obs)^2."""
    k1, k2, k3 = jax.random.split(jax.random.key(42), 3)
    obs = jax.random.uniform(k1, (n, 1), minval=-1, maxval=1)
    action = jax.random.uniform(k2, (n, 1), minval=-1, maxval=1)
    batch = {
        "obs": obs,
        "action": action,
        "reward": -jnp.square(action[:, 0] - 0.5 * obs[:, 0]),
        "next_obs": jax.random.uniform(k3, (n, 1), minval=-1, maxval=1),
        "terminal": jnp.zeros((n,), jnp.bool_),
    }
    state = replay.init(jax.tree.map(lambda x: x[0], batch), n)
    return replay.add(state, batch)


@pytest.mark.parametrize("matmul_dtype", [None, jnp.bfloat16])
def test_learns_1d_continuous_control(matmul_dtype):
    config = SACConfig(discount=0.0, hidden=64, matmul_dtype=matmul_dtype)
    sac = make_sac(1, 1, config)
    state = jax.jit(sac.init)(jax.random.key(0))
    buffer = _bandit_replay(4096)
    multi = jax.jit(
        functools.partial(scan_updates, sac.update), static_argnames=("num_updates", "batch_size")
    )
    key = jax.random.key(1)
    for _ in range(4):
        key, k = jax.random.split(key)
        state, metrics = multi(state, buffer, k, num_updates=100, batch_size=128)
        assert all(bool(jnp.isfinite(v)) for v in metrics.values()), metrics
    assert int(state.step) == 400
    obs = jnp.linspace(-1, 1, 21)[:, None]
    action = sac.act(state.actor_params, obs, jax.random.key(0), deterministic=True)
    err = np.abs(np.asarray(action[:, 0]) - 0.5 * np.asarray(obs[:, 0]))
    assert err.max() < 0.1, err
