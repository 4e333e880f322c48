"""The Switching Ensemble baseline (appendix E.1.3) on the CPU: the switching rule against a numpy
reimplementation (interval 5 and 1, episode ends), the ensemble agent (member m acts as SAC with
member m's parameters; every member learns from the shared replay, each on its own rows), the
evaluation policy (one member throughout), and a smoke run through `hsdjax train --method se`
stopped by its time budget, checkpointed and continued with `--resume` (the two CLI calls share
one compiled MultiRun, built with FAST_COMPILE).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from hsdjax import replay
from hsdjax.agents import sac as sac_lib
from hsdjax.agents import switching_ensemble as se_lib
from hsdjax.cli import main
from hsdjax.train import downstream, offpolicy
from hsdjax.train import switching_ensemble as se
from hsdjax.train.compiled import FAST_COMPILE

OBS, ACT, M = 5, 2, 3  # the agent tests' tiny sizes


def _numpy_members(first, fresh, done, interval):
    """members[t]: who acts at step t. After step t, environment i draws fresh[t, i] where
    (t + 1) is a multiple of `interval` or its episode ended at step t."""
    members = [np.asarray(first)]
    for t in range(len(fresh)):
        redraw = ((t + 1) % interval == 0) | done[t]
        members.append(np.where(redraw, fresh[t], members[-1]))
    return np.stack(members)


@pytest.mark.parametrize("interval", [5, 1])
def test_switch_rule_against_numpy(interval):
    n, steps, key = 4, 12, jax.random.PRNGKey(3)
    done = np.zeros((steps, n), bool)
    done[2, 1] = done[7, 3] = True  # episode ends off the interval's grid
    keys = [jax.random.fold_in(key, t) for t in range(steps)]
    fresh = np.stack([np.asarray(jax.random.randint(k, (n,), 0, 5)) for k in keys])
    first = np.array([0, 1, 2, 3], np.int32)
    member, got = jnp.asarray(first), [first]
    for t in range(steps):
        member = se.switch(member, keys[t], jnp.int32(t), jnp.asarray(done[t]), interval, 5)
        got.append(np.asarray(member))
    want = _numpy_members(first, fresh, done, interval)
    np.testing.assert_array_equal(np.stack(got), want)
    if interval == 5:  # by hand: env 0 keeps its member through steps 0..4, redraws for 5 and 10
        assert (want[:5, 0] == 0).all() and want[5, 0] == fresh[4, 0]
        assert (want[5:10, 0] == fresh[4, 0]).all() and want[10, 0] == fresh[9, 0]
        assert want[3, 1] == fresh[2, 1] and want[8, 3] == fresh[7, 3]  # episode ends
    else:
        np.testing.assert_array_equal(want[1:], fresh)  # a fresh draw every step


def test_config():
    c = se.preset("smoke")
    assert (c.members, c.interval, c.eval_member, c.batch_size) == (5, 5, 0, 16)
    assert se.preset("paper", task="pole_balance").interval == 1
    assert se.preset("paper", action_interval=3).interval == 3
    assert json.loads(json.dumps(c.to_json()))["interval"] == 5
    for bad, match in [(dict(members=0), "members=0"), (dict(eval_member=5), "eval_member=5"),
                       (dict(action_interval=0), "action_interval=0")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            se.preset("smoke", **bad)


# -- the ensemble agent (no physics) -------------------------------------------------------------


@pytest.fixture(scope="module")
def agent():
    cfg = sac_lib.SACConfig(hidden=8, depth=2)
    ens = se_lib.make_switching_ensemble(OBS, ACT, M, cfg)
    return ens, ens.init(jax.random.PRNGKey(0))


def test_member_m_acts_as_its_own_sac(agent):
    ens, state = agent
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, OBS))
    member = jnp.array([2, 0, 1, 2])
    key = jax.random.PRNGKey(2)
    for deterministic in (True, False):
        got = ens.act(state.actor_params, obs, member, key, deterministic)
        keys = jax.random.split(key, M)
        for i, m in enumerate(np.asarray(member)):
            params = ens.member(state.actor_params, m)
            want = ens.sac.act(params, obs, keys[m], deterministic)[i]
            np.testing.assert_allclose(got[i], want, rtol=1e-6, atol=1e-6)
    # the members are distinct networks
    a0, a1 = (ens.sac.act(ens.member(state.actor_params, m), obs, key, True) for m in (0, 1))
    assert not np.allclose(a0, a1)


def test_every_member_learns_from_the_shared_replay_on_its_own_rows(agent):
    ens, state = agent
    n, b = 64, 8
    k = jax.random.split(jax.random.PRNGKey(4), 4)
    data = {"obs": jax.random.normal(k[0], (n, OBS)), "next_obs": jax.random.normal(k[1], (n, OBS)),
            "action": jax.random.uniform(k[2], (n, ACT), minval=-1, maxval=1),
            "reward": jax.random.normal(k[3], (n,)), "terminal": jnp.zeros((n,))}  # fmt: skip
    buffer = replay.add(replay.init(jax.tree.map(lambda x: x[0], data), 128), data)
    new, metrics = offpolicy.scan_updates(
        ens.update, state, buffer, jax.random.PRNGKey(5), 3, M * b
    )
    assert np.isfinite(metrics["critic_loss"])
    for m in range(M):
        for name in ("actor_params", "critic_params", "target_critic_params"):
            old, upd = (jax.tree.leaves(getattr(s, name)) for s in (state, new))
            assert any(not np.allclose(o[m], u[m]) for o, u in zip(old, upd, strict=True))
    # member m's update is SAC's on rows m*b .. (m+1)*b - 1 of the drawn batch
    batch = replay.sample(buffer, jax.random.PRNGKey(6), M * b)
    one, _ = ens.update(state, batch, jax.random.PRNGKey(7))
    keys = jax.random.split(jax.random.PRNGKey(7), M)
    rows = jax.tree.map(lambda x: x[b : 2 * b], batch)
    want, _ = ens.sac.update(ens.member(state, 1), rows, keys[1])
    for g, w in zip(jax.tree.leaves(ens.member(one, 1)), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="does not split into 3"):
        ens.update(state, jax.tree.map(lambda x: x[:7], batch), jax.random.PRNGKey(7))


@struct.dataclass
class _Obs:
    extra: jax.Array
    proprio: jax.Array


@struct.dataclass
class _States:
    obs: _Obs
    reset: jax.Array


def test_evaluation_acts_with_one_member_throughout(agent):
    ens, state = agent
    config = se.preset("smoke", eval_member=2)

    class _Env:  # the "next states" are the actions taken
        step = staticmethod(lambda s, a: a)

    trainer = se.SwitchingEnsembleTrainer(config=config, env=_Env(), agent=ens)
    init, step = trainer.greedy_policy(state.actor_params)
    obs = jax.random.normal(jax.random.PRNGKey(8), (6, OBS))
    states = _States(_Obs(obs[:, :2], obs[:, 2:]), jnp.zeros((6,)))
    carry = init(states)
    params = ens.member(state.actor_params, 2)
    for t in range(3):  # the carry never changes: member 2, deterministic, in every step
        actions, carry = step(states, carry, jax.random.PRNGKey(t))
        np.testing.assert_array_equal(carry, np.full(6, 2))
        want = ens.sac.act(params, obs, jax.random.PRNGKey(0), deterministic=True)
        np.testing.assert_allclose(actions, want, rtol=1e-6, atol=1e-6)


# -- a smoke run through the CLI -----------------------------------------------------------------


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """`hsdjax train --method se` stopped by its time budget after the first chunk (3 of 6
    iterations), then `--resume`d to the end; both calls share one compiled MultiRun."""
    out = tmp_path_factory.mktemp("se_run") / "run"
    real, shared = downstream.train, {}

    def train(config, **kwargs):
        result = real(config, compiler_options=FAST_COMPILE, multirun=shared.get("mr"),
                      progress=False, **kwargs)  # fmt: skip
        shared.setdefault("results", []).append(result)
        shared["mr"] = result.multirun
        return result

    argv = ["train", "--method", "se", "--robot", "walker", "--task", "hurdles",
            "--preset", "smoke", "--out", str(out)]  # fmt: skip
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(io.StringIO()):
        mp.setattr(downstream, "train", train)
        assert main([*argv, "--time-budget-min", "1e-6"]) == 0
        first = json.loads((out / "final_evaluation.json").read_text())
        assert main([*argv, "--resume"]) == 0
    return out, first, shared


def test_cli_run_checkpoints_and_resumes(cli_run):
    out, first, shared = cli_run
    stopped, resumed = shared["results"]
    assert first["stopped_by_time_budget"] and first["iteration"] == 3
    assert int(np.asarray(resumed.state.iteration)[0]) == 6
    final = json.loads((out / "final_evaluation.json").read_text())
    assert final["method"] == "se" and not final["stopped_by_time_budget"]
    assert final["run"]["members"] == 5 and final["run"]["interval"] == 5
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["3", "6"]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [3, 6]
    assert records[-1]["learn/iterations"] > 0
    # every member's parameters moved from their initial values
    init = shared["mr"].init_call()
    for name in ("actor_params", "critic_params"):
        before, after = (jax.tree.leaves(getattr(s.agent, name)) for s in (init, resumed.state))
        for m in range(5):
            assert any(
                not np.allclose(b[0, m], a[0, m]) for b, a in zip(before, after, strict=True)
            )


def test_cli_run_replay_follows_the_switching_rule(cli_run):
    _, _, shared = cli_run
    data = jax.tree.map(lambda x: np.asarray(x[0]), shared["results"][-1].state.replay.data)
    size = int(np.asarray(shared["results"][-1].state.replay.size)[0])
    t, env, member, terminal = (data[k][:size] for k in ("t", "env", "member", "terminal"))
    n, steps = 2, size // 2
    assert size == 48 and (env.reshape(steps, n) == np.arange(n)).all()
    member, terminal = member.reshape(steps, n), terminal.reshape(steps, n) > 0
    assert (t.reshape(steps, n)[:, 0] == np.arange(steps)).all()
    assert set(np.unique(member)) <= set(range(5)) and len(np.unique(member)) > 1
    # A member is kept from step s - 1 to s unless s is a multiple of 5 or an episode ended at
    # s - 1 (a fall; a time limit ends at 19, 39: before a multiple of 5).
    for s in range(1, steps):
        keep = ~((s % 5 == 0) | terminal[s - 1])
        np.testing.assert_array_equal(member[s][keep], member[s - 1][keep])


def test_skills_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["train", "--method", "se", "--skills", str(tmp_path), "--out", str(tmp_path / "x")])
    assert "--method se trains without skills; drop --skills" in capsys.readouterr().err
    with pytest.raises(ValueError, match="method 'se' trains without skills"):
        downstream.make_config("se", preset="smoke", skill=tmp_path)
    config = downstream.make_config("se", preset="smoke")
    with pytest.raises(ValueError, match="needs a SwitchingEnsembleConfig"):
        dataclasses.replace(config, run=downstream.flat_sac.preset("smoke")).validate()
