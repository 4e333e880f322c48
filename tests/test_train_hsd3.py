"""HSD-3 high-level training (Algorithm 2) on the CPU: the high-to-low interface against the
appendix formulas by hand, and one smoke run of walker/hurdles with a tiny untrained skill
(c-step action holding, dense transitions, finite losses, evaluation on fixed seeds).

Compiles three walker programs once for the module (the batched reset, the training chunk, the
evaluation rollout): the smoke preset evaluates as many episodes as it trains environments, so
the evaluation's initial states reuse the reset's compilation, and XLA's cheaper optimization
level (`FAST_COMPILE`) halves the compile times.
"""

from __future__ import annotations

import contextlib
import io
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import envs as envs_lib
from hsdjax import goal_spaces as gs
from hsdjax.agents import hierarchy as hier
from hsdjax.agents.skill import load_skill
from hsdjax.train import downstream
from hsdjax.train.hsd3 import (
    EVAL_SEED,
    FAST_COMPILE,
    HSD3TrainConfig,
    make_trainer,
    preset,
)
from hsdjax.train.pretrain import policy_input

# The same programs as test_downstream.py's SD* and HSD-Bandit runs: one worker, one cache.
pytestmark = [
    pytest.mark.xdist_group("hsd3_programs"),
    pytest.mark.usefixtures("compilation_cache"),
]

WALKER = gs.walker_goal_space()
# Appendix B / walker_goal_space ranges: height, x (delta), pitch, left foot (x, z), right foot.
LOW = np.array([0.95, -3.0, -1.3, -0.72, -1.3, -0.72, -1.3])
HIGH = np.array([1.5, 3.0, 1.3, 0.99, 0.0, 0.99, 0.0])
S0 = np.array([1.2, 0.7, 0.1, 0.2, -0.9, 0.3, -1.0], np.float32)  # s^g at the option's start
S1 = np.array([1.1, 1.0, 0.3, 0.1, -0.8, 0.25, -0.95], np.float32)  # s^g one step later


def _subset(space, name: str) -> int:
    return gs.subset_names(space).index(name)


# -- the high-to-low interface by hand -------------------------------------------------------


def test_walker_ranges_match_appendix():
    np.testing.assert_allclose(WALKER.low, LOW, rtol=0, atol=1e-6)
    np.testing.assert_allclose(WALKER.high, HIGH, rtol=0, atol=1e-6)
    assert np.asarray(WALKER.delta).tolist() == [False, True] + [False] * 5


