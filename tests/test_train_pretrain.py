"""Skill pre-training driver end to end on the CPU: the smoke preset, checkpoint/resume, the
exported skill, crash safety of checkpoints, config errors, logging and plots.

Three `pretrain` runs (module fixtures) carry most tests: the smoke preset (6 iterations,
checkpoints at 3 and 6), and the same run split in two: 3 iterations, then resumed to 6.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import subprocess
import sys
import textwrap
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import goal_spaces as gs
from hsdjax.agents.skill import load_skill
from hsdjax.train import PRESET_NAMES, SkillPretrainConfig, driver, make_pretrain, preset, pretrain
from hsdjax.train.checkpoint import Checkpointer, supports_partial_restore
from hsdjax.train.logging import RunLogger
from hsdjax.train.pretrain import Pretrainer

NUM_SPACES = 31


# The three runs compile the same functions (the chunk, the evaluation, the state's init).
pytestmark = pytest.mark.usefixtures("compilation_cache")


def _run(config, out_dir, resume=False, trainer=None):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        result = pretrain(config, out_dir=out_dir, resume=resume, progress=True, trainer=trainer)
    return result, buf.getvalue()


def _records(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The smoke preset, uninterrupted: 6 iterations, checkpoints at 3 and 6 (run A)."""
    out = tmp_path_factory.mktemp("smoke")
    config = preset("walker", "smoke")
    assert (config.iterations, config.checkpoint_every, config.chunk_iterations) == (6, 3, 3)
    result, printed = _run(config, out)
    return result, printed, out


@pytest.fixture(scope="module")
def resumed(tmp_path_factory, smoke):
    """Run B: the smoke preset stopped after 3 iterations by a time budget of ~0 (the first
    chunk exceeds it), then resumed up to 6 without one, checkpointing every 6. Both reuse run
    A's compiled programs (its trainer), as a resume in the same process would."""
    out = tmp_path_factory.mktemp("resumed")
    trainer = smoke[0].trainer
    first, _ = _run(preset("walker", "smoke", time_budget_min=1e-9), out, trainer=trainer)
    first_final = json.loads((out / "final_evaluation.json").read_text())
    first_skill = (out / "skill" / "skill.json").exists()
    ckpt = Checkpointer(out / "checkpoints")
    assert ckpt.latest_step() == 3
    ckpt.close()
    # Resumed with another checkpoint interval (the one config change besides the run's
    # length that --resume accepts): saves at 6 only.
    second, printed = _run(preset("walker", "smoke", checkpoint_every=6), out, resume=True,
                           trainer=trainer)  # fmt: skip
    return first, second, printed, out, first_final, first_skill


# -- the smoke run ---------------------------------------------------------------------------


def test_smoke_run_outputs(smoke):
    result, printed, out = smoke
    assert int(result.state.iteration) == 6
    assert int(result.state.samples) == 6 * result.config.samples_per_iter
    assert json.loads((out / "config.json").read_text()) == result.config.to_json()

    records = _records(out)
    assert [r["iteration"] for r in records] == [3, 6]
    assert [r["samples"] for r in records] == [48, 96]
    for r in records:
        for k, v in r.items():
            assert isinstance(v, int | float) and math.isfinite(v), (k, v)
        assert sum(k.startswith("eval_success/") for k in r) == NUM_SPACES
        assert sum(k.startswith("controllability/") for k in r) == NUM_SPACES
    assert records[-1]["learn/critic_loss"] > 0  # updates ran after the 32 warm-up samples
    assert list((out / "tb").glob("events.out.tfevents.*"))
    # One progress line per record.
    lines = [line for line in printed.splitlines() if line.startswith("[walker/smoke]")]
    assert len(lines) == 2 and "it 6/6" in lines[-1] and "ETA" in lines[-1], printed

    final = json.loads((out / "final_evaluation.json").read_text())
    assert final["iteration"] == 6 and final["samples"] == 96
    assert final["goal_spaces"] == list(gs.subset_names(gs.walker_goal_space()))
    for key in ("success", "controllability"):
        assert len(final[key]) == NUM_SPACES
        assert all(0.0 <= v <= 1.0 for v in final[key]), final[key]
    assert all(math.isfinite(v) and v >= 0 for v in final["final_distance"])
    np.testing.assert_allclose(final["success"], result.evaluation["success"])
    assert final["machine"]["platform"] == "cpu" and final["machine"]["jax"] == jax.__version__

    ckpt = Checkpointer(out / "checkpoints")
    assert ckpt.latest_step() == 6
    assert ckpt.saved_config() == json.loads(json.dumps(result.config.to_json()))
    ckpt.close()
    assert sorted(p.name for p in (out / "checkpoints").iterdir() if p.name.isdigit()) == [
        "3",
        "6",
    ]


