"""The pre-training environment (appendix C, reference section 1) on hand-made transitions.

Expected values are computed here with numpy from the reference's feature ranges and goal-space
groups, typed in by hand; they are never read back from the library. To keep compiles few, each
robot has one jitted, vmapped `reset` and `step` over a fixed batch of B environments (module
cache); each test edits the rows of a batch and takes one or a few steps.
"""

import functools
import itertools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hsdjax.envs as envs
from hsdjax.envs.core import maybe_refresh_initial_states, refresh_initial_states

B = 8
ROBOTS = pytest.mark.parametrize("name", ["walker", "humanoid"])

# Appendix B, as published: raw feature ranges in task_map order, and the 5 primitive groups.
LOW = {
    "walker": [0.95, -3.0, -1.3, -0.72, -1.3, -0.72, -1.3],
    "humanoid": [-3.0, 0.95, -1.57, -1.57, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0],
}
HIGH = {
    "walker": [1.5, 3.0, 1.3, 0.99, 0.0, 0.99, 0.0],
    "humanoid": [3.0, 1.5, 1.57, 1.57, 1.0, 1.0, 0.2, 1.0, 1.0, 0.2],
}
PRIMITIVES = {
    "walker": [[0], [1], [2], [3, 4], [5, 6]],  # height, x, pitch, left foot, right foot
    "humanoid": [[0, 2], [1, 2], [2, 3], [2, 4, 5, 6], [2, 7, 8, 9]],  # yaw in every group
}
X = {"walker": 1, "humanoid": 0}  # the delta feature (torso x)
YAW = {"walker": None, "humanoid": 2}  # the twist feature
SIZES = {  # proprio, extra, goal features, action
    "walker": (59, 14, 7, 6),
    "humanoid": (149, 20, 10, 21),
}
CTRL_COST = {"walker": 0.001, "humanoid": 0.0}  # published (Table 3: Walker 0.01)
RESAMPLE = {"walker": 0.0, "humanoid": 0.01}  # Table 3
HORIZON, THRESHOLD, RESET_INTERVAL = 72, 0.1, 100


def lo_hi(name):
    return np.asarray(LOW[name]), np.asarray(HIGH[name])


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def all_masks(name):
    """The 31 unions of primitive groups as 0/1 masks."""
    n = len(LOW[name])
    out = []
    for r in range(1, 6):
        for combo in itertools.combinations(PRIMITIVES[name], r):
            m = np.zeros(n)
            m[sorted({i for p in combo for i in p})] = 1
            out.append(m)
    return np.array(out)


def raw_diff(name, s, target):
    diff = np.asarray(target, np.float64) - np.asarray(s, np.float64)
    if YAW[name] is not None:
        diff[..., YAW[name]] = wrap(diff[..., YAW[name]])
    return diff


def distance(name, s, target, mask):
    """Normalized L2 distance over the mask, independent of the library."""
    lo, hi = lo_hi(name)
    d = raw_diff(name, s, target) * 2 / (hi - lo)
    return np.sqrt(np.sum(np.asarray(mask) * d * d, axis=-1))


def relative_goal(name, s, target, mask):
    return np.asarray(mask) * raw_diff(name, s, target)


def subset_index(env, mask):
    rows = np.flatnonzero(np.all(np.asarray(env.goal_space.subsets) == mask, axis=1))
    assert rows.size == 1, mask
    return int(rows[0])


def row(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def np_(x):
    return np.asarray(x, np.float64)


@functools.cache
def compiled(name, **overrides):
    env = envs.make(name, "pretrain", **overrides)
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


@functools.cache
def base_states(name):
    _, reset, _ = compiled(name)
    return reset(jax.random.split(jax.random.key(0), B))


def edit(state, *, qpos=None, qvel=None, target=None, mask=None, steps=None, count=None):
    """Replace (batched) fields of a state; the mask also sets the goal's subset index."""
    env = compiled(state_robot(state))[0]
    goal = state.task
    if mask is not None:
        subset = [subset_index(env, m) for m in np.asarray(mask)]
        goal = goal.replace(mask=jnp.asarray(mask, jnp.float32), subset=jnp.asarray(subset))
    if target is not None:
        goal = goal.replace(target=jnp.asarray(target, jnp.float32))
    if steps is not None:
        goal = goal.replace(steps=jnp.broadcast_to(jnp.asarray(steps, jnp.int32), (B,)))
    if count is not None:
        goal = goal.replace(count=jnp.broadcast_to(jnp.asarray(count, jnp.int32), (B,)))
    data = state.data
    if qpos is not None:
        data = data.replace(qpos=jnp.asarray(qpos, jnp.float32))
    if qvel is not None:
        data = data.replace(qvel=jnp.asarray(qvel, jnp.float32))
    return state.replace(task=goal, data=data)


def state_robot(state):
    return "walker" if state.obs.proprio.shape[-1] == 59 else "humanoid"


def far_goal(name, state):
    """All features, target half a range away: never reached in one step."""
    lo, hi = lo_hi(name)
    feats = np_(state.obs.goal_features)
    return feats + 0.5 * (hi - lo), np.ones_like(feats)


def random_actions(name, seed, scale=1.0):
    n = SIZES[name][3]
    return jnp.asarray(np.random.default_rng(seed).uniform(-scale, scale, (B, n)), jnp.float32)


def zeros(name):
    return jnp.zeros((B, SIZES[name][3]), jnp.float32)


def plain(x):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(x))
    return np.asarray(x)