def test_backproject_x_delta():
    f = _subset(WALKER, "x")
    g = np.zeros(7, np.float32)
    g[1] = 0.5
    target = np.asarray(hier.backproject(WALKER, S0, f, g))
    # x is a delta feature: target = s_x + g (h - l) / 2 = 0.7 + 0.5 * 3; others keep s.
    expected = S0.copy()
    expected[1] = 0.7 + 0.5 * (3.0 - -3.0) / 2
    np.testing.assert_allclose(target, expected, atol=1e-6)
    np.testing.assert_allclose(target[1], 2.2, atol=1e-6)

    mask = np.asarray(hier.subset_mask(WALKER, f))
    assert mask.tolist() == [0, 1, 0, 0, 0, 0, 0]
    rel = np.asarray(hier.relative_goal(WALKER, S0, target, mask))
    np.testing.assert_allclose(rel, [0, 1.5, 0, 0, 0, 0, 0], atol=1e-6)

    # Next step, the robot moved 0.3 forward: the target stays at x = 2.2 (formulation B) and
    # the appendix update (A) desired + s_prev - s_now gives the same 1.2.
    rel_b = np.asarray(hier.relative_goal(WALKER, S1, target, mask))
    rel_a = np.asarray(hier.update_relative_goal(WALKER, rel, S0, S1, mask))
    np.testing.assert_allclose(rel_b, [0, 1.2, 0, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(rel_a, rel_b, atol=1e-6)


def test_backproject_height_pitch_absolute():
    f = _subset(WALKER, "height+pitch")
    # Off-mask entries of g are ignored (start_option zeroes them; backproject keeps s there).
    g = np.array([-0.2, 0.9, 0.6, 0.4, -0.4, 0.1, 0.3], np.float32)
    target = np.asarray(hier.backproject(WALKER, S0, f, g))
    # (omega^F)^-1(g) = l + (g + 1) (h - l) / 2 on F.
    h = 0.95 + (-0.2 + 1) * (1.5 - 0.95) / 2
    p = -1.3 + (0.6 + 1) * (1.3 - -1.3) / 2
    np.testing.assert_allclose([h, p], [1.17, 0.78], atol=1e-6)
    expected = S0.copy()
    expected[[0, 2]] = [h, p]
    np.testing.assert_allclose(target, expected, atol=1e-6)

    opt = hier.start_option(WALKER, jnp.asarray(S0), jnp.asarray(f), jnp.asarray(g))
    np.testing.assert_allclose(opt.goal, [-0.2, 0, 0.6, 0, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(opt.target, expected, atol=1e-6)
    assert int(opt.step) == 0
    mask = np.asarray(opt.mask)
    rel0 = np.asarray(hier.relative_goal(WALKER, S0, opt.target, mask))
    np.testing.assert_allclose(rel0, [1.17 - 1.2, 0, 0.78 - 0.1, 0, 0, 0, 0], atol=1e-6)
    rel1 = np.asarray(hier.relative_goal(WALKER, S1, opt.target, mask))
    np.testing.assert_allclose(rel1, [1.17 - 1.1, 0, 0.78 - 0.3, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(
        hier.update_relative_goal(WALKER, rel0, S0, S1, mask), rel1, atol=1e-6
    )


def test_per_step_update_wraps_yaw_like_the_absolute_target():
    space = gs.humanoid_goal_space()
    f = _subset(space, "x")  # x and yaw (yaw is part of every Humanoid primitive)
    mask = np.asarray(hier.subset_mask(space, f))
    s_prev = np.zeros(10, np.float32)
    s_prev[2] = 2.0
    s_now = s_prev.copy()
    s_now[2] = -3.0  # the torso turned past pi
    target = s_prev.copy()
    target[2] = 1.5
    rel_prev = np.asarray(hier.relative_goal(space, s_prev, target, mask))
    np.testing.assert_allclose(rel_prev[2], -0.5, atol=1e-6)
    rel_b = np.asarray(hier.relative_goal(space, s_now, target, mask))
    rel_a = np.asarray(hier.update_relative_goal(space, rel_prev, s_prev, s_now, mask))
    np.testing.assert_allclose(rel_b[2], 4.5 - 2 * math.pi, atol=1e-5)
    np.testing.assert_allclose(rel_a, rel_b, atol=1e-5)


def test_skill_observation_matches_pretraining_layout():
    # The skill must see under HSD-3 what it saw in pre-training: the pre-training side is the
    # environment's own observation (PretrainEnv.observe) through the pre-training policy input.
    env = envs_lib.make("walker", "pretrain")
    n = WALKER.dim
    assert env.spec.extra_layout == (("relative_goal", n), ("goal_space_mask", n))
    data = env._template.replace(qvel=jnp.linspace(-1.0, 1.0, env.mj_model.nv))
    f = _subset(WALKER, "height+pitch")
    mask = hier.subset_mask(WALKER, f)
    target = hier.backproject(WALKER, S0, f, jnp.full(n, 0.3))
    goal = envs_lib.pretrain.Goal(jnp.int32(f), mask, target, jnp.int32(0), jnp.int32(1))
    pretraining = policy_input(env.observe(data, jnp.asarray(S0), goal))
    rel = hier.relative_goal(WALKER, S0, target, mask)
    obs = hier.skill_observation(env.proprioception(data), rel, mask)
    assert obs.shape == (env.spec.observation_size,)
    np.testing.assert_allclose(obs, pretraining, atol=0)
    proprio = jnp.arange(env.spec.proprio_size, dtype=jnp.float32)
    observation = envs_lib.Observation(proprio, jnp.ones(3), jnp.asarray(S0))
    np.testing.assert_allclose(
        hier.high_level_observation(observation), jnp.concatenate([jnp.ones(3), proprio])
    )


@pytest.mark.parametrize(
    ("robot", "updates_per_sample", "batch", "buffer", "samples", "warmup"),
    [("walker", 1.0, 256, 10**6, 5 * 10**6, 10**3),
     ("humanoid", 0.1, 512, 2 * 10**6, 5 * 10**7, 10**4)],
)  # fmt: skip
def test_parallel_presets_keep_table_5_per_robot(robot, updates_per_sample, batch, buffer, samples,
                                                 warmup):  # fmt: skip
    # Table 5: Walker 50 updates per 50 samples, Humanoid 50 per 500; the GPU presets of HSD-3 and
    # flat SAC change only how the samples are collected (64 environments).
    from hsdjax.train.flat_sac import preset as sac_preset

    for make in (preset, sac_preset):
        c = make("parallel", robot=robot)
        assert c.num_envs == 64
        ratio = c.updates_per_iter / c.samples_per_iter
        assert ratio == pytest.approx(updates_per_sample, rel=0.03), (make, ratio)
        assert (c.batch_size, c.buffer_size, c.warmup_samples) == (batch, buffer, warmup)
        assert c.total_samples == pytest.approx(samples, rel=0.01)


def test_config_presets_and_validation():
    assert preset("smoke").interval == 5
    assert preset("smoke", task="pole_balance").interval == 1
    assert preset("paper").num_envs == 1 and preset("parallel").num_envs == 64
    assert preset("smoke", action_interval=3).interval == 3
    with pytest.raises(ValueError, match="action_interval"):
        preset("smoke", action_interval=0)
    with pytest.raises(ValueError, match="unknown task"):
        HSD3TrainConfig(task="pretrain").validate()
    with pytest.raises(ValueError, match="unknown config"):
        preset("smoke", nope=1)
    # Evaluations run between chunks: a period off the chunk grid would skip some.
    with pytest.raises(ValueError, match="eval_every=100 must be 0 or a multiple of "
                                         "chunk_iterations=250.*chunk_iterations=50"):  # fmt: skip
        preset("parallel", eval_every=100)


# -- a smoke run -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def multi(skill_dir, tmp_path_factory):
    """Two HSD-3 seeds of the smoke preset vmapped in one program (the driver of every method)."""
    out = tmp_path_factory.mktemp("hsd3_run")
    config = downstream.make_config("hsd3", preset="smoke", seeds=2, skill=skill_dir)
    with contextlib.redirect_stdout(io.StringIO()):
        result = downstream.train(config, out_dir=out, compiler_options=FAST_COMPILE)
    return result, out


@pytest.fixture(scope="module")
def run(multi):
    """The first seed alone."""
    result, out = multi
    return result.run(0), out


def test_skill_acts_with_tanh_mean(skill_dir):
    # Reference: the loaded weights through the published D2RL actor in float64 numpy (4 ReLU
    # layers, layers 2..4 on concat[h, obs]; the action is tanh of the mean head).
    skill = load_skill(skill_dir)
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (3, skill.obs_size)), np.float64)
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), skill.params["params"])
    layer = lambda x, q: x @ q["kernel"] + q["bias"]  # noqa: E731
    h = np.maximum(layer(obs, p["trunk"]["dense_0"]), 0.0)
    for i in range(1, len(p["trunk"])):
        h = np.maximum(layer(np.concatenate([h, obs], -1), p["trunk"][f"dense_{i}"]), 0.0)
    expected = np.tanh(layer(h, p["mean"]))
    assert len(p["trunk"]) == 4 and expected.shape == (3, skill.action_size)
    np.testing.assert_allclose(hier.skill_action(skill, obs), expected, atol=1e-5)
    # Parameters passed in (as a jitted caller does) act the same.
    np.testing.assert_allclose(
        jax.jit(hier.skill_action, static_argnums=0)(skill, obs, skill.params), expected, atol=1e-5
    )


def test_smoke_run_is_finite(run):
    result, out = run
    cfg = result.config
    assert int(result.state.iteration) == cfg.iterations
    assert int(result.state.samples) == cfg.iterations * cfg.samples_per_iter
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [3, 6]
    for r in records:
        assert "nonfinite_metrics" not in r
        for k, v in r.items():
            assert isinstance(v, int | float) and math.isfinite(v), (k, v)
    # Warm-up is 8 samples = the first iteration; updates ran in the other five.
    assert records[0]["learn/iterations"] == 2 and records[1]["learn/iterations"] == 3
    for key in ("learn/critic_loss", "learn/actor_loss", "learn/alpha_c_loss"):
        assert all(math.isfinite(r[key]) for r in records)
    assert records[-1]["learn/critic_loss"] > 0
    for leaf in jax.tree.leaves(jax.device_get(result.state.agent)):
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf))
    final = json.loads((out / "final_evaluation.json").read_text())
    assert np.shape(final["return"]) == (2, cfg.eval_episodes) and final["eval_seed"] == EVAL_SEED


