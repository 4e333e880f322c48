"""Tests for hsdjax.agents.hsd3: the HSD-3 high level's loss math by hand, per-dimension log-prob
normalization, masking, acting, and a few jitted updates on random batches."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import replay
from hsdjax.agents import hsd3
from hsdjax.agents.hsd3 import HSD3Batch, HSD3Config
from hsdjax.goal_spaces import walker_goal_space
from hsdjax.train.offpolicy import scan_updates

OBS = 5
B = 8
SMALL = HSD3Config(hidden=16)


def _batch(key: jax.Array, b: int = B, n_subsets: int = 31, goal_dim: int = 7) -> HSD3Batch:
    ks = jax.random.split(key, 7)
    return HSD3Batch(
        obs=jax.random.normal(ks[0], (b, OBS)),
        action_subset=jax.random.randint(ks[1], (b,), 0, n_subsets),
        action_goal=jax.random.uniform(ks[2], (b, goal_dim), minval=-1, maxval=1),
        reward=jax.random.normal(ks[3], (b,)),
        discount=0.99 ** (1 + jax.random.randint(ks[4], (b,), 0, 5)).astype(jnp.float32),
        terminal=(jnp.arange(b) % 4 == 3).astype(jnp.float32),
        next_obs=jax.random.normal(ks[5], (b, OBS)),
        time=jax.random.randint(ks[6], (b,), 0, 5),
    )


@pytest.fixture(scope="module")
def agent():
    return hsd3.make_hsd3(OBS, walker_goal_space(), SMALL)


@pytest.fixture(scope="module")
def state(agent):
    return jax.jit(agent.init)(jax.random.key(0))


@pytest.fixture(scope="module")
def update(agent):
    return jax.jit(agent.update)


# ------------------------------------------------------------------------------------------------
# The loss math on a hand-computed case: two goal spaces


def _entropy(p):
    return -sum(x * math.log(x) for x in p)


# Row 0 (not terminal): p = (1/4, 3/4); row 1 (terminal): p = (1/2, 1/2).
LOGITS = np.array([[0.0, math.log(3.0)], [0.7, 0.7]], np.float32)
Q = np.array([[[1.0, 2.0], [4.0, -1.0]], [[0.5, 3.0], [5.0, -2.0]]], np.float32)  # (K, B, N)
LOG_PROB_C = np.array([[-0.2, 0.4], [1.0, -1.5]], np.float32)
ALPHA_C = np.array([0.5, 2.0], np.float32)
ALPHA_D = 0.3


def _value_by_hand():
    # min over critics: row 0 -> (0.5, 2.0), row 1 -> (4.0, -2.0).
    v0 = 0.25 * (0.5 - 0.5 * -0.2) + 0.75 * (2.0 - 2.0 * 0.4)
    v0 += ALPHA_D * (_entropy([0.25, 0.75]) - math.log(2.0))
    v1 = 0.5 * (4.0 - 0.5 * 1.0) + 0.5 * (-2.0 - 2.0 * -1.5)
    v1 += ALPHA_D * (_entropy([0.5, 0.5]) - math.log(2.0))  # uniform: the entropy term is 0
    return v0, v1


def test_critic_target_by_hand():
    v0, v1 = _value_by_hand()
    np.testing.assert_allclose(v0, 0.15 + 0.9 - 0.3 * 0.130812, atol=1e-5)  # spelled out
    value = hsd3.soft_value(LOGITS, Q, LOG_PROB_C, ALPHA_C, ALPHA_D)
    np.testing.assert_allclose(value, [v0, v1], rtol=1e-5)
    y = hsd3.critic_target(
        reward=jnp.array([1.0, 2.0]),
        discount=jnp.array([0.9, 0.8]),
        terminal=jnp.array([0.0, 1.0]),
        next_logits=LOGITS,
        next_q=Q,
        next_log_prob_c=LOG_PROB_C,
        alpha_c=ALPHA_C,
        alpha_d=ALPHA_D,
    )
    np.testing.assert_allclose(y, [1.0 + 0.9 * v0, 2.0], rtol=1e-5)
    # Same row non-terminal: bootstraps with its own discount.
    y = hsd3.critic_target(
        jnp.array([1.0, 2.0]), jnp.array([0.9, 0.8]), jnp.array([False, False]),
        LOGITS, Q, LOG_PROB_C, ALPHA_C, ALPHA_D,
    )  # fmt: skip
    np.testing.assert_allclose(y, [1.0 + 0.9 * v0, 2.0 + 0.8 * v1], rtol=1e-5)


def test_actor_loss_by_hand_and_constant_temperatures():
    l0 = 0.25 * (0.5 * -0.2 - 0.5) + 0.75 * (2.0 * 0.4 - 2.0)
    l0 -= ALPHA_D * (_entropy([0.25, 0.75]) - math.log(2.0))
    l1 = 0.5 * (0.5 * 1.0 - 4.0) + 0.5 * (2.0 * -1.5 + 2.0)
    loss = hsd3.actor_loss(LOGITS, Q, LOG_PROB_C, ALPHA_C, ALPHA_D)
    np.testing.assert_allclose(loss, (l0 + l1) / 2, rtol=1e-5)
    # Temperatures are constants in the actor loss; log-probs and logits get gradients.
    g_ac, g_ad, g_lp = jax.grad(hsd3.actor_loss, argnums=(3, 4, 2))(
        jnp.asarray(LOGITS), Q, jnp.asarray(LOG_PROB_C), jnp.asarray(ALPHA_C), ALPHA_D
    )
    np.testing.assert_array_equal(g_ac, 0.0)
    assert float(g_ad) == 0.0
    # d loss / d lp[b, F] = p[b, F] alpha_c[F] / B
    np.testing.assert_allclose(
        g_lp, [[0.25 * 0.5 / 2, 0.75 * 2.0 / 2], [0.5 * 0.5 / 2, 0.5 * 2.0 / 2]], rtol=1e-5
    )


def test_temperature_losses_by_hand_and_direction():
    probs = np.array([[0.25, 0.75], [0.5, 0.5]], np.float32)
    log_alpha_c = np.log(ALPHA_C)
    # target_c = -1: row 0 -> 0.25*0.5*(-1.2) + 0.75*2*(-0.6); row 1 -> 0.5*0.5*0 + 0.5*2*(-2.5)
    expected = -((0.25 * 0.5 * -1.2 + 0.75 * 2.0 * -0.6) + (0.0 + 0.5 * 2.0 * -2.5)) / 2
    loss = hsd3.alpha_c_loss(log_alpha_c, probs, LOG_PROB_C, -1.0)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)

    # Per-dim entropy above the target (lp + target < 0 for both heads) -> alpha_c decreases,
    # i.e. the gradient w.r.t. log alpha_c is positive; below the target it increases.
    high_entropy = np.array([[-0.5, -0.5]], np.float32)  # -lp = 0.5 > target -1
    grad = jax.grad(hsd3.alpha_c_loss)(jnp.zeros(2), np.ones((1, 2)) / 2, high_entropy, -1.0)
    assert bool(jnp.all(grad > 0))
    grad = jax.grad(hsd3.alpha_c_loss)(jnp.zeros(2), np.ones((1, 2)) / 2, high_entropy, 2.0)
    assert bool(jnp.all(grad < 0))  # target +2 per dim is above the entropy 0.5

    entropy = jnp.array([0.6, 0.4])
    np.testing.assert_allclose(
        hsd3.alpha_d_loss(jnp.log(ALPHA_D), entropy, 0.3), ALPHA_D * (0.5 - 0.3), rtol=1e-6
    )
    assert float(jax.grad(hsd3.alpha_d_loss)(0.0, entropy, 0.3)) > 0  # H above target: decrease
    assert float(jax.grad(hsd3.alpha_d_loss)(0.0, entropy, 0.7)) < 0  # H below target: increase


# ------------------------------------------------------------------------------------------------
# Per-dimension normalization and masking of the subgoal log-prob


def _tanh_gaussian_log_density(a, mean, log_std):
    """Independent numpy density of a = tanh(u), u ~ N(mean, exp(log_std)^2), per dimension."""
    a = np.asarray(a, np.float64)
    u = np.arctanh(a)
    std = np.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    return gauss - np.log1p(-(a**2))


MASKS = np.array([[1.0, 0.0, 1.0, 1.0], [0.0, 1.0, 0.0, 0.0]], np.float32)  # |F| = 3 and 1
MEAN = np.array([[[0.3, -0.2, 0.1, -0.4], [0.2, 0.5, -0.1, 0.0]]], np.float32)  # (1, N, n)
LOG_STD = np.array([[[-1.0, -0.5, -1.2, -0.8], [-0.9, -1.1, 0.0, -0.3]]], np.float32)


def test_log_prob_is_mean_over_active_dims():
    goal, lp = hsd3.sample_subgoals(jax.random.key(3), MEAN, LOG_STD, MASKS)
    assert goal.shape == (1, 2, 4) and lp.shape == (1, 2)
    goal = np.asarray(goal)
    per_dim = _tanh_gaussian_log_density(goal, MEAN, LOG_STD)
    head0 = [per_dim[0, 0, i] for i in (0, 2, 3)]
    np.testing.assert_allclose(lp[0, 0], sum(head0) / 3, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(lp[0, 1], per_dim[0, 1, 1], rtol=1e-4, atol=1e-5)
    # The pure helper: sum over active dims / |F|.
    values = np.arange(8, dtype=np.float32).reshape(1, 2, 4)
    np.testing.assert_allclose(
        hsd3.masked_mean_log_prob(values, MASKS), [[(0 + 2 + 3) / 3, 5.0]], rtol=1e-6
    )


def test_masked_coordinates_are_zero_and_do_not_affect_log_prob():
    key = jax.random.key(4)
    goal, lp = hsd3.sample_subgoals(key, MEAN, LOG_STD, MASKS)
    inactive = MASKS[None] == 0
    wild_mean = np.where(inactive, 1e4, MEAN).astype(np.float32)
    wild_log_std = np.where(inactive, 40.0, LOG_STD).astype(np.float32)
    goal2, lp2 = hsd3.sample_subgoals(key, wild_mean, wild_log_std, MASKS)
    nan_mean = np.where(inactive, np.nan, MEAN).astype(np.float32)
    goal3, lp3 = hsd3.sample_subgoals(key, nan_mean, LOG_STD, MASKS)
    for g, logp in ((goal, lp), (goal2, lp2), (goal3, lp3)):
        assert np.all(np.asarray(g)[inactive] == 0.0)
        assert bool(jnp.all(jnp.isfinite(logp)))
        np.testing.assert_array_equal(logp, lp)
        np.testing.assert_array_equal(np.asarray(g)[~inactive], np.asarray(goal)[~inactive])


def test_critic_action_input_puts_goal_in_its_own_channel():
    onehot = jnp.array([[0.0, 1.0, 0.0]])
    goal = jnp.array([[0.5, -0.25]])
    x = hsd3.critic_action_input(onehot, goal, jnp.array([3]))
    np.testing.assert_array_equal(x, [[0, 0, 0.5, -0.25, 0, 0, 0, 1, 0, 3]])


def _critic_by_numpy(params, obs, onehot, goal, time, channels):
    """The D2RL twin critic in float64 numpy on the explicit concatenated input."""
    if channels:
        action = np.concatenate([(onehot[:, None] * goal[None, :]).ravel(), onehot, [time]])
    else:
        action = np.concatenate([goal, onehot, [time]])
    x = np.concatenate([obs, action])
    tower = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"]["twin"]["towers"])
    out = []
    for k in range(2):
        layers = [tower["trunk"][f"dense_{i}"] for i in range(4)]
        h = np.maximum(x @ layers[0]["kernel"][k] + layers[0]["bias"][k], 0)
        for layer in layers[1:]:
            h = np.maximum(np.concatenate([h, x]) @ layer["kernel"][k] + layer["bias"][k], 0)
        out.append(h @ tower["out"]["kernel"][k][:, 0] + tower["out"]["bias"][k][0])
    return np.array(out)


def _perturbed_critic_params(critic, key, n_subsets: int, goal_dim: int):
    """The critic's initial parameters, every one perturbed (the output layer starts at 0) so
    each one shows in Q."""
    k_init, k_noise = jax.random.split(key)
    params = critic.init(
        k_init, jnp.zeros((1, OBS)), jnp.zeros((1, n_subsets)), jnp.zeros((1, goal_dim)),
        jnp.zeros((1,)),
    )  # fmt: skip
    leaves, tree = jax.tree.flatten(params)
    noise = jax.random.split(k_noise, len(leaves))
    return jax.tree.unflatten(
        tree, [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, noise, strict=True)]
    )


@pytest.mark.parametrize("channels", [True, False])
def test_all_subsets_q_is_the_critic_on_every_goal_space(channels):
    n_subsets, goal_dim, b = 4, 3, 3
    critic = hsd3.SubsetGoalCritic(8, channels=channels)
    ks = jax.random.split(jax.random.key(3), 5)
    params = _perturbed_critic_params(critic, ks[0], n_subsets, goal_dim)
    obs = np.asarray(jax.random.normal(ks[2], (b, OBS)))
    goals = np.asarray(jax.random.uniform(ks[3], (b, n_subsets, goal_dim), minval=-1, maxval=1))
    time = np.asarray(jax.random.randint(ks[4], (b, n_subsets), 0, 5), np.float32)
    q = np.asarray(hsd3.all_subsets_q(critic, params, obs, goals, time))
    assert q.shape == (2, b, n_subsets)
    eye = np.eye(n_subsets)
    for i in range(b):
        for f in range(n_subsets):
            expected = _critic_by_numpy(params, obs[i], eye[f], goals[i, f], time[i, f], channels)
            np.testing.assert_allclose(q[:, i, f], expected, rtol=1e-5, atol=1e-5)

    # The actor loss differentiates Q w.r.t. the goals: same gradient as the module itself.
    def direct(g):
        onehots = jnp.broadcast_to(jnp.eye(n_subsets), (b, n_subsets, n_subsets))
        return jnp.sum(critic.apply(params, obs[:, None], onehots, g, time) ** 2)

    def factorized(g):
        return jnp.sum(hsd3.all_subsets_q(critic, params, obs, g, time) ** 2)

    np.testing.assert_allclose(
        jax.grad(factorized)(goals), jax.grad(direct)(goals), rtol=1e-4, atol=1e-5
    )


def test_bfloat16_all_subsets_q_matches_the_float32_numbers():
    n_subsets, goal_dim, b = 5, 3, 4
    f32 = hsd3.SubsetGoalCritic(16)
    bf16 = hsd3.SubsetGoalCritic(16, matmul_dtype=jnp.bfloat16)
    ks = jax.random.split(jax.random.key(4), 5)
    params = _perturbed_critic_params(f32, ks[0], n_subsets, goal_dim)
    obs = jax.random.normal(ks[2], (b, OBS))
    goals = jax.random.uniform(ks[3], (b, n_subsets, goal_dim), minval=-1, maxval=1)
    time = jnp.zeros((b, n_subsets))
    exact = np.asarray(hsd3.all_subsets_q(f32, params, obs, goals, time))
    rounded = hsd3.all_subsets_q(bf16, params, obs, goals, time)
    assert rounded.dtype == jnp.float32
    # Every matmul rounds its inputs to bfloat16 (8 bits of mantissa): close to float32, not equal.
    scale = np.abs(exact).max()
    np.testing.assert_allclose(np.asarray(rounded), exact, atol=0.05 * scale)
    assert np.abs(np.asarray(rounded) - exact).max() > 0


# ------------------------------------------------------------------------------------------------
# The agent


def _constant_target(state):
    """Target critic: zero output kernel (as initialized) and biases 3 and 5 -> min Q = 3."""
    target = jax.tree.map(jnp.array, state.target_critic_params)
    target["params"]["twin"]["towers"]["out"]["bias"] = jnp.array([[3.0], [5.0]])
    return target


def _td_case(agent, state, target, **fields):
    """The TD target y of a fixed batch and key, with `target` as the target critic, alpha_c =
    linspace(0.5, 1.5) over the goal spaces and alpha_d = 0.7 (other state `fields` too)."""
    alpha_c = np.linspace(0.5, 1.5, agent.num_subsets).astype(np.float32)
    s = state.replace(target_critic_params=target, log_alpha_c=jnp.log(alpha_c),
                      log_alpha_d=jnp.log(0.7), **fields)  # fmt: skip
    batch, key = _batch(jax.random.key(1)), jax.random.key(2)
    return s, batch, key, np.asarray(jax.jit(agent.td_target)(s, batch, key)), alpha_c


def test_td_target_with_fixed_critic(agent, state):
    s, batch, key, y, alpha_c = _td_case(agent, state, _constant_target(state))  # min Q = 3

    @jax.jit
    def policy_outputs(params, obs):
        mean, log_std = agent.subgoal_policy.apply(params["subgoal"], obs)
        _, lp = hsd3.sample_subgoals(key, mean, log_std, agent.masks)
        return agent.task_policy.apply(params["task"], obs), lp

    logits, lp = policy_outputs(s.policy_params, batch.next_obs)
    logits = np.asarray(logits, np.float64)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    entropy = -np.sum(p * np.log(p), axis=-1)
    value = np.sum(p * (3.0 - alpha_c * np.asarray(lp)), axis=-1)
    value += 0.7 * (entropy - math.log(31))
    not_done = 1.0 - np.asarray(batch.terminal)
    expected = np.asarray(batch.reward) + np.asarray(batch.discount) * not_done * value
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(y[3::4], np.asarray(batch.reward)[3::4])  # terminal: r only


def test_td_target_queries_the_target_critic_at_s_prime_and_time_zero(agent, state):
    # With every target-critic parameter perturbed (so that obs, goal space, goal and time all
    # show in Q), y uses min_k Q_k(s', F, g'^F, time 0) of the float64 numpy critic for every F:
    # the next observation, not the current one, and the option's time reset to 0 (reference
    # 5.1), not the batch's.
    target = _perturbed_critic_params(agent.critic, jax.random.key(5), agent.num_subsets, 7)
    s, batch, key, y, alpha_c = _td_case(agent, state, target)

    mean, log_std = agent.subgoal_policy.apply(s.policy_params["subgoal"], batch.next_obs)
    goals, lp = (np.asarray(x, np.float64) for x in hsd3.sample_subgoals(key, mean, log_std,
                                                                          agent.masks))  # fmt: skip
    logits = np.asarray(agent.task_policy.apply(s.policy_params["task"], batch.next_obs))
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    next_obs, eye = np.asarray(batch.next_obs, np.float64), np.eye(agent.num_subsets)
    q = np.array([[_critic_by_numpy(target, next_obs[i], eye[f], goals[i, f], 0.0,
                                    agent.critic.channels).min()
                   for f in range(agent.num_subsets)] for i in range(B)])  # fmt: skip
    value = np.sum(p * (q - alpha_c * lp), axis=-1)
    value += 0.7 * (-np.sum(p * np.log(p), axis=-1) - math.log(agent.num_subsets))
    not_done = 1.0 - np.asarray(batch.terminal)
    expected = np.asarray(batch.reward) + np.asarray(batch.discount) * not_done * value
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-4)
    # The current observation, or the batch's time, would give other values (the check can tell).
    i = int(np.argmax(np.asarray(batch.time)))
    assert batch.time[i] > 0
    obs, time = np.asarray(batch.obs[i], np.float64), float(batch.time[i])
    for o, t in ((obs, 0.0), (next_obs[i], time)):
        other = _critic_by_numpy(target, o, eye[0], goals[i, 0], t, agent.critic.channels).min()
        assert abs(other - q[i, 0]) > 1e-3, (t, other, q[i, 0])


def test_bandit_bootstraps_and_trains_its_own_goal_space(agent, state, update):
    # HSD-Bandit (uniform F): the published hsdb agent's target is r + disc (1 - term)
    # (min Q(s', F, g'^F) - alpha_c[F] lp_F) with the transition's own F, not an average over F.
    s, batch, key, y, alpha_c = _td_case(agent, state, _constant_target(state),
                                         uniform=jnp.ones((), jnp.float32))  # fmt: skip
    mean, log_std = agent.subgoal_policy.apply(s.policy_params["subgoal"], batch.next_obs)
    _, lp = hsd3.sample_subgoals(key, mean, log_std, agent.masks)
    f = np.asarray(batch.action_subset)
    assert len(set(f.tolist())) > 3  # the rows have different goal spaces
    own = np.take_along_axis(np.asarray(lp), f[:, None], axis=1)[:, 0]
    value = 3.0 - alpha_c[f] * own
    expected = (
        np.asarray(batch.reward)
        + np.asarray(batch.discount) * (1.0 - np.asarray(batch.terminal)) * value
    )
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-4)
    # The update trains only the batch's goal spaces' temperatures; pi_f and alpha_d stay.
    s2, metrics = update(s, batch, jax.random.key(3))
    moved = np.asarray(s2.log_alpha_c != s.log_alpha_c)
    np.testing.assert_array_equal(moved, np.isin(np.arange(agent.num_subsets), f))
    assert float(s2.log_alpha_d) == float(s.log_alpha_d)
    jax.tree.map(np.testing.assert_array_equal, s2.policy_params["task"], s.policy_params["task"])
    assert float(metrics["entropy_d"]) == 0.0  # one goal space per transition in the losses


def test_updates_are_finite_move_params_and_temperatures(agent, state, update):
    s = state
    key = jax.random.key(10)
    for _ in range(3):
        key, k_batch, k_update = jax.random.split(key, 3)
        prev = s
        s, metrics = update(s, _batch(k_batch), k_update)
        assert all(bool(jnp.isfinite(v)) for v in metrics.values()), metrics
    assert int(s.step) == 3
    for name in ("policy_params", "critic_params", "target_critic_params"):
        moved = jax.tree.map(
            lambda a, b: bool(jnp.any(a != b)), getattr(state, name), getattr(s, name)
        )
        assert all(jax.tree.leaves(moved)), name
    # Polyak on the last step: target = 0.995 target + 0.005 online.
    jax.tree.map(
        lambda t, p, o: np.testing.assert_allclose(t, 0.995 * p + 0.005 * o, rtol=1e-5, atol=1e-7),
        s.target_critic_params,
        prev.target_critic_params,
        s.critic_params,
    )
    # Fresh policies are far more random than the targets (0.5 log 31 and -1 per dim), so both
    # temperatures decrease from 1.
    assert float(metrics["entropy_d"]) > agent.target_entropy_d
    assert float(metrics["entropy_c"]) > agent.target_entropy_c
    assert float(s.log_alpha_d) < 0.0
    assert bool(jnp.all(s.log_alpha_c < 0.0))


def test_scan_update_matches_sequential_updates_and_scan_updates(agent, state, update):
    batches = [_batch(jax.random.key(20 + i)) for i in range(2)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *batches)
    key = jax.random.key(30)
    scanned, metrics = jax.jit(agent.scan_update)(state, stacked, key)
    s = state
    for b, k in zip(batches, jax.random.split(key, 2), strict=True):
        s, _ = update(s, b, k)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
        scanned.policy_params,
        s.policy_params,
    )
    assert int(scanned.step) == 2 and all(bool(jnp.isfinite(v)) for v in metrics.values())

    # offpolicy.scan_updates: each step draws its own uniform replay batch (the key's first half)
    # and updates on it (the second half); the state carries over and the metrics are averaged.
    data = jax.tree.map(lambda *x: jnp.concatenate(x), *batches)
    buffer = replay.add(replay.init(jax.tree.map(lambda x: x[0], data), 64), data)
    multi = jax.jit(
        functools.partial(scan_updates, agent.update), static_argnames=("num_updates", "batch_size")
    )
    out, metrics = multi(state, buffer, key, num_updates=2, batch_size=B)
    s, steps = state, []
    for k in jax.random.split(key, 2):
        k_sample, k_update = jax.random.split(k)
        s, m = update(s, replay.sample(buffer, k_sample, B), k_update)
        steps.append(m)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
        (out.policy_params, out.critic_params, out.log_alpha_c),
        (s.policy_params, s.critic_params, s.log_alpha_c),
    )
    assert int(out.step) == 2 and set(metrics) == set(steps[0])
    for name, value in metrics.items():
        np.testing.assert_allclose(value, (steps[0][name] + steps[1][name]) / 2, rtol=1e-4,
                                   atol=1e-6, err_msg=name)  # fmt: skip


def test_act_deterministic_and_sampled(agent, state):
    obs = jax.random.normal(jax.random.key(5), (6, OBS))
    params = state.policy_params
    act = jax.jit(agent.act)
    subset, goal = act(params, obs, jax.random.key(6), jnp.array(True))
    logits, (mean, _) = jax.jit(
        lambda p, o: (
            agent.task_policy.apply(p["task"], o),
            agent.subgoal_policy.apply(p["subgoal"], o),
        )
    )(params, obs)
    np.testing.assert_array_equal(subset, np.argmax(np.asarray(logits), axis=-1))
    assert subset.dtype == jnp.int32
    masks = np.asarray(agent.masks)[np.asarray(subset)]
    head = np.tanh(np.asarray(mean)[np.arange(6), np.asarray(subset)])
    np.testing.assert_allclose(goal, head * masks, rtol=1e-6, atol=1e-7)
    # Single observations work too.
    s1, g1 = jax.eval_shape(agent.act, params, obs[0], jax.random.key(7), True)
    assert s1.shape == () and g1.shape == (7,)

    subset, goal = act(params, obs, jax.random.key(8), jnp.array(False))
    masks = np.asarray(agent.masks)[np.asarray(subset)]
    assert np.all((0 <= np.asarray(subset)) & (np.asarray(subset) < 31))
    assert np.all(np.asarray(goal)[masks == 0] == 0) and np.all(np.abs(goal) <= 1)


def test_random_action(agent):
    subset, goal = agent.random_action(jax.random.key(0), (200,))
    assert subset.shape == (200,) and subset.dtype == jnp.int32 and goal.shape == (200, 7)
    masks = np.asarray(agent.masks)[np.asarray(subset)]
    assert np.all(np.asarray(goal)[masks == 0] == 0) and np.all(np.abs(goal) <= 1)
    assert len(np.unique(np.asarray(subset))) > 20


def test_config_and_batch_validation(agent, state):
    for kwargs, match in (
        ({"discount": 1.5}, "discount"),
        ({"tau": 0.0}, "tau"),
        ({"critic_lr": -1e-4}, "critic_lr"),
        ({"task_lr": float("nan")}, "task_lr"),
        ({"init_alpha_c": 0.0}, "init_alpha_c"),
        ({"target_entropy_factor_d": 1.5}, "target_entropy_factor_d"),
        ({"target_entropy_factor_c": float("inf")}, "target_entropy_factor_c"),
        ({"hidden": 0}, "hidden"),
        ({"matmul_dtype": jnp.float16}, "matmul_dtype"),
        ({"tau": True}, "tau must be a number, got True"),  # True == 1 would pass (0, 1]
        ({"alpha_lr": "1e-4"}, "alpha_lr must be a number, got '1e-4'"),
    ):
        with pytest.raises(ValueError, match=match):
            HSD3Config(**kwargs)
    with pytest.raises(ValueError, match="obs_size"):
        hsd3.make_hsd3(0, walker_goal_space())
    default = HSD3Config()
    assert (default.hidden, default.tau, default.critic_lr, default.task_lr) == (
        256,
        0.005,
        1e-4,
        3e-4,
    )
    np.testing.assert_allclose(agent.target_entropy_d, 0.5 * math.log(31))
    assert agent.target_entropy_c == -1.0
    batch = _batch(jax.random.key(0))
    bad = {k: getattr(batch, k) for k in hsd3.BATCH_KEYS}
    bad["reward"] = bad["reward"][:, None]
    with pytest.raises(ValueError, match="reward"):
        jax.eval_shape(agent.update, state, bad, jax.random.key(1))
    del bad["time"]
    with pytest.raises(ValueError, match="time"):
        hsd3.as_batch(bad)


# ------------------------------------------------------------------------------------------------
# SD (one allowed goal space) and HSD-Bandit (uniform choice, plain critic) on the same agent


def test_soft_value_with_one_allowed_goal_space_is_plain_sac():
    # Goal space 1 only (p = (0, 1)): V = min_k Q[1] - alpha_c[1] lp_1, with no alpha_d term,
    # and a disallowed Q of any size (here 1e6) never enters.
    logits = np.array([[hsd3.DISALLOWED_LOGIT, 0.0]] * 2, np.float32)
    q = Q.copy()
    q[:, :, 0] = 1e6
    v = hsd3.soft_value(logits, q, LOG_PROB_C, ALPHA_C, ALPHA_D, log_num_choices=0.0)
    np.testing.assert_allclose(v, [2.0 - 2.0 * 0.4, -2.0 - 2.0 * -1.5], rtol=1e-6)


def test_sd_update_leaves_pi_f_and_alpha_d_alone(agent, update):
    allowed = jax.nn.one_hot(30, 31)  # the full goal space (the last subset)
    s0 = jax.jit(agent.init)(jax.random.key(1), allowed)
    s, metrics = update(s0, _batch(jax.random.key(2)), jax.random.key(3))
    assert all(bool(jnp.isfinite(v)) for v in metrics.values()), metrics
    assert float(metrics["entropy_d"]) == pytest.approx(0.0, abs=1e-6)
    assert float(s.log_alpha_d) == float(s0.log_alpha_d)  # target 0 log 1 = H: no gradient
    jax.tree.map(np.testing.assert_array_equal, s.policy_params["task"], s0.policy_params["task"])
    moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), s.policy_params["subgoal"],
                         s0.policy_params["subgoal"])  # fmt: skip
    assert any(jax.tree.leaves(moved))
    obs = jax.random.normal(jax.random.key(4), (64, OBS))
    for deterministic in (True, False):
        subset, _ = agent.act(s.policy_params, obs, jax.random.key(5), deterministic, allowed)
        assert np.all(np.asarray(subset) == 30)
    subset, goal = agent.random_action(jax.random.key(6), (64,), allowed)
    assert np.all(np.asarray(subset) == 30) and np.all(np.asarray(goal) != 0)


def test_uniform_task_choice_and_plain_critic():
    config = HSD3Config(hidden=16, task_choice="uniform", critic_input="plain")
    bandit = hsd3.make_hsd3(OBS, walker_goal_space(), config)
    allowed = jnp.zeros(31).at[jnp.array([0, 4, 9])].set(1.0)
    s0 = bandit.init(jax.random.key(0), allowed)
    # Plain critic input: goal (7) + one-hot (31) + time (1) = 39 inputs, no 31 x 7 channels.
    # (Twin kernels are stacked: (2, inputs, hidden).)
    inputs = {x.shape[1] for x in jax.tree.leaves(s0.critic_params) if x.ndim == 3}
    assert OBS + 39 in inputs and OBS + 31 * 7 + 32 not in inputs
    obs = jax.random.normal(jax.random.key(1), (300, OBS))
    logits = bandit.task_logits(s0.policy_params, obs, allowed)
    probs = np.asarray(jax.nn.softmax(logits, axis=-1))
    np.testing.assert_allclose(probs[:, [0, 4, 9]], 1 / 3, rtol=1e-6)
    subset, _ = bandit.act(s0.policy_params, obs, jax.random.key(2), False, allowed)
    assert set(np.unique(np.asarray(subset))) == {0, 4, 9}
    batch = _batch(jax.random.key(3))
    batch = batch.replace(action_subset=jnp.array([0, 4, 9])[batch.action_subset % 3])
    s, metrics = jax.jit(bandit.update)(s0, batch, jax.random.key(4))
    assert float(s.log_alpha_d) == float(s0.log_alpha_d)
    assert all(bool(jnp.isfinite(v)) for v in metrics.values())
    with pytest.raises(ValueError, match="task_choice='greedy'"):
        HSD3Config(task_choice="greedy")
    with pytest.raises(ValueError, match="allowed must have shape"):
        bandit.init(jax.random.key(0), jnp.ones(5))
