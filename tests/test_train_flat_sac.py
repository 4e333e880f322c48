"""The flat SAC baseline on the CPU: config checks, one smoke run of walker/hurdles
with forward shaping (replay contents, the shaping term by hand, unshaped metrics), evaluation on
the fixed seeds shared with HSD-3, two independent runs under jax.vmap, and a run stopped by its
time budget and resumed (bitwise the uninterrupted run).

Compiles a handful of small walker programs once for the module (the batched reset, the chunk,
the evaluation rollout, an evaluation without shaping, the vmapped init and chunk); the smoke
preset evaluates as many episodes as it trains environments, so the evaluation's initial states
reuse the reset's compilation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import skip_without_gl

from hsdjax.robots import get_robot
from hsdjax.train import downstream
from hsdjax.train.checkpoint import Checkpointer
from hsdjax.train.flat_sac import (
    EVAL_SEED,
    FAST_COMPILE,
    FlatSACConfig,
    forward_velocity_index,
    make_trainer,
    preset,
)
from hsdjax.train.hsd3 import HSD3Trainer

BONUS = 0.5
EXTRA = 3  # hurdles S^+: 3 numbers, first in the observation
WALKER_QPOS = 8  # S^p starts with the walker's qpos without rootx (9 - 1) ...
ROOTX_DOF = 1  # ... then qvel: rootz, rootx, rooty, legs; the torso's x velocity is qvel[1]
EPISODE = 12  # episode length of the smoke run (the preset: 20): falls and time limits occur


# -- configuration (nothing compiles) ----------------------------------------------------------


def test_presets():
    walker, humanoid = preset("paper"), preset("paper", robot="humanoid")
    # The published sizes per robot (tests/test_presets.py pins the learning rates).
    assert (walker.num_envs, walker.samples_per_iter, walker.updates_per_iter) == (1, 50, 50)
    assert (walker.batch_size, walker.buffer_size, walker.warmup_samples) == (256, 10**6, 1000)
    assert (humanoid.num_envs, humanoid.samples_per_iter, humanoid.batch_size) == (5, 500, 512)
    assert (humanoid.buffer_size, humanoid.warmup_samples) == (2 * 10**6, 10**4)
    assert walker.total_samples == 5 * 10**6 and humanoid.total_samples == 5 * 10**7
    # The defaults are the published walker_sac config.
    default = FlatSACConfig()
    assert (default.actor_lr, default.alpha_lr, default.total_samples) == (3e-4, 1e-4, 10**7)
    assert default.forward_bonus == 0.0 and default.hidden == 256 and default.depth == 4
    assert preset("parallel").num_envs == 64
    assert json.loads(json.dumps(preset("smoke").to_json()))["env_overrides"] == {
        "episode_length": 20
    }


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(name="nope"), "unknown preset 'nope'"),
        (dict(robot="cheetah"), "unknown robot 'cheetah'"),
        (dict(task="pretrain"), "unknown task 'pretrain'"),
        (dict(nope=1), r"unknown config field\(s\) \['nope'\]"),
        (dict(num_envs=-1), "num_envs=-1"),
        (dict(batch_size=0), "batch_size=0"),
        (dict(warmup_samples=-5), "warmup_samples=-5"),
        (dict(iterations=2.5), "iterations=2.5"),
        (dict(batch_size=64, buffer_size=32), "batch_size=64 exceeds buffer_size=32"),
        (dict(storage_dtype="float16"), "storage_dtype='float16'"),
        (dict(forward_bonus=math.inf), "forward_bonus=inf"),
        (dict(actor_lr=-1.0), "actor_lr"),
        (dict(eval_every=4), "eval_every=4 must be 0 or a multiple of chunk_iterations=3"),
    ],
)
def test_config_errors_name_the_bad_value(kwargs, match):
    kwargs = dict(kwargs)
    name = kwargs.pop("name", "smoke")
    with pytest.raises(ValueError, match=match):
        preset(name, **kwargs)


def test_make_trainer_validates_first():
    with pytest.raises(ValueError, match="unknown task 'pretrain'"):
        make_trainer(FlatSACConfig(task="pretrain"))
    with pytest.raises(ValueError, match="buffer_size=8"):
        make_trainer(FlatSACConfig(batch_size=16, buffer_size=8))


def test_forward_velocity_index():
    # S^p = [qpos without global position, qvel, forces]: Walker rootx is dof 1 (after rootz),
    # the Humanoid's free joint starts at dof 0 (28 qpos - x, y = 26).
    assert forward_velocity_index(get_robot("walker")) == WALKER_QPOS + ROOTX_DOF
    assert forward_velocity_index(get_robot("humanoid")) == 26


# -- a smoke run with shaping -------------------------------------------------------------------


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    """Two seeds of the smoke preset with shaping, vmapped in one program by the driver."""
    out = tmp_path_factory.mktemp("flat_sac_run")
    config = downstream.make_config(
        "sac", preset="smoke", seeds=2, forward_bonus=BONUS,
        env_overrides=(("episode_length", EPISODE),),
    )  # fmt: skip
    assert config.run.num_envs == config.run.eval_episodes  # one reset compilation for both
    with contextlib.redirect_stdout(io.StringIO()):
        result = downstream.train(config, out_dir=out, compiler_options=FAST_COMPILE)
    return result, out


@pytest.fixture(scope="module")
def run(multi):
    """The first seed alone."""
    result, out = multi
    return result.run(0), out


def _rows(result) -> dict[str, np.ndarray]:
    rb = result.state.replay
    size = int(rb.size)
    assert 0 < size < rb.capacity  # no wrap-around: rows are in insertion order
    return {k: np.asarray(v)[:size] for k, v in rb.data.items()}


def test_smoke_run_is_finite(run):
    result, out = run
    cfg = result.config
    assert int(result.state.iteration) == cfg.iterations
    assert int(result.state.samples) == cfg.total_samples == 48
    assert int(result.state.replay.size) == cfg.total_samples  # every step is one transition
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [3, 6]
    names = [
        "train/reward_per_step", "train/episodes", "train/episode_return_mean",
        "train/episode_score_mean", "train/falls", "train/terminals", "learn/iterations",
        "learn/critic_loss", "learn/actor_loss", "learn/alpha", "learn/entropy", "learn/q_mean",
        "eval/return_mean", "eval/score_mean",
    ]  # fmt: skip
    for r in records:
        assert "nonfinite_metrics" not in r
        assert set(names) <= set(r)
        for k, v in r.items():
            assert isinstance(v, int | float) and math.isfinite(v), (k, v)
    # Warm-up is 16 samples = the first two iterations; the first updates after the second.
    assert records[0]["learn/iterations"] == 2 and records[1]["learn/iterations"] == 3
    assert records[-1]["learn/critic_loss"] > 0
    for leaf in jax.tree.leaves(jax.device_get(result.state.agent)):
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf))
    final = json.loads((out / "final_evaluation.json").read_text())
    assert np.shape(final["return"]) == (2, cfg.eval_episodes) and final["eval_seed"] == EVAL_SEED


def test_replay_holds_the_steps_in_order(run):
    result, _ = run
    n = result.config.num_envs
    rows = _rows(result)
    for name, x in rows.items():
        if np.issubdtype(x.dtype, np.floating):
            assert np.all(np.isfinite(x)), name
    steps = result.config.total_samples // n
    np.testing.assert_array_equal(rows["t"], np.repeat(np.arange(steps), n))
    np.testing.assert_array_equal(rows["env"], np.tile(np.arange(n), steps))
    assert np.all(np.abs(rows["action"]) <= 1.0)
    # Within an episode, s' of one step is s of the next. A time-limit end (12 steps after the
    # episode's start) is not terminal and keeps the true s' (bootstrapped), not the reset's
    # observation; falls are terminal (task reward -1).
    assert np.all(rows["task_reward"][rows["terminal"] > 0] == -1.0)
    time_limits = 0
    for e in range(n):
        idx = np.flatnonzero(rows["env"] == e)
        length = 0
        for i, j in zip(idx[:-1], idx[1:], strict=True):
            length += 1
            if rows["terminal"][i] > 0:
                length = 0
            elif length == EPISODE:
                length, time_limits = 0, time_limits + 1
                assert not np.allclose(rows["next_obs"][i], rows["obs"][j], atol=1e-3)
            else:
                np.testing.assert_allclose(rows["next_obs"][i], rows["obs"][j], atol=1e-6)
    assert time_limits >= 1 and np.any(rows["terminal"] > 0)


def test_unique_states_count_the_distinct_simhash_codes_of_the_visited_states(multi):
    """Appendix F.3's count against numpy: every state an action was taken in is a stored
    transition's obs, so the count is the number of distinct codes among them."""
    result, out = multi
    counts = []
    for r in (0, 1):
        one = result.run(r)
        rows, counter = _rows(one), one.state.states_seen
        a = np.asarray(counter.projection, np.float64)
        assert a.shape == (one.config.simhash_bits, rows["obs"].shape[1])
        bits = (rows["obs"].astype(np.float64) @ a.T) > 0
        codes = (bits * (2 ** np.arange(a.shape[0]))).sum(axis=1)
        counts.append(int(counter.unique()))
        assert counts[-1] == len(set(codes.tolist())) > 1
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["train/unique_states"] == pytest.approx(np.mean(counts))  # over the seeds