def tree_allclose(a, b, atol=0.0, rtol=0.0):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        x, y = plain(x), plain(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, atol=atol, rtol=rtol)
        else:
            np.testing.assert_array_equal(x, y)


def assert_all_finite(tree):
    for x in jax.tree.leaves(tree):
        x = plain(x)
        if np.issubdtype(x.dtype, np.inexact):
            assert np.all(np.isfinite(x)), x


# -- API ------------------------------------------------------------------------------------------


def test_import_hsdjax_alone_reaches_the_environments():
    """The README's `import jax, hsdjax; hsdjax.envs.make(...)`, in a fresh interpreter."""
    code = "import hsdjax; print(hsdjax.envs.make('walker').spec.action_size)"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "6"


def test_registry_and_spec():
    assert set(envs.ROBOTS) == {"walker", "humanoid"}
    assert envs.TASKS[0] == "pretrain" and set(envs.TASKS[1:]) == set(envs.BENCHMARK_TASKS)
    for name, (proprio, extra, feats, act) in SIZES.items():
        env = envs.make(name, "pretrain")
        spec = env.spec
        assert (spec.proprio_size, spec.extra_size, spec.goal_feature_size, spec.action_size) == (
            proprio, extra, feats, act,
        )  # fmt: skip
        assert spec.observation_size == proprio + extra  # 73 and 169 in the published code
        assert (spec.action_low, spec.action_high) == (-1.0, 1.0)
        assert abs(spec.control_dt - 0.025) < 1e-9
        assert spec.robot == name and spec.task == "pretrain"
        assert dict(spec.extra_layout) == {"relative_goal": feats, "goal_space_mask": feats}
        cfg = env.config
        assert (cfg.horizon, cfg.goal_threshold, cfg.reset_interval) == (
            HORIZON, THRESHOLD, RESET_INTERVAL,
        )  # fmt: skip
        assert cfg.ctrl_cost == CTRL_COST[name] and cfg.resample_prob == RESAMPLE[name]
        np.testing.assert_allclose(env.goal_space.low, LOW[name], rtol=1e-6)
        np.testing.assert_allclose(env.goal_space.high, HIGH[name], rtol=1e-6)
        # The 31 goal spaces are exactly the unions of the 5 reference groups.
        masks = np.asarray(env.goal_space.subsets)
        assert masks.shape == (31, feats)
        assert {tuple(m) for m in masks} == {tuple(m) for m in all_masks(name)}
    env = envs.make("walker", horizon=10, resample_prob=0.5, subsets=(2, 3))
    assert (env.config.horizon, env.config.resample_prob, env.config.subsets) == (10, 0.5, (2, 3))


def test_reset_shapes_match_spec():
    for name, (proprio, extra, feats, _) in SIZES.items():
        s = base_states(name)
        assert s.obs.proprio.shape == (B, proprio)
        assert s.obs.extra.shape == (B, extra)
        assert s.obs.goal_features.shape == (B, feats)
        assert s.reward.shape == s.done.shape == s.terminal.shape == s.reset.shape == (B,)
        np.testing.assert_array_equal(s.task.steps, 0)
        np.testing.assert_array_equal(s.task.count, 1)
        np.testing.assert_array_equal(s.steps, 0)
        assert_all_finite(s)


