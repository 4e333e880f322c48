"""The downstream driver (every method, R vmapped runs): run specs and goal-space masks, the
HSD-Bandit window by hand, SD* and HSD-Bandit smoke runs, checkpoint + resume equal to an
uninterrupted run, the NaN guard, and `report` on real run directories.

(HSD-3 and SAC runs through this driver are tested in test_train_hsd3.py and
test_train_flat_sac.py.)
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hsdjax import goal_spaces as gs
from hsdjax.agents.skill import export_skill, skill_digest
from hsdjax.train import downstream, make_pretrain
from hsdjax.train import preset as pretrain_preset
from hsdjax.train.checkpoint import Checkpointer
from hsdjax.train.hsd3 import FAST_COMPILE, BanditWindow, make_trainer
from hsdjax.train.report import report

# HSD-3 (test_train_hsd3.py), SD* and HSD-Bandit compile the same programs (goal spaces and the
# uniform choice are data): one worker runs both modules, with one compilation cache.
pytestmark = [
    pytest.mark.xdist_group("hsd3_programs"),
    pytest.mark.usefixtures("compilation_cache"),
]

NAMES = gs.subset_names(gs.walker_goal_space())


def _train(config, out, resume=False):
    # The options of test_train_hsd3.py's run, so that its compiled programs serve these too.
    with contextlib.redirect_stdout(io.StringIO()):
        return downstream.train(config, out_dir=out, resume=resume, compiler_options=FAST_COMPILE)


# -- configuration (nothing compiles) ----------------------------------------------------------


def test_runs_and_goal_space_masks(skill_dir):
    make = lambda m, **kw: downstream.make_config(m, preset="smoke", skill=skill_dir, **kw)  # noqa: E731
    # A pre-training run directory stands for the skill it exported into skill/, as in the CLI.
    run_dir = skill_dir.parent
    assert downstream.make_config("sd", preset="smoke", skill=run_dir).skill == str(skill_dir)
    hsd3 = make("hsd3", seeds=3)
    assert hsd3.runs() == [{"seed": s, "goal_space": None} for s in (0, 1, 2)]
    np.testing.assert_array_equal(hsd3.allowed(), np.ones((3, 31)))
    sd = make("sd", seeds=2)
    full = "height+x+pitch+left_foot+right_foot"
    assert [r["goal_space"] for r in sd.runs()] == [full, full] and NAMES[-1] == full
    np.testing.assert_array_equal(sd.allowed(), np.eye(31)[[30, 30]])
    sweep = make("sd_star", seeds=2, goal_spaces=("x", "pitch"))
    assert sweep.runs() == [
        {"seed": 0, "goal_space": "x"}, {"seed": 1, "goal_space": "x"},
        {"seed": 0, "goal_space": "pitch"}, {"seed": 1, "goal_space": "pitch"},
    ]  # fmt: skip
    np.testing.assert_array_equal(sweep.allowed(), np.eye(31)[[1, 1, 2, 2]])
    assert len(make("sd_star").runs()) == 31
    two = make("hsd_bandit", goal_spaces=("x", "height+pitch"))
    assert two.runs() == [{"seed": 0, "goal_space": "x|height+pitch"}]
    assert two.allowed()[0].sum() == 2 and two.allowed()[0, NAMES.index("height+pitch")] == 1
    # Listed in another order, or all 31 listed: the same runs, so the same labels (report rows).
    assert make("hsd_bandit", goal_spaces=("height+pitch", "x")).runs() == two.runs()
    assert make("hsd3", goal_spaces=tuple(reversed(NAMES))).runs() == make("hsd3").runs()
    assert downstream.make_config("sac", preset="smoke", seeds=2).runs()[1]["seed"] == 1
    assert make("sd").run.method == "sd" and make("sd_star").run.method == "sd"
    bandit = make("hsd_bandit")
    assert bandit.run.agent_config().critic_input == "channels"  # appendix E
    assert bandit.run.agent_config().task_choice == "uniform"
    assert make("hsd_bandit", critic_input="plain").run.agent_config().critic_input == "plain"


def test_config_json_round_trip(skill_dir):
    # What a checkpoint saves is what playback (hsdjax render --run) rebuilds the run from.
    configs = [
        downstream.make_config("hsd3", preset="smoke", seeds=3, skill=skill_dir,
                               env_overrides=(("spacing", (4.0, 6.0)), ("episode_length", 30))),
        downstream.make_config("sd_star", preset="paper", skill=skill_dir,
                               goal_spaces=("x", "pitch"), checkpoint_every=10),
        downstream.make_config("hsd_bandit", task="pole_balance", preset="parallel",
                               skill=skill_dir, critic_input="plain", time_budget_min=5.0),
        downstream.make_config("sac", robot="humanoid", task="stairs", forward_bonus=0.1),
    ]  # fmt: skip
    for config in configs:
        saved = json.loads(json.dumps(config.to_json()))
        assert downstream.DownstreamConfig.from_json(saved) == config
    saved["run"]["bogus"] = 1
    with pytest.raises(ValueError, match=r"unknown run config field\(s\) \['bogus'\]"):
        downstream.DownstreamConfig.from_json(saved)
    with pytest.raises(ValueError, match="unknown method 'hsd4'"):
        downstream.DownstreamConfig.from_json({**saved, "method": "hsd4"})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(method="hsd4"), "unknown method 'hsd4'"),
        (dict(method="sd", goal_spaces=("x", "pitch")), "SD trains one goal space"),
        (dict(method="sd", goal_spaces=("z",)), r"unknown goal space\(s\) \['z'\]"),
        # a string, not its letters ('h', 'e', ...) as names
        (dict(method="sd", goal_spaces="height"), r"goal_spaces='height' must be a tuple"),
        (dict(method="sd_star", goal_spaces=("x", "x")), "duplicates"),
        (dict(method="sac", goal_spaces=("x",)), "no goal spaces"),
        (dict(method="sac", skill="runs/walker"), "trains without skills"),
        (dict(method="hsd3", seeds=0), "seeds=0"),
        (dict(method="hsd3", skill=None), "needs a pre-trained skill"),
        (dict(method="hsd3", batch_size=-1), "batch_size=-1"),
    ],
)
def test_config_errors(skill_dir, kwargs, match):
    kwargs = {"skill": skill_dir, **kwargs}
    if kwargs["method"] == "sac" and kwargs["skill"] is skill_dir:
        kwargs.pop("skill")
    with pytest.raises(ValueError, match=match):
        downstream.make_config(preset="smoke", **kwargs)


def test_resume_refuses_another_skill(skill_dir, tmp_path, monkeypatch):
    # A checkpoint made with skill_dir (by hand: nothing compiles). Resumed with a different
    # skill, the run would go on with the checkpoint's skill parameters while config.json and
    # final_evaluation.json named the new skill's digest (and `report` pooled it with its runs).
    config = downstream.make_config("sd", preset="smoke", skill=skill_dir)
    saved = {**config.to_json(), "skill_digest": skill_digest(skill_dir)}
    out = tmp_path / "run"
    ckpt = Checkpointer(out / "checkpoints")
    ckpt.save(3, {"x": np.zeros(2, np.float32)}, saved)
    ckpt.close()
    trainer = make_pretrain(pretrain_preset("walker", "smoke", hidden=16))
    params = trainer.sac.actor.init(jax.random.PRNGKey(1), jnp.zeros((1, trainer.sac.obs_dim)))
    other = export_skill(tmp_path / "other" / "skill", trainer, params)
    assert skill_digest(other) != saved["skill_digest"]

    class Built(Exception):
        pass

    def built(*args, **kwargs):
        raise Built  # past the configuration checks

    monkeypatch.setattr(downstream, "make_multirun", built)
    with pytest.raises(ValueError, match="--resume with another skill"):
        downstream.train(dataclasses.replace(config, skill=str(other)), out_dir=out, resume=True,
                         progress=False)  # fmt: skip
    # The same skill, moved: goes on.
    moved = tmp_path / "moved" / "skill"
    shutil.copytree(skill_dir, moved)
    with pytest.raises(Built):
        downstream.train(dataclasses.replace(config, skill=str(moved)), out_dir=out, resume=True,
                         progress=False)  # fmt: skip


def test_bandit_window_by_hand():
    w = BanditWindow.empty(4)
    # Two episodes end at once (arms 2 and 0), then three more: the window keeps the last 4.
    w = w.add(jnp.array([True, False, True]), jnp.array([2, 1, 0]), jnp.array([1.0, 9.0, 3.0]))
    mean, count = w.means(3)
    np.testing.assert_allclose(mean, [3.0, 0.0, 1.0])
    np.testing.assert_array_equal(count, [1, 0, 1])
    w = w.add(jnp.array([True, True, True]), jnp.array([1, 1, 2]), jnp.array([5.0, 7.0, -1.0]))
    mean, count = w.means(3)  # slots: (2, 1.0) was overwritten by the fifth entry
    np.testing.assert_array_equal(count, [1, 2, 1])
    np.testing.assert_allclose(mean, [3.0, 6.0, -1.0])
    # best_action() of the published bandit: sum / (count + 1): 3/2, 12/3, -1/2.
    assert int(w.best_arm(jnp.ones(3))) == 1
    assert int(w.best_arm(jnp.array([1.0, 0.0, 1.0]))) == 0  # arm 1 not allowed
    # An empty window: every arm scores 0, the first allowed one is taken.
    assert int(BanditWindow.empty(4).best_arm(jnp.array([0.0, 0.0, 1.0]))) == 2
    # The shrinkage decides: one return of 5 (5/2) loses to ten of 4 (40/11); an unseen arm (0)
    # beats arms whose episodes all fell (-1/2, -0.5/2).
    w = BanditWindow.empty(16).add(jnp.ones(11, bool), jnp.array([0] + [1] * 10),
                                   jnp.array([5.0] + [4.0] * 10))  # fmt: skip
    assert int(w.best_arm(jnp.ones(2))) == 1
    w = BanditWindow.empty(4).add(jnp.ones(2, bool), jnp.array([0, 1]), jnp.array([-1.0, -0.5]))
    assert int(w.best_arm(jnp.ones(3))) == 2


def test_bandit_evaluates_its_best_arm(skill_dir):
    from hsdjax.agents.skill import load_skill

    skill = load_skill(skill_dir)
    config = downstream.make_config("hsd_bandit", preset="smoke", skill=skill_dir).run
    trainer = make_trainer(config, skill)  # builds the environment; compiles nothing
    window = BanditWindow.empty(8).add(
        jnp.ones(3, bool), jnp.array([4, 7, 4]), jnp.array([2.0, 3.0, 6.0])
    )
    agent = types.SimpleNamespace(allowed=jnp.ones(31), uniform=jnp.float32(1))
    ts = types.SimpleNamespace(bandit=window, agent=agent)
    np.testing.assert_array_equal(trainer.eval_allowed(ts), np.eye(31)[4])  # 8/3 > 3/2
    # A run whose F was not uniform in training (HSD-3, SD) evaluates its own goal spaces.
    ts.agent = types.SimpleNamespace(allowed=jnp.ones(31), uniform=jnp.float32(0))
    np.testing.assert_array_equal(trainer.eval_allowed(ts), np.ones(31))


# -- runs --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sd_star(skill_dir, tmp_path_factory):
    """SD* over two goal spaces, one seed each, in one program; checkpoint every 3 iterations."""
    out = tmp_path_factory.mktemp("sd_star")
    config = downstream.make_config(
        "sd_star", preset="smoke", skill=skill_dir, goal_spaces=("x", "height+pitch"),
        checkpoint_every=3,
    )  # fmt: skip
    return _train(config, out), out


def test_sd_star_runs_each_goal_space_alone(sd_star):
    result, out = sd_star
    rows = jax.device_get(result.state.replay.data)
    size = np.asarray(result.state.replay.size)
    for r, name in enumerate(("x", "height+pitch")):
        subsets = rows["action_subset"][r, : size[r]]
        assert np.all(subsets == NAMES.index(name)), name  # warm-up included
        mask = np.asarray(gs.walker_goal_space().subsets)[NAMES.index(name)]
        assert np.all(rows["action_goal"][r, : size[r]][:, mask == 0] == 0)
    final = json.loads((out / "final_evaluation.json").read_text())
    assert final["method"] == "sd_star" and len(final["return_mean"]) == 2
    assert final["machine"]["device_kind"] == jax.devices()[0].device_kind  # the card it ran on
    first = [[1, 1], [NAMES.index("height+pitch")] * 2]
    assert np.all(np.asarray(final["first_goal_space"]) == first)
    for leaf in jax.tree.leaves(result.state.agent):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    lines = (out / "evaluations.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [3, 6]


def test_resume_matches_uninterrupted_run(sd_star, tmp_path, monkeypatch):
    # A copy of the run as if killed after its step-3 checkpoint, resumed to the end (with the
    # compiled programs of the first run: the same configuration but for the checkpoint
    # interval, which --resume may change).
    result, out = sd_star
    killed = tmp_path / "killed"
    shutil.copytree(out, killed)
    shutil.rmtree(killed / "checkpoints" / "6")
    assert Checkpointer(killed / "checkpoints").latest_step() == 3
    sparser = dataclasses.replace(result.config, checkpoint_every=6)
    assert sparser.checkpoint_every != result.config.checkpoint_every
    resumed = downstream.train(sparser, out_dir=killed, resume=True, progress=False,
                               multirun=result.multirun)  # fmt: skip
    # The whole state (agents, replay, environments, keys), not only the agents, goes on as in
    # the uninterrupted run.
    for a, b in zip(jax.tree.leaves(result.state), jax.tree.leaves(resumed.state), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(resumed.state.iteration), [6, 6])

    # The iterations logged after the step-3 checkpoint are logged again, not twice, and every
    # evaluation (the one before the checkpoint included) has the uninterrupted run's returns.
    def logged(path, field="iteration"):
        return [json.loads(line)[field] for line in path.read_text().splitlines()]

    for name in ("metrics.jsonl", "evaluations.jsonl"):
        assert logged(killed / name) == logged(out / name), name
    assert len(logged(out / "evaluations.jsonl")) == 2
    np.testing.assert_allclose(logged(killed / "evaluations.jsonl", "return"),
                               logged(out / "evaluations.jsonl", "return"), rtol=1e-5)  # fmt: skip
    other = dataclasses.replace(result.config, goal_spaces=("x",))
    with pytest.raises(ValueError, match="different configuration"):
        downstream.train(other, out_dir=killed, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"another configuration \(fields \['goal_spaces', "):
        downstream.train(other, out_dir=killed, multirun=result.multirun)
    # The skill moved (e.g. with a pipeline's --out): the same run, so --resume goes on (its
    # skill parameters are the checkpoint's); config.json names the skill by content as well.
    moved = tmp_path / "moved_skill"
    shutil.copytree(result.config.skill, moved)

    class Built(Exception):
        pass

    def built(*args, **kwargs):
        raise Built  # past the configuration check: nothing need compile again

    monkeypatch.setattr(downstream, "make_multirun", built)
    longer = dataclasses.replace(sparser, run=dataclasses.replace(sparser.run, iterations=9))
    with pytest.raises(Built):  # (a longer run: the killed one is complete now)
        downstream.train(dataclasses.replace(longer, skill=str(moved)), out_dir=killed,
                         resume=True, progress=False)  # fmt: skip
    saved = json.loads((out / "config.json").read_text())
    assert saved["skill_digest"] == skill_digest(moved) == skill_digest(result.config.skill)
    # Fewer iterations than the checkpoint has: refused, nothing trained or rewritten.
    fewer = dataclasses.replace(
        result.config, run=dataclasses.replace(result.config.run, iterations=3)
    )
    with pytest.raises(ValueError, match="already at iteration 6, past --iterations 3"):
        downstream.train(fewer, out_dir=out, resume=True, progress=False)
    assert json.loads((out / "config.json").read_text()) == saved


def test_time_budget_stops_at_a_chunk_and_resume_finishes_the_run(sd_star, tmp_path):
    result, _ = sd_star
    out = tmp_path / "budget"
    config = dataclasses.replace(result.config, time_budget_min=1e-9)  # out of time at once
    first = downstream.train(config, out_dir=out, progress=False, multirun=result.multirun)
    chunk = config.run.chunk_iterations
    assert chunk < config.run.iterations
    np.testing.assert_array_equal(np.asarray(first.state.iteration), [chunk, chunk])
    final = json.loads((out / "final_evaluation.json").read_text())
    assert final["stopped_by_time_budget"] and final["iteration"] == chunk
    assert Checkpointer(out / "checkpoints").latest_step() == chunk
    # Resumed without a budget, it ends where the uninterrupted run ended.
    rest = downstream.train(result.config, out_dir=out, resume=True, progress=False,
                            multirun=result.multirun)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(rest.state.iteration), [6, 6])
    for a, b in zip(jax.tree.leaves(result.state.agent), jax.tree.leaves(rest.state.agent),
                    strict=True):  # fmt: skip
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert not json.loads((out / "final_evaluation.json").read_text())["stopped_by_time_budget"]


def test_non_finite_parameters_are_not_checkpointed(sd_star, tmp_path, monkeypatch):
    result, _ = sd_star
    chunk_call = downstream.MultiRun.chunk_call

    def poisoned(self, state, length):
        state, stats = chunk_call(self, state, length)
        bad = jax.tree.map(lambda x: x * jnp.nan, state.agent.critic_params)
        return state.replace(agent=state.agent.replace(critic_params=bad)), stats

    monkeypatch.setattr(downstream.MultiRun, "chunk_call", poisoned)
    with pytest.raises(FloatingPointError, match="non-finite parameters at iteration 3"):
        downstream.train(result.config, out_dir=tmp_path / "nan", progress=False,
                         multirun=result.multirun)  # fmt: skip
    assert Checkpointer(tmp_path / "nan" / "checkpoints").latest_step() is None


def test_one_diverged_run_stops_the_job_at_once_naming_it(sd_star, tmp_path, monkeypatch):
    # Run 1 alone diverges in the first chunk; no checkpoint is due (checkpoint_every 0), so
    # before this check the job trained on, evaluated run 1's NaN actions as falls, and only
    # refused the final checkpoint.
    result, _ = sd_star
    chunk_call = downstream.MultiRun.chunk_call

    def poisoned(self, state, length):
        state, stats = chunk_call(self, state, length)
        bad = jax.tree.map(lambda x: x.at[1].set(jnp.nan), state.agent.critic_params)
        return state.replace(agent=state.agent.replace(critic_params=bad)), stats

    monkeypatch.setattr(downstream.MultiRun, "chunk_call", poisoned)
    config = dataclasses.replace(result.config, checkpoint_every=0)
    out = tmp_path / "one"
    message = r"iteration 3 in run 1 \(seed 0, goal space height\+pitch\) of 2 runs"
    with pytest.raises(FloatingPointError, match=message):
        downstream.train(config, out_dir=out, progress=False, multirun=result.multirun)
    assert not (out / "evaluations.jsonl").exists() or not (out / "evaluations.jsonl").read_text()
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["iteration"] == 3 and last["nonfinite_runs"] == "1"


def test_hsd_bandit_run_and_report(skill_dir, sd_star, tmp_path):
    out = tmp_path / "bandit"
    config = downstream.make_config("hsd_bandit", preset="smoke", skill=skill_dir, seeds=2)
    result = _train(config, out)
    window = jax.device_get(result.state.bandit)
    # Every finished training episode is in the window (fewer than its 500 slots here).
    episodes = sum(json.loads(x)["train/episodes"] * 2 for x in
                   (out / "metrics.jsonl").read_text().splitlines())  # fmt: skip
    assert window.filled.sum() == episodes > 0
    for leaf in jax.tree.leaves(result.state.agent):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    # The evaluated goal space is the bandit's best arm, per run.
    best = [int(BanditWindow(*[jnp.asarray(getattr(window, f)[r]) for f in
                               ("arm", "value", "filled", "pos")]).best_arm(jnp.ones(31)))
            for r in range(2)]  # fmt: skip
    assert result.evaluations[-1]["first_goal_space"] == [[b] * 2 for b in best]
    # The report reads real run directories: HSD-Bandit and the SD* sweep on hurdles.
    summary = report([out, sd_star[1]], tmp_path / "report", plot=False)
    table = (tmp_path / "report" / "table.md").read_text()
    assert "HSD-Bandit" in table and "SD*" in table and summary["groups"] == 2
    data = json.loads((tmp_path / "report" / "summary.json").read_text())
    final = data["walker"]["hurdles"]["hsd_bandit"]["final_mean"]
    assert math.isclose(final, np.mean(result.evaluations[-1]["return_mean"]), abs_tol=1e-9)