def test_vmapped_seeds_are_independent(multi):
    result, _ = multi
    agents = result.state.agent
    # Own parameters, environments and replay per seed (seeds 0 and 1).
    for leaf in jax.tree.leaves(agents.policy_params):
        assert not np.allclose(leaf[0], leaf[1])
    assert not np.allclose(result.state.envs.data.qpos[0], result.state.envs.data.qpos[1])
    rows = [np.asarray(result.state.replay.data["obs"][r, :8]) for r in range(2)]
    assert not np.allclose(rows[0], rows[1])


def _replay_rows(result) -> dict[str, np.ndarray]:
    rb = result.state.replay
    size = int(rb.size)
    assert 0 < size < rb.capacity  # no wrap-around: rows are in insertion order
    return {k: np.asarray(v)[:size] for k, v in rb.data.items()}


def _options(rows, env):
    """This environment's options, each a list of row indices in step order."""
    idx = np.flatnonzero(rows["env"] == env)
    idx = idx[np.argsort(rows["t"][idx], kind="stable")]
    options = []
    for r in idx:
        if rows["time"][r] == 0:
            options.append([r])
        else:
            options[-1].append(r)
    return options


def test_high_level_action_held_for_c_steps(run):
    result, _ = run
    cfg, c = result.config, result.config.interval
    rows = _replay_rows(result)
    assert cfg.dense_updates
    full = 0
    for env in range(cfg.num_envs):
        t = np.sort(rows["t"][rows["env"] == env])
        # Every step up to the last finished option is stored, exactly once.
        np.testing.assert_array_equal(t, np.arange(t.size))
        for opt in _options(rows, env):
            length = len(opt)
            assert rows["time"][opt].tolist() == list(range(length))
            # The same (F, g) for the whole option.
            assert np.all(rows["action_subset"][opt] == rows["action_subset"][opt[0]])
            np.testing.assert_array_equal(
                rows["action_goal"][opt], np.broadcast_to(rows["action_goal"][opt[0]], (length, 7))
            )
            # g is 0 outside F.
            mask = np.asarray(WALKER.subsets)[rows["action_subset"][opt[0]]]
            assert np.all(rows["action_goal"][opt][:, mask == 0] == 0)
            # c steps, unless the episode ended inside the option (time limit 20 = 4 c, or a fall).
            ends_episode = rows["terminal"][opt[-1]] > 0 or (rows["t"][opt[-1]] + 1) % 20 == 0
            assert length == c or ends_episode
            full += length == c
    assert full >= 2