@pytest.mark.parametrize(
    "args, kwargs, words",
    [
        (("cheetah",), {}, ["cheetah", "walker", "humanoid"]),
        (("walker", "hurdlez"), {}, ["hurdlez", "pretrain"]),
        (("walker",), {"horizn": 5}, ["horizn", "horizon"]),
        (("walker",), {"horizon": -3}, ["horizon"]),
        (("walker",), {"horizon": 0}, ["horizon"]),
        (("walker",), {"resample_prob": 1.5}, ["resample_prob"]),
        (("walker",), {"resample_prob": -0.1}, ["resample_prob"]),
        (("walker",), {"reset_interval": 0}, ["reset_interval"]),
        (("walker",), {"goal_threshold": 0.0}, ["goal_threshold"]),
        (("walker",), {"ctrl_cost": -1.0}, ["ctrl_cost"]),
        (("walker",), {"subsets": (31,)}, ["subsets", "31"]),
        (("walker",), {"subsets": (-1,)}, ["subsets"]),
        (("walker",), {"subsets": ()}, ["subsets"]),
        (("humanoid",), {"subsets": (0, 40)}, ["subsets", "40"]),
        (("walker",), {"subsets": ("x",)}, ["subsets", "1=x", "5=height+x"]),
        (("walker",), {"subsets": (True,)}, ["subsets"]),
        (("walker",), {"horizon": True}, ["horizon"]),
        (("walker",), {"horizon": 7.0}, ["horizon"]),
        (("walker",), {"goal_threshold": float("inf")}, ["goal_threshold"]),
    ],
)
def test_bad_arguments_raise(args, kwargs, words):
    with pytest.raises(ValueError) as err:
        envs.make(*args, **kwargs)
    for w in words:
        assert w in str(err.value)


def test_numpy_integers_are_valid_arguments():
    env = envs.make(
        "walker", horizon=np.int64(50), reset_interval=np.int32(9), subsets=(np.int64(2),)
    )
    assert (env.config.horizon, env.config.reset_interval, env.config.subsets) == (50, 9, (2,))
    assert all(type(v) is int for v in (env.config.horizon, *env.config.subsets))


def test_wrong_action_shape_raises_at_trace_time():
    env, _, _ = compiled("walker")
    single = row(base_states("walker"), 0)
    for bad in (jnp.zeros(5), jnp.zeros((2, 6)), jnp.zeros(21)):
        with pytest.raises(ValueError, match="shape") as err:
            jax.eval_shape(env.step, single, bad)
        assert str(tuple(bad.shape)) in str(err.value)
    jax.eval_shape(env.step, single, jnp.zeros(6))  # the right shape traces


# -- rewards --------------------------------------------------------------------------------------


@ROBOTS
def test_reward_is_potential_difference_minus_ctrl_cost(name):
    env, _, step = compiled(name)
    s = base_states(name)
    rng = np.random.default_rng(1)
    masks = all_masks(name)[rng.integers(0, 31, B)]
    lo, hi = lo_hi(name)
    feats = np_(s.obs.goal_features)
    target = feats + rng.uniform(-0.15, 0.15, feats.shape) * (hi - lo)
    if YAW[name] is not None:  # targets a full turn away: the yaw difference must wrap
        masks[:3, YAW[name]] = 1
        target[:3, YAW[name]] = feats[:3, YAW[name]] + np.array([2 * np.pi - 0.05, -6.0, 4.0])
    s = edit(s, target=target, mask=masks)
    actions = random_actions(name, seed=2)
    out = step(s, actions)

    before = distance(name, feats, target, masks)
    after = distance(name, np_(out.next_obs.goal_features), target, masks)
    a = np_(actions)
    expected = before - after - CTRL_COST[name] * np.sum(a * a, axis=1)
    assert np.all(np_(out.terminal) == 0)
    np.testing.assert_allclose(np_(out.reward), expected, atol=2e-5)
    np.testing.assert_allclose(np_(out.info["distance"]), after, atol=2e-5)
    assert np.abs(before - after).max() > 1e-3  # the potential actually changed
    if name == "walker":
        assert np.abs(np_(out.reward) - (before - after)).max() > 1e-3  # ctrl cost counted
    # s' of the transition: the new physics state, observed under the goal that was pursued.
    np.testing.assert_allclose(
        np_(out.next_obs.extra[:, : feats.shape[1]]),
        relative_goal(name, np_(out.next_obs.goal_features), target, masks),
        atol=2e-5,
    )
    np.testing.assert_array_equal(np_(out.next_obs.extra[:, feats.shape[1] :]), masks)
    not_reset = np_(out.reset) == 0
    np.testing.assert_array_equal(out.next_obs.proprio[not_reset], out.obs.proprio[not_reset])


# -- done / reset rules ---------------------------------------------------------------------------