def test_forward_bonus_by_hand(run):
    result, _ = run
    rows = _rows(result)
    # Stored reward = task reward + bonus * torso x velocity after the step, read from s'
    # (S^p holds qvel; rootx is qvel[1]).
    velocity = rows["next_obs"][:, EXTRA + WALKER_QPOS + ROOTX_DOF]
    shaping = rows["reward"] - rows["task_reward"]
    np.testing.assert_allclose(shaping, BONUS * velocity, rtol=1e-5, atol=1e-6)
    assert np.max(np.abs(shaping)) > 1e-3
    # The same from the physics: the last step of each environment that did not reset after it
    # reached the final state's data.qvel.
    envs = jax.device_get(result.state.envs)
    n = result.config.num_envs
    checked = 0
    for e in range(n):
        if envs.reset[e] == 0:
            last = rows["t"].size - n + e
            assert rows["env"][last] == e
            np.testing.assert_allclose(
                shaping[last], BONUS * envs.data.qvel[e, ROOTX_DOF], rtol=1e-5, atol=1e-6
            )
            checked += 1
    assert checked >= 1


def test_training_metrics_are_unshaped(multi):
    # The first chunk's record (the first 3 iterations' rows), averaged over the two seeds as the
    # driver does.
    result, out = multi
    first = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    task, shaping = [], []
    for r in range(2):
        rows = _rows(result.run(r))
        in_chunk = rows["t"] < 3 * result.config.run.steps_per_iter
        task.append(rows["task_reward"][in_chunk].mean())
        shaping.append((rows["reward"] - rows["task_reward"])[in_chunk].mean())
    np.testing.assert_allclose(first["train/reward_per_step"], np.mean(task), atol=1e-6)
    np.testing.assert_allclose(
        first["train/forward_bonus_per_step"], np.mean(shaping), rtol=1e-4, atol=1e-6
    )