def test_losses_nan_free(smoke):
    _, _, out = smoke
    records = _records(out)
    learn = [k for k in records[0] if k.startswith("learn/")]
    assert {"learn/critic_loss", "learn/actor_loss", "learn/reach_loss", "learn/alpha"} <= set(
        learn
    )
    for r in records:
        for k in learn:
            assert r[k] is not None and math.isfinite(r[k]), (r["iteration"], k, r[k])
    result = smoke[0]
    for leaf in jax.tree.leaves((result.state.sac, result.state.reach)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def test_reachability_target_samples_the_next_action(smoke):
    # R's TD target bootstraps from R_target(s', a') with a' ~ pi(s') (the published sacmt), so
    # the update depends on the key; the mean action would make every key give the same update.
    result, _, _ = smoke
    trainer = make_pretrain(result.config, devices=jax.devices()[:1])
    ts = result.state
    size = ts.replay.data["obs"].shape[-1]
    rng = np.random.default_rng(0)
    batch = {
        "obs": jnp.asarray(rng.normal(size=(32, size)), jnp.float32),
        "next_obs": jnp.asarray(rng.normal(size=(32, size)), jnp.float32),
        "action": jnp.asarray(rng.uniform(-1, 1, (32, trainer.env.spec.action_size)), jnp.float32),
        "reached": jnp.zeros(32),
        "goal_done": jnp.zeros(32),
    }
    # the update averages gradients over the data-parallel axis: give it one of size 1
    update = jax.jit(jax.vmap(trainer.reach_update, in_axes=None, axis_size=1, axis_name="data"))
    losses = [
        float(update(ts.reach, ts.sac.actor_params, batch, jax.random.key(k))[1][0])
        for k in (0, 1, 0)
    ]
    assert losses[0] == losses[2] and losses[0] != losses[1], losses


def test_exported_skill(smoke):
    result, _, out = smoke
    skill = load_skill(out / "skill")
    trainer = make_pretrain(result.config)
    spec = trainer.env.spec
    cfg = skill.config
    assert cfg["robot"] == "walker"
    assert cfg["train_config"] == json.loads(json.dumps(result.config.to_json()))
    assert cfg["network"]["obs_size"] == spec.observation_size == skill.obs_size
    assert cfg["network"]["action_size"] == spec.action_size == skill.action_size
    assert (cfg["network"]["hidden"], cfg["network"]["depth"]) == (32, 4)
    assert cfg["env_config"]["horizon"] == 8
    assert cfg["env_spec"]["extra_layout"] == [[n, s] for n, s in spec.extra_layout]
    subsets = cfg["goal_space"]["subsets"]
    assert len(subsets) == NUM_SPACES
    assert [s["name"] for s in subsets] == list(gs.subset_names(trainer.env.goal_space))
    assert [tuple(s["features"]) for s in subsets] == list(
        gs.subset_features(trainer.env.goal_space)
    )
    assert skill.goal_space.names == trainer.env.goal_space.names
    np.testing.assert_array_equal(skill.goal_space.subsets, trainer.env.goal_space.subsets)

    params = result.state.sac.actor_params
    for obs in (jnp.zeros((1, skill.obs_size)), jnp.linspace(-1, 1, skill.obs_size)[None]):
        mean, _ = trainer.sac.actor.apply(params, obs)
        expected = np.tanh(np.asarray(mean))
        np.testing.assert_allclose(np.asarray(skill.act(obs)), expected, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(
            np.asarray(jax.jit(skill.act)(obs)), expected, rtol=1e-5, atol=1e-6
        )
    jax.tree.map(np.testing.assert_array_equal, skill.params, jax.device_get(params))


def test_load_skill_errors(tmp_path):
    with pytest.raises(ValueError, match="no exported skill"):
        load_skill(tmp_path)
    (tmp_path / "skill.json").write_text("{}")
    (tmp_path / "policy.msgpack").write_bytes(b"")
    with pytest.raises(ValueError, match="not an hsdjax skill"):
        load_skill(tmp_path)


def test_plot_run(smoke, tmp_path):
    pytest.importorskip("matplotlib")
    from hsdjax.train.plots import plot_run

    _, _, out = smoke
    png = plot_run(out, tmp_path / "curves.png")
    data = png.read_bytes()
    assert len(data) > 10_000 and data[:8] == b"\x89PNG\r\n\x1a\n"
    curves = json.loads((tmp_path / "curves.json").read_text())
    assert len(curves["eval"]["goal_spaces"]) == NUM_SPACES
    assert len(curves["eval"]["success"]) == len(curves["eval"]["controllability"]) == NUM_SPACES
    assert curves["eval"]["samples"] == curves["train"]["samples"] == [48, 96]


def test_plot_run_without_eval_records(tmp_path):
    pytest.importorskip("matplotlib")
    from hsdjax.train.plots import plot_run

    lines = [
        {"iteration": i, "samples": 16 * i, "train/reward_per_step": -0.1 * i,
         "learn/critic_loss": None if i == 2 else 1.0 / i}
        for i in (1, 2, 3)
    ]  # fmt: skip
    text = "".join(json.dumps(r) + "\n" for r in lines) + '{"iteration": 4, "sam'  # cut short
    (tmp_path / "metrics.jsonl").write_text(text)
    png = plot_run(tmp_path)
    assert png == tmp_path / "curves.png" and png.stat().st_size > 0
    curves = json.loads((tmp_path / "curves.json").read_text())
    assert curves["eval"] is None
    assert curves["train"]["critic_loss"] == [1.0, None, 1.0 / 3]
    with pytest.raises(ValueError, match="metrics.jsonl"):
        plot_run(tmp_path / "nothing_here")


# -- checkpoint and resume ------------------------------------------------------------------


def test_resume_matches_uninterrupted_run(smoke, resumed):
    a = smoke[0].state
    first, second, printed, out, _, _ = resumed
    b = second.state
    assert int(first.state.iteration) == 3
    assert int(b.iteration) == int(a.iteration) == 6
    assert int(b.samples) == int(a.samples)

    def close(x, y):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_allclose(x.astype(np.float64), y.astype(np.float64), rtol=1e-6, atol=1e-7)

    jax.tree.map(close, a.sac, b.sac)  # every SACState leaf: params, targets, optimizers, alpha
    jax.tree.map(close, a.reach, b.reach)
    jax.tree.map(close, a.replay, b.replay)  # contents, write position and size
    assert b.replay.size.tolist() == [96]  # one write pointer per device; one device here
    np.testing.assert_array_equal(a.key, b.key)
    jax.tree.map(close, a.envs, b.envs)

    records = _records(out)
    assert [r["iteration"] for r in records] == [3, 6]  # appended by the resumed run
    rec_a = _records(smoke[2])[-1]
    for k, v in records[-1].items():
        if k.startswith(("learn/", "train/", "eval")) or k.startswith("controllability/"):
            assert math.isclose(v, rec_a[k], rel_tol=1e-5, abs_tol=1e-6), (k, v, rec_a[k])
    # The resumed call trained only the remaining chunk: one progress line, for iteration 6
    # (a resume that ignored the checkpoint and trained from 0 would end in the same state).
    lines = [line for line in printed.splitlines() if line.startswith("[walker/smoke]")]
    assert len(lines) == 1 and "it 6/6" in lines[0] and "(100%)" in lines[0], printed
    assert load_skill(out / "skill").config["train_config"]["iterations"] == 6


def test_time_budget_stops_after_the_chunk_that_exceeds_it(resumed):
    # Run B's first part: a budget of ~0 is exceeded by the first chunk (3 of 6 iterations); the
    # run stops there and still evaluates, checkpoints (see the fixture) and exports.
    first, _, _, _, first_final, first_skill = resumed
    assert int(first.state.iteration) == 3 and first.config.iterations == 6
    assert first_final["iteration"] == 3 and first_final["stopped_by_time_budget"] is True
    assert first_skill


def test_resume_refuses_other_config(resumed, monkeypatch):
    out = resumed[3]
    # Only the saved config is compared before restoring: skip building the state.
    monkeypatch.setattr(Pretrainer, "init", lambda self, key: None)
    with pytest.raises(ValueError, match=r"different configuration.*batch_size"):
        pretrain(preset("walker", "smoke", batch_size=16), out_dir=out, resume=True)
    # Fewer iterations than it has done: nothing to train, and config.json is left as it was.
    saved = (out / "config.json").read_text()
    with pytest.raises(ValueError, match="already at iteration 6, past --iterations 3"):
        pretrain(preset("walker", "smoke", iterations=3), out_dir=out, resume=True)
    assert (out / "config.json").read_text() == saved


def test_non_finite_parameters_are_not_checkpointed_or_exported(smoke, tmp_path, monkeypatch):
    # Poison the parameters the driver hands back (host side: nothing compiles again).
    chunks = driver.chunks

    def poisoned(*args, **kwargs):
        for state, done in chunks(*args, **kwargs):
            bad = jax.tree.map(lambda x: x * jnp.nan, state.sac.actor_params)
            yield state.replace(sac=state.sac.replace(actor_params=bad)), done

    monkeypatch.setattr(driver, "chunks", poisoned)
    with pytest.raises(FloatingPointError, match="non-finite parameters at iteration 3"):
        _run(preset("walker", "smoke"), tmp_path, trainer=smoke[0].trainer)
    assert Checkpointer(tmp_path / "checkpoints").latest_step() is None
    assert not (tmp_path / "skill" / "skill.json").exists()


def test_trainer_of_another_configuration_is_refused(smoke, tmp_path):
    with pytest.raises(ValueError, match=r"another configuration \(fields \['batch_size'\]\)"):
        pretrain(preset("walker", "smoke", batch_size=16), out_dir=tmp_path,
                 trainer=smoke[0].trainer)  # fmt: skip
    assert not (tmp_path / "checkpoints").exists()  # refused before anything ran


def test_resume_without_checkpoint_raises(tmp_path, monkeypatch):
    monkeypatch.setattr(Pretrainer, "init", lambda self, key: None)
    with pytest.raises(ValueError, match="no checkpoint"):
        pretrain(preset("walker", "smoke"), out_dir=tmp_path / "empty", resume=True)
    with pytest.raises(ValueError, match="no checkpoint"):
        pretrain(preset("walker", "smoke"), out_dir=None, resume=True)


def test_checkpoint_layout_of_train_state(smoke, tmp_path):
    """The real TrainState (mjx.Data with zero-size arrays, bool, uint32 keys) round-trips."""
    state = smoke[0].state
    ckpt = Checkpointer(tmp_path)
    ckpt.save(6, state, {"x": 1})
    ckpt.wait()
    restored = ckpt.restore(state)
    ckpt.close()
    assert jax.tree.structure(restored) == jax.tree.structure(state)

    def same(x, y):
        assert isinstance(y, jax.Array) and x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    jax.tree.map(same, state, restored)


# -- checkpoint crash safety (small pytrees: no MJX) ------------------------------------------


def _tree(v: float):
    return {
        "w": jnp.full((4, 3), v, jnp.float32),
        "h": jnp.full((5,), v, jnp.bfloat16),
        "key": jax.random.PRNGKey(int(v)),
        "flag": jnp.array([True, False]),
        "empty": jnp.zeros((2, 0), jnp.float32),
        "step": jnp.asarray(int(v), jnp.int32),
    }


def _value(tree) -> float:
    return float(np.asarray(tree["w"])[0, 0])


def _save_steps(directory, steps):
    ckpt = Checkpointer(directory)
    for s in steps:
        ckpt.save(s, _tree(float(s)), {"step": s, "nested": {"t": [1, 2]}})
    ckpt.wait()
    ckpt.close()


def test_checkpointer_roundtrip_and_retention(tmp_path):
    assert Checkpointer(tmp_path / "none").latest_step() is None
    with pytest.raises(ValueError, match="no checkpoint"):
        Checkpointer(tmp_path / "none").restore(_tree(0.0))
    _save_steps(tmp_path, [1, 2, 3])
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.isdigit()) == ["2", "3"]  # keep 2
    ckpt = Checkpointer(tmp_path)
    assert ckpt.latest_step() == 3
    assert ckpt.saved_config() == {"step": 3, "nested": {"t": [1, 2]}}
    restored = ckpt.restore(_tree(0.0))
    assert ckpt.restored_step == 3
    for k, x in _tree(3.0).items():
        assert restored[k].dtype == x.dtype and restored[k].shape == x.shape
        np.testing.assert_array_equal(np.asarray(restored[k]), np.asarray(x))
    with pytest.raises(ValueError, match="does not match"):
        ckpt.restore({**_tree(0.0), "w": jnp.zeros((4, 4))})
    with pytest.raises(ValueError, match="does not match"):
        ckpt.restore({**_tree(0.0), "extra": jnp.zeros(2)})
    ckpt.close()


@pytest.mark.skipif(not supports_partial_restore(), reason="orbax cannot restore a subset")
def test_checkpointer_restore_can_skip_leaves(tmp_path):
    """A skipped leaf is not read: the template's shape (here smaller) comes back as zeros,
    and every other leaf as saved; the other leaves' layout is still checked."""
    _save_steps(tmp_path, [4])
    ckpt = Checkpointer(tmp_path)
    template = {**_tree(0.0), "w": jnp.ones((1, 3), jnp.float32)}
    restored = ckpt.restore(template, skip=lambda name: name == "w")
    assert restored["w"].shape == (1, 3) and not np.asarray(restored["w"]).any()
    for k, x in _tree(4.0).items():
        if k != "w":
            assert isinstance(restored[k], jax.Array)
            assert restored[k].dtype == x.dtype and restored[k].shape == x.shape
            np.testing.assert_array_equal(np.asarray(restored[k]), np.asarray(x))
    # The message names the leaf that differs, not the skipped one.
    with pytest.raises(ValueError, match=r"does not match.* 1 leaves differ.*e\.g\. h: "):
        ckpt.restore({**template, "h": jnp.zeros((6,), jnp.bfloat16)}, skip=lambda n: n == "w")
    with pytest.raises(ValueError, match="does not match"):
        ckpt.restore({**template, "extra": jnp.zeros(2)}, skip=lambda n: n == "w")
    ckpt.close()


def test_checkpointer_save_copies_before_returning(tmp_path):
    """The caller may free (donate) the state right after `save` returns."""
    ckpt = Checkpointer(tmp_path)
    tree = _tree(7.0)
    ckpt.save(7, tree, {})
    for leaf in jax.tree.leaves(tree):
        leaf.delete()
    ckpt.wait()
    assert _value(ckpt.restore(_tree(0.0))) == 7.0
    ckpt.close()


def test_checkpointer_ignores_leftover_temporary_directory(tmp_path):
    _save_steps(tmp_path, [3, 6])
    # What a run killed mid-save leaves behind: orbax's temporary directory of step 9.
    tmp = tmp_path / "9.orbax-checkpoint-tmp-1734112233445566"
    (tmp / "state").mkdir(parents=True)
    (tmp / "state" / "junk").write_bytes(b"\0" * 100)
    ckpt = Checkpointer(tmp_path)
    assert ckpt.latest_step() == 6
    assert _value(ckpt.restore(_tree(0.0))) == 6.0
    # The resumed run saves step 9 again; orbax removes the leftover (asynchronously, from
    # opening the directory; at the latest before the next save).
    ckpt.save(9, _tree(9.0), {"step": 9})
    ckpt.wait()
    assert not tmp.exists()
    assert ckpt.latest_step() == 9 and _value(ckpt.restore(_tree(0.0))) == 9.0
    ckpt.close()


def test_checkpointer_in_flight_save_is_neither_counted_nor_damaged(tmp_path):
    # Asked for the latest step while an async save is still writing, the checkpointer must not
    # report that step as damaged (a NaN run's error message asks at its next save).
    ckpt = Checkpointer(tmp_path)
    ckpt.save(3, {"w": jnp.ones((8 * 1024 * 1024,), jnp.float32)}, {"step": 3})  # 32 MB: slow
    in_flight = not (tmp_path / "3").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        latest = ckpt.latest_step()
    assert latest in ((None, 3) if in_flight else (3,))  # it may finish between the two checks
    ckpt.wait()
    assert ckpt.latest_step() == 3
    ckpt.close()


def test_checkpointer_skips_damaged_newest_step(tmp_path):
    _save_steps(tmp_path, [3, 6])
    for p in (tmp_path / "6").iterdir():  # a finalized step emptied afterwards
        subprocess.run(["rm", "-rf", str(p)], check=True)
    ckpt = Checkpointer(tmp_path)
    with pytest.warns(UserWarning, match="incomplete"):
        assert ckpt.latest_step() == 3
    with pytest.warns(UserWarning, match="incomplete"):
        assert ckpt.saved_config()["step"] == 3
    with pytest.warns(UserWarning, match="incomplete"):
        assert _value(ckpt.restore(_tree(0.0))) == 3.0
    # Resuming from step 3 saves step 6 again: it replaces the damaged one.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ckpt.save(6, _tree(66.0), {"step": 66})
        ckpt.wait()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ckpt.latest_step() == 6
        assert _value(ckpt.restore(_tree(0.0))) == 66.0
    ckpt.close()


# orbax's failed read leaves tensorstore callbacks for its closed event loop: noise, not errors.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_checkpointer_falls_back_when_data_is_lost(tmp_path):
    _save_steps(tmp_path, [3, 6])
    data_files = [p for p in (tmp_path / "6" / "state").rglob("*") if p.is_file()]
    data_files = [p for p in data_files if p.parent.name == "d"]
    assert data_files
    for p in data_files:
        p.unlink()
    ckpt = Checkpointer(tmp_path)
    assert ckpt.latest_step() == 6  # looks complete: only reading it fails
    with pytest.warns(UserWarning, match="falling back to step 3"):
        restored = ckpt.restore(_tree(0.0))
    assert _value(restored) == 3.0 and ckpt.restored_step == 3
    ckpt.close()


def test_checkpointer_config_falls_back_when_it_is_damaged(tmp_path):
    # --resume reads the config first: a truncated config of the newest step must not stop it.
    _save_steps(tmp_path, [3, 6])
    files = [p for p in (tmp_path / "6" / "config").rglob("*") if p.is_file()]
    assert files
    for p in files:
        p.write_bytes(p.read_bytes()[: max(1, p.stat().st_size // 2)])
    ckpt = Checkpointer(tmp_path)
    with pytest.warns(UserWarning, match="falling back to step 3"):
        assert ckpt.saved_config()["step"] == 3
    ckpt.close()


def test_checkpointer_survives_kill_during_async_save(tmp_path):
    """A process killed while orbax writes in the background leaves the last step intact."""
    script = textwrap.dedent(
        f"""
        import os, jax.numpy as jnp
        from hsdjax.train.checkpoint import Checkpointer
        def tree(v):
            return {{"w": jnp.full((4, 3), v), **{{f"x{{i}}": jnp.full((1 << 20,), v)
                                                for i in range(24)}}}}
        ckpt = Checkpointer({str(tmp_path)!r})
        ckpt.save(1, tree(1.0), {{"step": 1}})
        ckpt.wait()
        ckpt.save(2, tree(2.0), {{"step": 2}})
        os._exit(0)  # killed before the background write of step 2 finishes
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    template = {"w": jnp.zeros((4, 3)), **{f"x{i}": jnp.zeros((1 << 20,)) for i in range(24)}}
    ckpt = Checkpointer(tmp_path)
    latest = ckpt.latest_step()
    assert latest in (1, 2)
    assert ckpt.saved_config() == {"step": latest}
    assert _value(ckpt.restore(template)) == float(latest)
    if latest == 1:  # the usual outcome: step 2 never left its temporary directory
        ckpt.save(2, jax.tree.map(lambda x: x + 2, template), {"step": 2})  # resumed run
        ckpt.wait()
        assert not list(tmp_path.glob("*.orbax-checkpoint-tmp*"))
        assert ckpt.latest_step() == 2 and _value(ckpt.restore(template)) == 2.0
    ckpt.close()


# -- config errors, before anything compiles ---------------------------------------------------


@pytest.mark.parametrize(
    ("make", "bad"),
    [
        (lambda: preset("walker", "nope"), "nope"),
        (lambda: preset("robotdog", "smoke"), "robotdog"),
        (lambda: preset("walker", "smoke", num_envs=-4), "-4"),
        (lambda: preset("walker", "smoke", hidden=0), "hidden=0"),
        (lambda: preset("walker", "smoke", batch_size=4096), "4096"),
        (lambda: preset("walker", "smoke", env_overrides=(("gravity", 1.0),)), "gravity"),
        (lambda: preset("walker", "smoke", env_overrides=(("horizon", -1),)), "horizon=-1"),
        (lambda: preset("walker", "smoke", storage_dtype="float16"), "float16"),
        (lambda: preset("walker", "smoke", matmul_dtype="int8"), "int8"),
        (lambda: preset("walker", "smoke", learning_rate=1.0), "learning_rate"),
        (lambda: preset("walker", "smoke", tau=2.0), "tau"),
        (lambda: preset("walker", "smoke", time_budget_min=-1), "time_budget_min=-1"),
        (
            lambda: preset("walker", "smoke", eval_every=7),
            "eval_every=7 must be 0 or a multiple of chunk_iterations=3",
        ),
        (lambda: SkillPretrainConfig.from_json({"robot": "walker", "bogus": 1}), "bogus"),
    ],
)
def test_config_errors(make, bad):
    with pytest.raises(ValueError, match=bad.replace("+", r"\+")):
        make()


def test_pretrain_rejects_bad_config_before_compiling(tmp_path, monkeypatch):
    def fail(self, key):
        raise AssertionError("the state was built before the config was checked")

    monkeypatch.setattr(Pretrainer, "init", fail)
    config = SkillPretrainConfig(robot="walker", batch_size=64, buffer_size=32)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="batch_size=64"):
        pretrain(config, out_dir=tmp_path)
    assert time.perf_counter() - t0 < 10
    assert not (tmp_path / "checkpoints").exists()


def test_a_build_that_fails_leaves_a_directory_the_same_command_can_use(tmp_path, monkeypatch):
    """An interrupted compile (Ctrl-C, out of memory) must not leave `checkpoints/` behind: a
    new run would refuse the directory and `--resume` would find nothing to resume."""
    from hsdjax.train.checkpoint import check_run_dir

    def interrupted(config):
        raise KeyboardInterrupt

    # `hsdjax.train.pretrain` names the function; the module is reached through sys.modules.
    monkeypatch.setattr(sys.modules["hsdjax.train.pretrain"], "make_pretrain", interrupted)
    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        pretrain(preset("walker", "smoke"), out_dir=run)
    assert not (run / "checkpoints").exists()
    # A directory an older version left that way does not block a new run either.
    (run / "checkpoints").mkdir(parents=True)
    check_run_dir(run, resume=False)
    (run / "checkpoints" / "3").mkdir()
    with pytest.raises(ValueError, match=r"already holds a run \(checkpoints\)"):
        check_run_dir(run, resume=False)


def test_exports():
    assert set(PRESET_NAMES) == {"paper", "paper_parallel", "fast", "smoke"}
    for name in PRESET_NAMES:
        for robot in ("walker", "humanoid"):
            config = preset(robot, name)
            assert config.preset == name
            assert SkillPretrainConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    # Overrides come back in their order (not sorted) and tuple values as tuples (JSON wrote
    # lists), so the config compares equal.
    overrides = (("horizon", 8), ("subsets", (0, 3)), ("ctrl_cost", 0.01))
    config = preset("walker", "smoke", env_overrides=overrides)
    assert SkillPretrainConfig.from_json(json.loads(json.dumps(config.to_json()))) == config


# -- the run logger ----------------------------------------------------------------------------


def test_run_logger(tmp_path, capsys):
    logger = RunLogger(tmp_path, {"robot": "walker", "preset": "smoke", "iterations": 4})
    logger.log({"iteration": 2, "samples": 32, "chunk_s": 1.5, "learn/critic_loss": 0.5,
                "train/reward_per_step": float("nan")}, done_iters=2, total_iters=4)  # fmt: skip
    logger.log({"iteration": 4, "samples": 64, "eval/success_mean": np.float32(0.25),
                "env_steps_per_s": 1234.0, "updates_per_s": 9.0}, done_iters=4,
               total_iters=4)  # fmt: skip
    logger.log({}, done_iters=4, total_iters=4)  # missing keys never crash
    logger.close()
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3
    assert lines[0].startswith("[walker/smoke] it 2/4 (50%)") and "critic 0.5" in lines[0]
    assert "rew/step nan" in lines[0] and "ETA" in lines[0]
    assert "1.23k env steps/s" in lines[1] and "success 0.25" in lines[1]
    assert "ETA 0:00" in lines[1]
    records = _records(tmp_path)
    assert records[0]["train/reward_per_step"] is None  # non-finite -> null (strict JSON)
    assert records[0]["samples"] == 32 and isinstance(records[1]["eval/success_mean"], float)
    assert json.loads((tmp_path / "config.json").read_text())["iterations"] == 4
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    quiet = RunLogger(tmp_path / "q", {}, progress=False)
    quiet.log({"iteration": 1}, 1, 2)
    quiet.close()
    assert capsys.readouterr().out == ""


def test_evaluation_goals_are_never_cut_short_by_chance():
    # Table 3's Humanoid resamples goals at random in training (0.01 a step); the evaluation of
    # success must let every goal run to the end (reached, the horizon, or a fall).
    trainer = make_pretrain(preset("humanoid", "smoke"))
    assert trainer.env.config.resample_prob == 0.01
    assert trainer.eval_env.config.resample_prob == 0.0
    assert trainer.eval_env.config == dataclasses.replace(trainer.env.config, resample_prob=0.0)
    assert trainer.eval_env.model is trainer.env.model  # the same compiled scene


def test_cached_resets_are_refreshed_with_fewer_steps_per_iteration_than_refresh_period():
    # paper_parallel takes one step per iteration; the refresh (every refresh_period steps of
    # the run) must still come, or every reset reuses the state drawn at init. horizon 1 and
    # reset_interval 1 make every step a hard reset, so qpos is a start state after each step.
    config = preset("walker", "smoke", num_envs=2, steps_per_iter=1, refresh_period=2,
                    buffer_size=64, batch_size=8, warmup_samples=10**6,
                    env_overrides=(("horizon", 1), ("reset_interval", 1)))  # fmt: skip
    trainer = make_pretrain(config, devices=jax.devices()[:1])
    ts = trainer.init_jit(jax.random.PRNGKey(0))  # jitted: run eagerly, init takes a minute
    ts = ts.replace(  # one device's view, as in local_chunk
        replay=ts.replay.replace(insert_pos=ts.replay.insert_pos[0], size=ts.replay.size[0]),
        key=ts.key[0],
    )
    collect = jax.jit(trainer.collect)
    starts = []
    for _ in range(3):
        ts, _ = collect(ts)
        starts.append(np.asarray(ts.envs.data.qpos))
    # Both environments reset at every step, so a refresh (of count 1) is due after every step
    # (the schedule's second trigger: `count` caches used): each step starts one of them anew.
    for before, after in zip(starts, starts[1:], strict=False):
        fresh_rows = [not np.allclose(a, b) for a, b in zip(after, before, strict=True)]
        assert sum(fresh_rows) >= 1, fresh_rows


def test_skill_playback_follows_the_pretraining_goals(smoke):
    # `hsdjax render --run` on a pre-training run: the exported skill in the environment it was
    # trained in, pursuing that environment's goals.
    from hsdjax.train import playback

    _, _, out = smoke
    skill = load_skill(out / "skill")
    env, ep = playback.record_skill(skill, steps=8, seed=3)
    assert env.spec.task == "pretrain" and env.config == smoke[0].trainer.env.config
    assert len(ep.trajectory) == 9 and ep.length == 8 and len(ep.goal_spaces) == 8
    assert set(ep.goal_spaces) <= set(gs.subset_names(skill.goal_space))
    assert np.all(np.isfinite(ep.rewards)) and ep.episode_return == pytest.approx(ep.rewards.sum())
    assert 0 <= ep.score <= 8 and "goals reached in 8 steps" in ep.description
    with pytest.raises(ValueError, match="steps=0 must be a positive integer"):
        playback.record_skill(skill, steps=0)


@pytest.mark.parametrize("bootstrap_goal", ["same", "next"])
def test_goal_switch_successor(bootstrap_goal):
    # At a goal that ends without a reset, the stored successor is the same physics state under
    # the old goal ("same": its relative goal continues the old one) or under the next goal
    # ("next", as published: it is the obs the next transition starts from). Horizon 2: goals
    # switch every other step; reset_interval 50 keeps the physics going.
    config = preset("walker", "smoke", num_envs=4, steps_per_iter=6, buffer_size=64,
                    batch_size=8, warmup_samples=10**6, bootstrap_goal=bootstrap_goal,
                    env_overrides=(("horizon", 2), ("reset_interval", 50)))  # fmt: skip
    trainer = make_pretrain(config, devices=jax.devices()[:1])
    ts = trainer.init_jit(jax.random.PRNGKey(0))
    ts = ts.replace(
        replay=ts.replay.replace(insert_pos=ts.replay.insert_pos[0], size=ts.replay.size[0]),
        key=ts.key[0],
    )
    ts, _ = jax.jit(trainer.collect)(ts)
    rows = {k: np.asarray(v[:24]).reshape(6, 4, -1) for k, v in ts.replay.data.items()}
    obs, nxt = rows["obs"], rows["next_obs"]
    p = trainer.env.spec.proprio_size
    np.testing.assert_allclose(nxt[:-1, :, :p], obs[1:, :, :p], atol=1e-6)  # same physics
    switched = (rows["goal_done"][:-1, :, 0] > 0) & (rows["terminal"][:-1, :, 0] == 0)
    assert switched.sum() >= 4
    same_goal_part = np.isclose(nxt[:-1, :, p:], obs[1:, :, p:], atol=1e-6).all(-1)
    assert same_goal_part[~switched].all()  # within a goal both are the next obs
    if bootstrap_goal == "next":
        assert same_goal_part[switched].all()
    else:
        assert not same_goal_part[switched].any()