def test_dense_transitions_match_the_formulas(run):
    result, _ = run
    gamma = result.config.discount
    rows = _replay_rows(result)
    for env in range(result.config.num_envs):
        options = _options(rows, env)
        for k, opt in enumerate(options):
            length = len(opt)
            r = rows["step_reward"][opt]
            for i, row in enumerate(opt):
                to_go = sum(gamma**m * r[i + m] for m in range(length - i))
                np.testing.assert_allclose(rows["reward"][row], to_go, rtol=1e-5, atol=1e-6)
                np.testing.assert_allclose(rows["discount"][row], gamma ** (length - i), rtol=1e-6)
            # One successor (the next option's start) and one terminal flag for the option.
            for name in ("next_obs", "terminal"):
                assert np.all(rows[name][opt] == rows[name][opt[0]])
            # Without an episode end in between, next_obs is where the next option starts.
            last_t = rows["t"][opt[-1]]
            if k + 1 < len(options) and rows["terminal"][opt[-1]] == 0 and (last_t + 1) % 20:
                np.testing.assert_allclose(
                    rows["next_obs"][opt[0]], rows["obs"][options[k + 1][0]], atol=1e-6
                )


def test_evaluation_uses_fixed_seeds(multi):
    # The driver's compiled evaluation, called again with other keys: the same episodes.
    result, _ = multi
    mr, e = result.multirun, result.config.run.eval_episodes
    trainer = mr.trainer
    first = mr.eval_call(result.state, jax.random.PRNGKey(1))
    second = mr.eval_call(result.state, jax.random.PRNGKey(2))
    for key in ("return", "score", "length", "subset"):
        assert first[key].shape == (2, e)
        np.testing.assert_array_equal(first[key], second[key])
        np.testing.assert_array_equal(first[key], result.evaluation[key])
    assert np.all(first["length"] >= 1) and np.all(first["length"] <= 20)
    assert np.all(np.isfinite(first["return"])) and np.all(np.isfinite(first["score"]))
    # Episode e's seed does not depend on how many episodes are evaluated.
    np.testing.assert_array_equal(trainer.eval_keys(50)[:2], trainer.eval_keys(2))
    # The same seeds for every trainer (and method): a function of EVAL_SEED only.
    base = jax.random.PRNGKey(EVAL_SEED)
    np.testing.assert_array_equal(trainer.eval_keys(2)[1], jax.random.fold_in(base, 1))