def test_evaluation_uses_the_fixed_seeds(multi):
    # The driver's compiled evaluation, called again with other keys: the same episodes.
    result, _ = multi
    mr, e = result.multirun, result.config.run.eval_episodes
    first = mr.eval_call(result.state, jax.random.PRNGKey(1))
    second = mr.eval_call(result.state, jax.random.PRNGKey(2))
    for key in ("return", "score", "length"):
        assert first[key].shape == (2, e)
        np.testing.assert_array_equal(first[key], second[key])
        np.testing.assert_array_equal(first[key], result.evaluation[key])
    assert np.all(first["length"] >= 1) and np.all(first["length"] <= EPISODE)
    # Episode i starts from reset(fold_in(PRNGKey(EVAL_SEED), i)), HSD-3's convention.
    trainer = mr.trainer
    base = jax.random.PRNGKey(EVAL_SEED)
    keys = jnp.stack([jax.random.fold_in(base, i) for i in range(e)])
    np.testing.assert_array_equal(trainer.eval_keys(), keys)
    hsd3_like = types.SimpleNamespace(config=types.SimpleNamespace(eval_episodes=e))
    np.testing.assert_array_equal(HSD3Trainer.eval_keys(hsd3_like), keys)
    np.testing.assert_array_equal(trainer.eval_keys(50)[:e], keys)
    expected = trainer.reset_call(keys)  # the reset compiled for the training envs (same shape)
    for a, b in zip(jax.tree.leaves(mr._eval_states), jax.tree.leaves(expected), strict=True):
        # Two compiled programs may fuse (so round) differently, and the constraint solver's
        # outputs (accelerations, forces) amplify that: equal up to float32 solver tolerance.
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_evaluation_ignores_shaping(multi):
    result, _ = multi
    shaped = result.evaluation
    # Hurdles: return = cleared hurdles - 1 after a fall (the only early end of an episode).
    fell = shaped["length"] < EPISODE
    np.testing.assert_array_equal(shaped["return"], shaped["score"] - fell)
    # With shaping in the returns they would carry 0.5 * velocity terms: not whole numbers.
    assert np.all(shaped["return"] == np.round(shaped["return"]))