@ROBOTS
def test_goal_reached_soft_resets_goal_only(name):
    env, _, step = compiled(name)
    s = base_states(name)
    feats = np_(s.obs.goal_features)
    # One reference group: walker pitch, humanoid {x, yaw}; target = where the robot is now.
    mask = np.zeros_like(feats)
    mask[:, PRIMITIVES[name][2 if name == "walker" else 0]] = 1
    s = edit(s, target=feats, mask=mask, qvel=np.zeros(s.data.qvel.shape), count=5, steps=10)
    out = step(s, zeros(name))
    d = distance(name, np_(out.next_obs.goal_features), feats, mask)
    assert np.all(d < THRESHOLD)
    np.testing.assert_array_equal(np_(out.done), 1)
    np.testing.assert_array_equal(np_(out.info["reached"]), 1)
    np.testing.assert_array_equal(np_(out.terminal), 0)
    np.testing.assert_array_equal(np_(out.reset), 0)
    np.testing.assert_array_equal(out.task.steps, 0)  # a new goal ...
    np.testing.assert_array_equal(out.task.count, 6)
    assert not np.allclose(np_(out.task.target), feats)  # ... drawn now
    np.testing.assert_array_equal(out.steps, 1)  # physics goes on
    np.testing.assert_allclose(
        np_(out.reward), -distance(name, np_(out.next_obs.goal_features), feats, mask), atol=2e-5
    )
    # The new observation pairs the same physics state with the new goal.
    np.testing.assert_array_equal(out.obs.proprio, out.next_obs.proprio)
    np.testing.assert_array_equal(out.obs.goal_features, out.next_obs.goal_features)


@ROBOTS
def test_horizon_ends_goal(name):
    env, _, step = compiled(name)
    s = base_states(name)
    target, mask = far_goal(name, s)
    out = step(edit(s, target=target, mask=mask, steps=HORIZON - 1, count=3), zeros(name))
    np.testing.assert_array_equal(np_(out.done), 1)
    np.testing.assert_array_equal(np_(out.terminal), 0)
    np.testing.assert_array_equal(np_(out.reset), 0)
    np.testing.assert_array_equal(out.task.steps, 0)
    np.testing.assert_array_equal(out.task.count, 4)
    np.testing.assert_array_equal(np_(out.info["reached"]), 0)


def test_goal_continues_before_horizon():
    """Walker (resample_prob 0): a goal that is neither reached nor timed out goes on."""
    env, _, step = compiled("walker")
    s = base_states("walker")
    target, mask = far_goal("walker", s)
    s = edit(s, target=target, mask=mask, steps=HORIZON - 2, count=RESET_INTERVAL)
    out = step(s, zeros("walker"))
    np.testing.assert_array_equal(np_(out.done), 0)
    np.testing.assert_array_equal(np_(out.reset), 0)
    np.testing.assert_array_equal(out.task.steps, HORIZON - 1)
    np.testing.assert_array_equal(out.task.count, RESET_INTERVAL)
    np.testing.assert_array_equal(np_(out.task.target), np_(s.task.target))
    np.testing.assert_array_equal(out.obs.extra, out.next_obs.extra)
    out2 = step(out, zeros("walker"))  # now the horizon is reached, and it was the 100th goal
    np.testing.assert_array_equal(np_(out2.done), 1)
    np.testing.assert_array_equal(np_(out2.reset), 1)
    np.testing.assert_array_equal(np_(out2.terminal), 0)


def test_resample_prob_override_ends_goals():
    env, _, step = compiled("walker", resample_prob=0.999)
    assert env.config.resample_prob == 0.999
    s = base_states("walker")
    target, mask = far_goal("walker", s)
    s = edit(s, target=target, mask=mask)
    dones = []
    for _ in range(3):
        s = step(s, zeros("walker"))
        dones.append(np_(s.done))
        np.testing.assert_array_equal(np_(s.terminal), 0)
        np.testing.assert_array_equal(np_(s.reset), 0)
        # Far goals, no fall, no timeout: a goal that ended was cut short by the resample alone.
        np.testing.assert_array_equal(np_(s.info["cut_short"]), np_(s.done))
        s = edit(s, target=far_goal("walker", s)[0], mask=mask)
    assert np.mean(dones) > 0.9