def test_make_train_returns_the_three_pieces(skill_dir):
    from hsdjax.train.hsd3 import make_train

    skill = load_skill(skill_dir)
    init_fn, chunk_fn, evaluate_fn = make_train(preset("smoke"), skill)
    # Each is a method of one trainer (for the smoke preset and this skill), ready for jax.jit
    assert init_fn.__self__ is chunk_fn.__self__ is evaluate_fn.__self__
    names = (init_fn.__name__, chunk_fn.__name__, evaluate_fn.__name__)
    assert names == ("init", "chunk", "evaluate")
    trainer = make_trainer(preset("smoke"), skill)
    assert trainer.obs_size == 3 + trainer.env.spec.proprio_size  # hurdles S^+ is 3 numbers


def test_playback_replays_the_evaluation_and_names_the_options(multi):
    # The replay of the run's evaluation episodes has their numbers (final_evaluation.json),
    # and labels each step with the goal space of the option it executes: pi_f chooses every c
    # steps (and when an episode starts), so labels change only there, and the first is the
    # evaluation's recorded first choice. (Loading a run from its directory alone is tested
    # with flat SAC's; here the fixture's own programs and evaluation states serve.)
    from hsdjax.train import playback

    result, out = multi
    final = json.loads((out / "final_evaluation.json").read_text())
    iteration = result.config.run.iterations
    run = playback.LoadedRun(out, result.config, result.multirun, result.state, iteration)
    c, names = result.config.run.interval, gs.subset_names(WALKER)
    for r in range(2):
        for i in range(result.config.run.eval_episodes):
            ep = playback.record_episode(run, r, i)
            assert ep.length == result.evaluation["length"][r, i]
            assert ep.episode_return == final["return"][r][i] and ep.score == final["score"][r][i]
            assert len(ep.goal_spaces) == ep.length and set(ep.goal_spaces) <= set(names)
            assert ep.goal_spaces[0] == names[result.evaluation["subset"][r, i]]
            for t in range(1, ep.length):
                if t % c:
                    assert ep.goal_spaces[t] == ep.goal_spaces[t - 1], (t, ep.goal_spaces)
            lines = playback.captions(ep)
            assert len(lines) == ep.length + 1 and lines[0].startswith("step 0  return 0")
            assert f"goal space {ep.goal_spaces[-1]}" in lines[-1]