# -- independent runs under vmap ---------------------------------------------------------------


def test_vmapped_runs_are_independent(multi):
    result, _ = multi
    states = result.state
    np.testing.assert_array_equal(np.asarray(states.replay.size), [48, 48])
    np.testing.assert_array_equal(np.asarray(states.samples), [48, 48])
    rows = jax.device_get(states.replay.data)
    assert not np.allclose(rows["obs"][0, :16], rows["obs"][1, :16])
    assert not np.allclose(rows["action"][0, :16], rows["action"][1, :16])
    actor = jax.tree.leaves(jax.device_get(states.agent.actor_params))
    assert all(not np.allclose(a[0], a[1]) for a in actor)
    # Run r of the program started from its own seed's environments (run.seed + r).
    trainer = result.multirun.trainer
    for r, spec in enumerate(result.config.runs()):
        first = trainer.reset_call(trainer.env_keys(jax.random.PRNGKey(spec["seed"])))
        # (vmapped and single-run programs differ by float rounding, not by seed: 1e-3.)
        np.testing.assert_allclose(rows["obs"][r, 0, EXTRA:], first.obs.proprio[0], atol=1e-3)


# -- checkpoint and resume ---------------------------------------------------------------------


def _leaves(tree) -> list[tuple[str, np.ndarray]]:
    out = []
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        out.append((jax.tree_util.keystr(path), np.asarray(x)))
    return out