@ROBOTS
def test_reset_after_reset_interval_goals(name):
    env, _, step = compiled(name)
    s = base_states(name)
    target, mask = far_goal(name, s)
    counts = np.where(np.arange(B) % 2 == 0, RESET_INTERVAL, RESET_INTERVAL - 1)
    s = edit(s, target=target, mask=mask, steps=HORIZON - 1, count=counts)
    s = s.replace(steps=jnp.full((B,), 500, jnp.int32))
    out = step(s, zeros(name))
    hard = counts == RESET_INTERVAL
    np.testing.assert_array_equal(np_(out.done), 1)
    np.testing.assert_array_equal(np_(out.reset), hard)
    np.testing.assert_array_equal(np_(out.terminal), 0)  # bootstrap: not an invalid state
    np.testing.assert_array_equal(out.steps, np.where(hard, 0, 501))
    np.testing.assert_array_equal(out.task.steps, 0)
    np.testing.assert_array_equal(out.task.count, np.where(hard, 1, RESET_INTERVAL))
    for i in range(B):
        if hard[i]:  # the cached initial state was swapped in
            tree_allclose(row(out.data, i), row(s.init_data, i))
        else:
            assert not np.allclose(np_(out.data.qpos[i]), np_(s.init_data.qpos[i]))
    # next_obs is the true successor, obs starts over from the initial state.
    init_feats = np.stack([np_(env.robot.goal_features(row(s.init_data, i))) for i in range(B)])
    np.testing.assert_allclose(np_(out.obs.goal_features[hard]), init_feats[hard], atol=1e-6)
    assert np.abs(np_(out.next_obs.goal_features[hard]) - init_feats[hard]).max() > 1e-3
    np.testing.assert_allclose(
        np_(out.obs.extra[:, : mask.shape[1]]),
        relative_goal(name, np_(out.obs.goal_features), np_(out.task.target), np_(out.task.mask)),
        atol=2e-5,
    )


def fallen_qpos(name, s):
    qpos = np_(s.data.qpos).copy()
    if name == "walker":
        qpos[:, 2] = 1.5  # pitch beyond 1.4 rad, legs still clear of the floor
    else:
        qpos[:, 2] = 0.5  # lying on its back at z = 0.5 (no contact yet), below 0.9
        qpos[:, 3:7] = [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]
    return qpos


@ROBOTS
def test_fall_is_terminal_and_resets(name):
    env, _, step = compiled(name)
    s = base_states(name)
    target, mask = far_goal(name, s)
    s = edit(s, qpos=fallen_qpos(name, s), target=target, mask=mask, count=7, steps=3)
    out = step(s, random_actions(name, seed=3))
    np.testing.assert_array_equal(np_(out.reward), -1)
    np.testing.assert_array_equal(np_(out.terminal), 1)
    np.testing.assert_array_equal(np_(out.reset), 1)
    np.testing.assert_array_equal(np_(out.done), 1)
    np.testing.assert_array_equal(np_(out.info["fallen"]), 1)
    np.testing.assert_array_equal(np_(out.info["physics_error"]), 0)
    np.testing.assert_array_equal(out.steps, 0)
    np.testing.assert_array_equal(out.task.steps, 0)
    np.testing.assert_array_equal(out.task.count, 1)
    tree_allclose(out.data, s.init_data)
    # The successor really is the fallen state.
    feats = np_(out.next_obs.goal_features)
    if name == "walker":
        assert np.all(np.abs(feats[:, 2]) > 1.4)
    else:
        assert np.all(feats[:, 1] < 0.9)


@pytest.mark.parametrize("how", ["nan_qvel", "huge_qvel", "nan_action"])
@ROBOTS
def test_physics_error_is_invalid_and_nothing_nan_escapes(name, how):
    env, _, step = compiled(name)
    s = base_states(name)
    actions = random_actions(name, seed=4)
    bad = np.arange(B) % 2 == 0  # half the batch breaks, the other half must be unaffected
    if how == "nan_action":
        actions = actions.at[bad].set(jnp.nan)
    else:
        qvel = np_(s.data.qvel).copy()
        qvel[bad, 0] = np.nan if how == "nan_qvel" else 1e6
        s = edit(s, qvel=qvel)
    out = step(s, actions)
    assert_all_finite(out)
    np.testing.assert_array_equal(np_(out.terminal), bad)
    np.testing.assert_array_equal(np_(out.reset), bad)
    np.testing.assert_array_equal(np_(out.info["physics_error"]), bad)
    np.testing.assert_array_equal(np_(out.reward)[bad], -1)
    assert np.all(np_(out.reward)[~bad] > -0.5)
    for i in np.flatnonzero(bad):
        tree_allclose(row(out.data, i), row(s.init_data, i))
    # Once reset, the environment runs on normally.
    again = step(out, zeros(name))
    assert_all_finite(again)
    np.testing.assert_array_equal(np_(again.info["physics_error"]), 0)


# -- observations and goal sampling ---------------------------------------------------------------


def check_observation(name, state):
    n = len(LOW[name])
    feats = np_(state.obs.goal_features)
    target, mask = np_(state.task.target), np_(state.task.mask)
    np.testing.assert_allclose(
        np_(state.obs.extra[:, :n]), relative_goal(name, feats, target, mask), atol=2e-5
    )
    np.testing.assert_array_equal(np_(state.obs.extra[:, n:]), mask)
    masks = all_masks(name)
    for m in mask:
        assert any(np.array_equal(m, x) for x in masks), m
    env = compiled(name)[0]
    np.testing.assert_array_equal(np.asarray(env.goal_space.subsets)[state.task.subset], mask)
    features = jax.vmap(env.robot.goal_features)(state.data)
    np.testing.assert_allclose(feats, np_(features), atol=1e-6)
    if YAW[name] is not None:
        assert np.all(np.abs(np_(state.obs.extra[:, YAW[name]])) <= np.pi)


@ROBOTS
def test_observation_content_over_a_rollout(name):
    env, _, step = compiled(name)
    s = base_states(name)
    check_observation(name, s)
    for t in range(4):
        s = step(s, random_actions(name, seed=10 + t, scale=0.5))
        check_observation(name, s)
        np.testing.assert_array_equal(s.steps, t + 1)


@ROBOTS
def test_goal_sampling_over_many_resets(name):
    env, reset, _ = compiled(name)
    lo, hi = lo_hi(name)
    calls = 40 if name == "walker" else 16
    subsets, feats, targets, masks = [], [], [], []
    for k in jax.random.split(jax.random.key(11), calls):
        s = reset(jax.random.split(k, B))
        subsets.append(np.asarray(s.task.subset))
        feats.append(np_(s.obs.goal_features))
        targets.append(np_(s.task.target))
        masks.append(np_(s.task.mask))
    subsets, feats, targets, masks = map(np.concatenate, (subsets, feats, targets, masks))
    counts = np.bincount(subsets, minlength=31)
    assert counts.size == 31
    expected = len(subsets) / 31
    chi2 = np.sum((counts - expected) ** 2 / expected)
    assert chi2 < 70, counts  # 30 degrees of freedom; p ~ 1e-4
    if name == "walker":
        assert np.all(counts > 0)
    on = masks > 0
    x = X[name]
    # Delta feature: the goal is a displacement of at most 3 m from the current x.
    dx = (targets - feats)[:, x][on[:, x]]
    assert np.all(np.abs(dx) <= 3.0 + 1e-5) and np.abs(dx).max() > 2.0
    # Other features: absolute targets inside the reference ranges, spread over them.
    for i in range(len(lo)):
        if i == x:
            continue
        t = targets[on[:, i], i]
        assert np.all(t >= lo[i] - 1e-5) and np.all(t <= hi[i] + 1e-5), (i, t.min(), t.max())
        assert t.max() - t.min() > 0.5 * (hi[i] - lo[i]), i
    # In normalized units the masked goals are U[-1, 1]: mean 0, std 1/sqrt(3).
    g = np.where(
        np.arange(len(lo)) == x,
        (targets - feats) * 2 / (hi - lo),
        (targets - lo) * 2 / (hi - lo) - 1,
    )[on]
    assert abs(g.mean()) < 0.05 and abs(g.std() - 1 / np.sqrt(3)) < 0.03


@ROBOTS
def test_subsets_override_restricts_goal_spaces(name):
    for allowed in [(0,), (3, 30)]:
        env = envs.make(name, subsets=allowed)
        feats = jnp.broadcast_to(base_states(name).obs.goal_features[0], (256, len(LOW[name])))
        keys = jax.random.split(jax.random.key(12), 256)
        goals = jax.jit(jax.vmap(env.sample_goal, in_axes=(0, 0, None)))(keys, feats, 1)
        assert set(np.asarray(goals.subset).tolist()) == set(allowed)
        masks = np.asarray(env.goal_space.subsets)[list(allowed)]
        for m in np_(goals.mask):
            assert any(np.array_equal(m, x) for x in masks)
    # Goal space 0 is the first reference group: walker {height}, humanoid {x, yaw}.
    expected = np.zeros(len(LOW[name]))
    expected[PRIMITIVES[name][0]] = 1
    np.testing.assert_array_equal(np.asarray(envs.make(name).goal_space.subsets)[0], expected)


# -- jit/vmap, determinism, refresh ---------------------------------------------------------------


def mixed_batch(name):
    """Rows that take different branches: plain, reached, horizon, 100th goal, fall, NaN."""
    s = base_states(name)
    feats = np_(s.obs.goal_features)
    target, mask = far_goal(name, s)
    steps, count = np.zeros(B, int), np.ones(B, int)
    target[1], mask[1] = feats[1], all_masks(name)[0]
    steps[2] = HORIZON - 1
    steps[3], count[3] = HORIZON - 1, RESET_INTERVAL
    qpos, qvel = fallen_qpos(name, s), np_(s.data.qvel).copy()
    qpos[[0, 1, 2, 3, 5, 6, 7]] = np_(s.data.qpos)[[0, 1, 2, 3, 5, 6, 7]]
    qvel[5, :] = np.nan
    return edit(s, qpos=qpos, qvel=qvel, target=target, mask=mask, steps=steps, count=count)