def _differing(a, b) -> list[str]:
    la, lb = _leaves(a), _leaves(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    return [p for (p, x), (_, y) in zip(la, lb, strict=True)
            if not np.array_equal(x, y, equal_nan=True)]  # fmt: skip


def _iterations(path) -> list[int]:
    return [json.loads(line)["iteration"] for line in path.read_text().splitlines()]


def _stopped_after_one_chunk(multi, out):
    """The same run in `out`, stopped by its time budget after the first chunk (iteration 3)."""
    result, _ = multi
    budget = dataclasses.replace(result.config, time_budget_min=1e-9)  # out of time at once
    first = downstream.train(budget, out_dir=out, progress=False, multirun=result.multirun)
    chunk = result.config.run.chunk_iterations
    assert chunk < result.config.run.iterations
    np.testing.assert_array_equal(np.asarray(first.state.iteration), [chunk, chunk])
    assert Checkpointer(out / "checkpoints").latest_step() == chunk
    return first


def test_resume_matches_uninterrupted_run(multi, tmp_path):
    result, full_out = multi
    out = tmp_path / "split"
    _stopped_after_one_chunk(multi, out)
    rest = downstream.train(result.config, out_dir=out, resume=True, progress=False,
                            multirun=result.multirun)  # fmt: skip
    assert _differing(result.state, rest.state) == []
    np.testing.assert_array_equal(np.asarray(rest.state.iteration), [6, 6])
    assert rest.evaluations == [result.evaluations[-1]]
    # The split run's logs are the uninterrupted run's: one record per chunk, no line repeated.
    for name in ("metrics.jsonl", "evaluations.jsonl"):
        assert _iterations(out / name) == _iterations(full_out / name) == [3, 6]
    ev = [json.loads(line) for line in (out / "evaluations.jsonl").read_text().splitlines()]
    full = [json.loads(x) for x in (full_out / "evaluations.jsonl").read_text().splitlines()]
    assert ev == full
    final = json.loads((out / "final_evaluation.json").read_text())
    assert not final["stopped_by_time_budget"] and final["return"] == full[-1]["return"]


@pytest.mark.parametrize("field", ["replay", "key"])
def test_resume_without_restoring_a_part_ends_elsewhere(multi, tmp_path, monkeypatch, field):
    # The comparison above can fail: a resume that took `field` from a fresh run instead of the
    # checkpoint does not reach the uninterrupted run's agent.
    result, _ = multi
    out = tmp_path / "split"
    _stopped_after_one_chunk(multi, out)
    restore = Checkpointer.restore

    def partial(self, template):
        return restore(self, template).replace(**{field: getattr(template, field)})

    monkeypatch.setattr(Checkpointer, "restore", partial)
    rest = downstream.train(result.config, out_dir=out, resume=True, progress=False,
                            multirun=result.multirun)  # fmt: skip
    differing = _differing(result.state, rest.state)
    assert any(p.startswith(".agent") for p in differing), differing


# -- playback (hsdjax render --run) --------------------------------------------------------------


@pytest.mark.usefixtures("compilation_cache")  # the CLI's programs are the test's
def test_playback_replays_the_evaluated_episodes(multi, tmp_path, capsys):
    from hsdjax.cli import main
    from hsdjax.train import playback

    result, out = multi
    final = json.loads((out / "final_evaluation.json").read_text())
    run = playback.load_run(out, compiler_options=FAST_COMPILE)  # from disk alone
    assert run.iteration == result.config.run.iterations and run.runs == result.config.runs()
    # All the policy and the evaluation use is restored. The replay is not read: playback holds
    # an empty buffer of the smallest valid size instead of the run's.
    differing = _differing(result.state, run.state)
    assert differing and all(p.startswith(".replay") for p in differing), differing

    def nbytes(tree):
        return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))

    assert nbytes(run.state.replay) < nbytes(result.state.replay) / 10
    e = result.config.run.eval_episodes
    lengths = np.zeros((2, e), int)
    qpos = {}
    for r in range(2):
        for i in range(e):
            ep = playback.record_episode(run, r, i)
            qpos[r, i] = ep.trajectory.qpos
            # The evaluation's own numbers: the recorded episode is the one it scored.
            assert ep.length == result.evaluation["length"][r, i]
            assert ep.episode_return == final["return"][r][i] and ep.score == final["score"][r][i]
            assert ep.ended and len(ep.rewards) == ep.length and len(ep.trajectory) == ep.length + 1
            np.testing.assert_allclose(
                ep.trajectory.qpos[0], run.multirun._eval_states.data.qpos[i]
            )
            lengths[r, i] = ep.length
    assert np.all(lengths >= 1) and np.all(lengths <= EPISODE)
    # Each run acts with its own parameters: the same start, other motions.
    assert not np.allclose(qpos[0, 0], qpos[1, 0]) and not np.allclose(qpos[0, 1], qpos[1, 1])
    for kwargs, match in [
        (dict(run_index=2), r"run_index=2 must be one of 0..1 \(2 runs in"),
        (dict(episode=-1), rf"episode=-1 must be one of 0..{e - 1} \({e} evaluation episodes"),
    ]:
        with pytest.raises(ValueError, match=match):
            playback.record_episode(run, **kwargs)
    with pytest.raises(ValueError, match="no checkpoint in"):
        playback.load_run(tmp_path)

    # The command line, on the shortest episode.
    r, i = np.unravel_index(np.argmin(lengths), lengths.shape)
    skip_without_gl()
    png = tmp_path / "episode.png"
    args = ["render", "--run", str(out), "--run-index", str(r), "--episode", str(i),
            "--out", str(png), "--width", "64", "--height", "48"]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert f"run {r} (seed {r}), evaluation episode {i}" in printed
    assert f"return {final['return'][r][i]:g}" in printed and f"{lengths[r, i]} steps" in printed
    from PIL import Image

    assert Image.open(png).size == (64 * 6, 48)
    with pytest.raises(SystemExit) as e:  # a usage error: argparse's status and one line
        main([*args, "--task", "stairs"])
    assert e.value.code == 2 and "--task comes from the run" in capsys.readouterr().err