def test_vmapped_step_matches_single_jitted_step():
    env, _, step = compiled("walker")
    single = jax.jit(env.step)
    s = mixed_batch("walker")
    actions = random_actions("walker", seed=5)
    out = step(s, actions)
    assert np_(out.reset).sum() >= 3 and np_(out.done).sum() >= 4
    for i in range(6):
        one = single(row(s, i), actions[i])
        # Batched and single computations may round differently in float32: what the agent sees
        # agrees to 2e-5 absolute or 1e-5 relative (joint velocities of ~12 rad/s have been seen
        # 2.0e-5 apart, 1.7e-6 relative), the internal solver arrays relative to their scale.
        tree_allclose(row(out, i).replace(data=one.data), one, atol=2e-5, rtol=1e-5)
        for x, y in zip(jax.tree.leaves(row(out.data, i)), jax.tree.leaves(one.data), strict=True):
            x, y = np.asarray(x), np.asarray(y)
            scale = np.abs(y).max() if y.size and np.issubdtype(y.dtype, np.floating) else 0
            tree_allclose(x, y, atol=2e-5 * max(scale, 1.0))


def test_determinism_per_key():
    env, reset, step = compiled("walker")
    k = jax.random.split(jax.random.key(13), B)
    k = k.at[1].set(k[0])
    s = reset(k)
    tree_allclose(row(s, 0), row(s, 1))
    for i in range(2, B):
        assert not np.allclose(np_(s.data.qpos[i]), np_(s.data.qpos[0]))
        assert not np.allclose(np_(s.init_data.qpos[i]), np_(s.init_data.qpos[0]))
    # The reset's initial state and its cached next initial state are different draws.
    assert not np.allclose(np_(s.data.qpos), np_(s.init_data.qpos))
    a = random_actions("walker", seed=6)
    a = a.at[1].set(a[0])
    out1, out2 = step(s, a), step(s, a)
    tree_allclose(out1, out2)
    tree_allclose(row(out1, 0), row(out1, 1))
    tree_allclose(s, reset(k))


def test_refresh_initial_states_replaces_consumed_caches_only():
    env, _, step = compiled("walker")
    s = base_states("walker")
    np.testing.assert_array_equal(s.init_used, False)
    qpos = np_(s.data.qpos).copy()
    resetting = [1, 4, 6]
    qpos[resetting] = fallen_qpos("walker", s)[resetting]
    out = step(edit(s, qpos=qpos), zeros("walker"))
    np.testing.assert_array_equal(np.flatnonzero(np_(out.reset)), resetting)
    np.testing.assert_array_equal(np.flatnonzero(out.init_used), resetting)
    refresh = jax.jit(lambda st, key: refresh_initial_states(env, st, key, 2))
    new = refresh(out, jax.random.key(14))
    q0 = env.robot.mj_model.qpos0

    def check_fresh(new, old, i):
        assert not np.allclose(np_(new.init_data.qpos[i]), np_(old.init_data.qpos[i]))
        # a fresh reset: noise around qpos0 then one 0.025 s control step
        np.testing.assert_allclose(float(new.init_data.time[i]), 0.025, atol=1e-6)
        assert np.abs(np_(new.init_data.qpos[i]) - q0).max() < 0.2
        assert_all_finite(row(new.init_data, i))
        assert not new.init_used[i]

    # `count` = 2 of the three consumed caches are refreshed; the count limit leaves the third's
    # as it was, and the unused caches too.
    refreshed = [i for i in resetting if not new.init_used[i]]
    (owed,) = set(resetting) - set(refreshed)
    assert len(refreshed) == 2
    for i in range(B):
        if i in refreshed:
            check_fresh(new, out, i)
        else:
            tree_allclose(row(new.init_data, i), row(out.init_data, i))
            assert bool(new.init_used[i]) == (i == owed)
    a, b = refreshed
    assert not np.allclose(np_(new.init_data.qpos[a]), np_(new.init_data.qpos[b]))
    # Everything but the caches is untouched.
    tree_allclose(new.replace(init_data=out.init_data, init_used=out.init_used), out)
    # The third is still owed a fresh state; a later refresh gives it one although it did not
    # reset at that step.
    later = step(new, zeros("walker"))
    np.testing.assert_array_equal(np_(later.reset), 0)
    later_new = refresh(later, jax.random.key(15))
    check_fresh(later_new, later, owed)
    for i in range(B):
        if i != owed:
            tree_allclose(row(later_new.init_data, i), row(later.init_data, i))
    np.testing.assert_array_equal(later_new.init_used, False)
    # The next reset of a refreshed environment starts from its new cache.
    again = step(edit(new, qpos=fallen_qpos("walker", new)), zeros("walker"))
    tree_allclose(row(again.data, refreshed[0]), row(new.init_data, refreshed[0]))


class FirstRowResets:
    """Stands in for the environment where a test checks only which caches a refresh replaces:
    its fresh initial state is a copy of row 0's, so no physics is compiled."""

    def __init__(self, states):
        self.row = jax.tree.map(lambda x: x[0], states.init_data)

    def initial_data(self, key):
        return self.row


def test_refresh_picks_consumed_caches_at_random_so_none_waits_forever():
    # A backlog larger than `count` at every call (all B caches used, 2 refreshed per call): a
    # fixed order refreshed rows 0 and 1 every time and never the others.
    s = base_states("walker")
    env = FirstRowResets(s)
    s = s.replace(init_used=jnp.ones_like(s.init_used))
    refresh = jax.jit(lambda st, key: refresh_initial_states(env, st, key, 2))
    picked = np.zeros(B, int)
    for k in range(24):
        new = refresh(s, jax.random.key(100 + k))
        fresh = ~np.asarray(new.init_used)
        assert fresh.sum() == 2
        picked += fresh
    # 48 picks of 8 rows at random: each row at least once (a given row is missed by 24 calls
    # with probability (6/8)^24 = 0.1%; the keys are fixed). The old order missed six rows.
    assert picked.min() >= 1, picked


def test_refresh_schedule_follows_the_rate_of_resets():
    # maybe_refresh_initial_states: every `period` steps, and as soon as `count` caches are used.
    s = base_states("walker")
    env = FirstRowResets(s)
    refresh = jax.jit(
        lambda st, t: maybe_refresh_initial_states(env, st, jax.random.key(3), t, 8, 3)
    )
    used = np.zeros(B, bool)
    used[[1, 4]] = True
    s2 = s.replace(init_used=jnp.asarray(used))
    # 2 used (< count 3), not the period's last step: nothing is refreshed
    tree_allclose(refresh(s2, jnp.int32(5)), s2)
    # the period's last step refreshes what is used, however few
    np.testing.assert_array_equal(np.asarray(refresh(s2, jnp.int32(7)).init_used), False)
    np.testing.assert_array_equal(np.asarray(refresh(s2, jnp.int32(15)).init_used), False)
    # 3 used (= count): refreshed at once, at any step
    used[6] = True
    s3 = s.replace(init_used=jnp.asarray(used))
    np.testing.assert_array_equal(np.asarray(refresh(s3, jnp.int32(5)).init_used), False)


def test_vmapped_runs_compute_a_refresh_only_when_one_is_due_and_each_keeps_its_own():
    # Under a vmap over runs (`axis_name`), the refresh runs when any run is due, only those
    # runs keep it, and a step where none is due computes no refresh at all.
    s = base_states("walker")
    computed = []

    class CountingResets(FirstRowResets):
        def initial_data(self, key):
            jax.debug.callback(lambda: computed.append(1))
            return super().initial_data(key)

    env = CountingResets(s)

    def used(rows):
        return s.replace(init_used=jnp.zeros_like(s.init_used).at[jnp.asarray(rows)].set(True))

    def vmapped(axis_name):
        one = lambda st, k: maybe_refresh_initial_states(env, st, k, jnp.int32(5), 8, 3, axis_name)  # noqa: E731
        return jax.jit(jax.vmap(one, axis_name="runs"))

    def stack(*runs):
        return jax.tree.map(lambda *x: jnp.stack(x), *runs)

    keys = jax.random.split(jax.random.key(3), 2)
    due, waiting = used([1, 4, 6]), used([1, 4])  # count 3: the first is due, the second not
    out = vmapped("runs")(stack(due, waiting), keys)
    alone = jax.jit(lambda st, k: maybe_refresh_initial_states(env, st, k, jnp.int32(5), 8, 3))
    tree_allclose(jax.tree.map(lambda x: x[0], out), alone(due, keys[0]))
    tree_allclose(jax.tree.map(lambda x: x[1], out), waiting)
    np.testing.assert_array_equal(np.asarray(out.init_used[0]), False)

    neither = stack(waiting, waiting)
    for axis_name, expect_computed in ((None, True), ("runs", False)):
        computed.clear()
        tree_allclose(vmapped(axis_name)(neither, keys), neither)
        jax.effects_barrier()
        # Without the axis name (the counter's own check) the per-run predicate makes the
        # branch a select, computed and thrown away at every step.
        assert bool(computed) == expect_computed, (axis_name, len(computed))
