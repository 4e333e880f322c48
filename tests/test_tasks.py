"""The seven benchmark tasks (appendix A, reference section 3) for both robots.

Compiles dominate this file's run time, so each (robot, task) pair compiles one program: reset a
batch of B environments, overwrite chosen qpos/qvel entries, progress counters and courses (row
by row), then take T steps. Every scenario below is a row of that one batch:

  row 0: torso 2 cm before the first obstacle, moving forward at 2 m/s -> +1 exactly once
  row 1: the same, the obstacle already cleared (progress 1)          -> 0 (no reward twice)
  row 2: 2 cm past it, moving back, cleared                           -> 0 (no negative reward)
  row 3: torso dropped to 0.5 m                                        -> fall: -1, terminal
  rows 4, 6, 7: task-specific (lava, pole, ball at the wall, height above a step)
  row 5: untouched reset                                               -> observations vs course
  row 7 (most tasks): two steps before the time limit                 -> done, not terminal

CI time: of the Humanoid's task programs (60-80 s of compilation each on a 2-core CPU under
the suite's two workers) GoalWall and PoleBalance run by default; the five obstacle courses (and
the Humanoid's contact-cap test on Stairs) run with HSDJAX_TEST_ALL_TASKS=1. Their task code is
the Walker's, which runs always; what is the Humanoid's own (PoleBalance's ball joint, GoalWall's
ball free in 3D) always runs. Their Humanoid course ranges are checked in
`test_course_randomization`, the back wall of their corridor with MuJoCo C in
`test_back_wall_stops_the_robot_walking_backwards`.

Obstacle scenarios lift the robot 0.3 m and make the course harmless (low hurdles, high bars)
so that no contact interferes with the scripted motion. Expected values come from the appendix
and the reference, typed in here.
"""

from __future__ import annotations

import copy
import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import hsdjax.envs as envs
from hsdjax.envs import physics
from hsdjax.envs.tasks.goal_wall import scene_model

B, T = 8, 3


ALL_TASKS = bool(os.environ.get("HSDJAX_TEST_ALL_TASKS"))
OPT_IN = {("humanoid", t) for t in ("hurdles", "limbo", "hurdles_limbo", "stairs", "gaps")}


def _marks(robot, task):
    marks = [pytest.mark.xdist_group(f"{robot}-{task}")]
    if (robot, task) in OPT_IN:
        marks.append(pytest.mark.skipif(not ALL_TASKS, reason="HSDJAX_TEST_ALL_TASKS=1 runs it"))
    return marks


def pairs(tasks=envs.BENCHMARK_TASKS):
    """(robot, task) parameters, grouped so that pytest-xdist runs all tests of one pair (which
    share its compiled program) in one worker (`--dist loadgroup`)."""
    return [pytest.param(r, t, marks=_marks(r, t), id=f"{r}-{t}")
            for t in tasks for r in envs.ROBOTS]  # fmt: skip


def robots(task):
    return [pytest.param(r, marks=_marks(r, task), id=r) for r in envs.ROBOTS]


PAIRS = pairs()
OBSTACLE_TASKS = ("hurdles", "limbo", "hurdles_limbo", "stairs", "gaps")
X_QPOS = {"walker": 1, "humanoid": 0}  # torso x in qpos / qvel
Z_QPOS = {"walker": 0, "humanoid": 2}
EXTRA = {  # |S^+| per task and robot
    "hurdles": 3, "limbo": 3, "hurdles_limbo": 4, "stairs": 3, "gaps": 3,
    "goal_wall": {"walker": 6, "humanoid": 9}, "pole_balance": {"walker": 2, "humanoid": 7},
}  # fmt: skip


@functools.cache
def make(robot, task):
    return envs.make(robot, task)


@functools.cache
def program(robot, task):
    env = make(robot, task)

    def run(keys, qpos_set, qpos_val, qvel_set, qvel_val, progress, steps, course, course_set):
        s = jax.vmap(env.reset)(keys)
        d = s.data
        d = d.replace(qpos=jnp.where(qpos_set, qpos_val, d.qpos),
                      qvel=jnp.where(qvel_set, qvel_val, d.qvel))  # fmt: skip
        d = jax.vmap(mjx.kinematics, in_axes=(None, 0))(env.model, d)
        pick = lambda new, old: jnp.where(  # noqa: E731
            course_set.reshape((-1,) + (1,) * (old.ndim - 1)), new, old
        )
        task_state = s.task.replace(progress=jnp.where(course_set, progress, s.task.progress),
                                    course=jax.tree.map(pick, course, s.task.course))  # fmt: skip
        s = s.replace(data=d, task=task_state, steps=steps)

        def body(s, _):
            s = jax.vmap(env.step)(s, jnp.zeros((B, env.spec.action_size)))
            out = dict(reward=s.reward, done=s.done, terminal=s.terminal, info=s.info,
                       extra=s.next_obs.extra, proprio=s.next_obs.proprio,
                       features=s.next_obs.goal_features)  # fmt: skip
            return s, out

        final, traj = jax.lax.scan(body, s, None, length=T)
        return s, final, traj

    return jax.jit(run)


def keys():
    return jax.random.split(jax.random.PRNGKey(7), B)


def courses(env):
    return jax.jit(jax.vmap(env.sample_course))(keys())


class Script:
    """Row-wise overrides of a reset batch, for `program`."""

    def __init__(self, robot, task):
        self.env = env = make(robot, task)
        nq, nv = env.mj_model.nq, env.mj_model.nv
        self.qpos_set, self.qpos_val = np.zeros((B, nq), bool), np.zeros((B, nq), np.float32)
        self.qvel_set, self.qvel_val = np.zeros((B, nv), bool), np.zeros((B, nv), np.float32)
        self.progress = np.zeros(B, np.int32)
        self.steps = np.zeros(B, np.int32)  # control steps into the episode
        self.course = jax.tree.map(np.array, courses(env))
        self.course_set = np.zeros(B, bool)
        self.robot = robot

    def qpos(self, row, index, value):
        self.qpos_set[row, index], self.qpos_val[row, index] = True, value

    def qvel(self, row, index, value):
        self.qvel_set[row, index], self.qvel_val[row, index] = True, value

    def torso(self, row, x=None, z=None, vx=None):
        if x is not None:
            self.qpos(row, X_QPOS[self.robot], x)
        if z is not None:
            self.qpos(row, Z_QPOS[self.robot], z)
        if vx is not None:
            self.qvel(row, X_QPOS[self.robot], vx)

    def run(self):
        self.course_set[:] = True  # courses are the sampled ones unless edited
        args = (self.qpos_set, self.qpos_val, self.qvel_set, self.qvel_val, self.progress,
                self.steps, self.course, self.course_set)  # fmt: skip
        start, final, traj = program(self.robot, self.env.name)(keys(), *args)
        return jax.device_get((start, final, traj))


def first_obstacle_x(task, course):
    """Where the first reward of row 0 is earned (x of obstacle / step centre / platform)."""
    return {
        "hurdles": lambda c: c.x[:, 0], "limbo": lambda c: c.x[:, 0],
        "hurdles_limbo": lambda c: c.x[:, 0], "stairs": lambda c: c.centres[:, 0],
        "gaps": lambda c: c.platform_start[:, 0],
    }[task](course)  # fmt: skip


def harmless(task, s: Script):
    """Edits the course so that a robot lifted 0.3 m touches nothing in the first metres."""
    c = s.course
    if task == "hurdles":
        c.half_height[:] = 0.01
    elif task == "limbo":
        c.height[:] = 3.0
    elif task == "hurdles_limbo":
        c.size[:, 0::2], c.size[:, 1::2] = 0.01, 3.0


def lift(robot, task, s: Script):
    """Standing height of the torso above the ground under x, plus 0.3 m."""
    return 1.3 + 0.3 + (0.2 if task == "stairs" else 0.0)


@functools.cache
def scripted(robot, task):
    s = Script(robot, task)
    if task in OBSTACLE_TASKS:
        harmless(task, s)
        x0 = first_obstacle_x(task, s.course)
        z = lift(robot, task, s)
        s.torso(0, x=x0[0] - 0.02, z=z, vx=2.0)
        s.torso(1, x=x0[1] - 0.02, z=z, vx=2.0)
        s.progress[1] = 1
        s.torso(2, x=x0[2] + 0.02, z=z, vx=-2.0)
        s.progress[2] = 1
    s.torso(3, z=0.5)
    env = s.env
    if task != "goal_wall":  # row 7: two steps before the time limit
        s.steps[7] = env.spec.episode_length - 2
    if task == "gaps":  # row 4: standing in the middle of the first gap, feet below the lava
        s.course.platform_start[4] = s.course.gap_start[4] + 0.7  # every gap 0.7 m wide
        s.torso(4, x=s.course.gap_start[4, 0] + 0.35, z=1.05)
    if task == "pole_balance":  # row 4: pole tilted 60 degrees from the torso (extent ~0.5 < 0.8)
        a = env.pole_qpos
        if robot == "walker":
            s.qpos(4, a, np.deg2rad(60.0))
        else:
            h = np.deg2rad(60.0) / 2
            s.qpos(4, slice(a, a + 4), [np.cos(h), np.sin(h), 0.0, 0.0])
    if task == "goal_wall":  # rows 4, 6, 7: the ball about to hit the wall
        a, d = env.ball_qpos, env.ball_dof
        base = np.array(env.mj_model.body_pos[env.ball_body]) if robot == "walker" else 0.0
        for row, z in ((4, 1.0), (6, 0.3), (7, 1.0)):
            target = np.array([env.wall_x - 0.2, 0.0, z]) - base
            if robot == "walker":  # slides along x and z
                s.qpos(row, a, target[0])
                s.qpos(row, a + 1, target[2])
                s.qvel(row, d, 4.0)
            else:
                s.qpos(row, slice(a, a + 3), target)
                s.qvel(row, d, 4.0)
        s.torso(7, x=env.line_x + 0.3)  # row 7: the robot is past the line
    if task == "stairs":  # row 6: 1.3 m above the 6th step's surface (feet just above it)
        c = s.course
        s.torso(6, x=c.start[6, 5] + c.length[6, 5] / 2, z=c.height[6, 5] + 1.3)
    return s, s.run()


# -- construction and the contract ---------------------------------------------------------------


def test_task_list_and_errors():
    assert set(envs.BENCHMARK_TASKS) == {
        "hurdles", "limbo", "hurdles_limbo", "stairs", "gaps", "goal_wall", "pole_balance",
    }  # fmt: skip
    with pytest.raises(ValueError, match="unknown task 'hurdle'.*hurdles"):
        envs.make("walker", "hurdle")
    with pytest.raises(ValueError, match="unknown override.*max_height.*valid overrides"):
        envs.make("walker", "hurdles", max_height=1.0)
    with pytest.raises(ValueError, match="spacing"):
        envs.make("walker", "hurdles", spacing=(6.0, 3.0))
    with pytest.raises(ValueError, match="episode_length"):
        envs.make("humanoid", "stairs", episode_length=0)
    with pytest.raises(ValueError, match=r"start=-10.0 must be >= 1.0"):
        envs.make_config("walker", "stairs", start=-10.0)  # the robot would start on the steps


@pytest.mark.parametrize("robot,task", PAIRS)
def test_compiles_steps_and_resets(robot, task):
    env = make(robot, task)
    s, (start, final, traj) = scripted(robot, task)
    extra = EXTRA[task] if isinstance(EXTRA[task], int) else EXTRA[task][robot]
    assert env.spec.extra_size == extra == traj["extra"].shape[-1]
    assert env.spec.episode_length == (250 if task == "goal_wall" else 1000)
    assert traj["proprio"].shape[-1] == env.spec.proprio_size == env.robot.proprio_size
    for leaf in jax.tree.leaves(traj):
        assert np.all(np.isfinite(leaf))
    # Row 3 fell: -1, terminal, and the environment reset (its step counter restarted).
    assert traj["reward"][0, 3] == -1.0 and traj["terminal"][0, 3] == 1.0
    assert traj["info"]["fallen"][0, 3] == 1.0 and traj["done"][0, 3] == 1.0
    assert final.steps[3] == T - 1 and final.steps[5] == T
    # An untouched robot standing at the start neither scores nor fails in T steps.
    if task != "pole_balance":
        assert traj["reward"][:, 5].sum() == 0.0
    else:
        assert np.all(traj["reward"][:, 5] == 1.0)


@pytest.mark.parametrize("robot,task", pairs(tuple(t for t in envs.BENCHMARK_TASKS
                                                 if t != "goal_wall")))  # fmt: skip
def test_time_limit_is_done_not_terminal(robot, task):
    _, (_, final, traj) = scripted(robot, task)
    assert traj["done"][0, 7] == 0.0
    assert traj["done"][1, 7] == 1.0 and traj["terminal"][1, 7] == 0.0
    assert final.steps[7] == 1  # the episode restarted, one step ago


# -- rewards by scripted states -------------------------------------------------------------------


@pytest.mark.parametrize("robot,task", pairs(OBSTACLE_TASKS))
def test_obstacle_reward_once(robot, task):
    _, (_, _, traj) = scripted(robot, task)
    r, progress = traj["reward"], traj["info"]["progress"]
    assert r[0, 0] == 1.0 and r[:, 0].sum() == 1.0, r[:, 0]  # +1 once, on the crossing step
    assert progress[-1, 0] == 1
    assert np.all(r[:, 1] == 0.0), r[:, 1]  # re-crossing a cleared obstacle earns nothing
    assert np.all(r[:, 2] == 0.0), r[:, 2]  # going back neither earns nor costs
    assert progress[-1, 2] == 1  # the running maximum stays


@pytest.mark.parametrize("robot", robots("gaps"))
def test_gaps_lava_ends_the_episode(robot):
    _, (_, _, traj) = scripted(robot, "gaps")
    info = traj["info"]
    hit = int(np.argmax(info["task_ended"][:, 4]))
    assert info["task_ended"][hit, 4] == 1.0 and traj["reward"][hit, 4] == -1.0
    assert traj["terminal"][hit, 4] == 1.0 and info["score"][hit, 4] == 0.0


@pytest.mark.parametrize("robot", robots("gaps"))
def test_gaps_start_platform_is_not_lava(robot):
    # Noisy resets press feet up to 7 cm into the start platform, below the lava plane's height
    # (5 cm under the platform tops): that is standing on the platform, not touching a gap.
    env = make(robot, "gaps")
    run = program(robot, "gaps")
    no = np.zeros((B, env.mj_model.nq), bool), np.zeros((B, env.mj_model.nq), np.float32)
    nov = np.zeros((B, env.mj_model.nv), bool), np.zeros((B, env.mj_model.nv), np.float32)
    course = jax.tree.map(np.array, courses(env))
    ended = []
    for seed in range(12):
        batch = jax.random.split(jax.random.PRNGKey(100 + seed), B)
        _, _, traj = run(batch, *no, *nov, np.zeros(B, np.int32), np.zeros(B, np.int32), course,
                         np.zeros(B, bool))  # fmt: skip
        ended.append(np.asarray(traj["info"]["task_ended"]))
    assert np.all(np.concatenate(ended) == 0.0)


@pytest.mark.parametrize("robot", robots("stairs"))  # Humanoid: opt-in, as its Stairs program
def test_contact_cap_keeps_the_physics_on_stairs(robot):
    # The XMLs keep only the deepest `max_contact_points` contacts; with five step boxes MJX
    # would emit several times more, nearly all inactive. States come from robots dropped onto
    # the stairs at 16 places (up, platform edges, down) under random actions, simulated
    # without the cap; from each state, one capped and one uncapped physics step must keep the
    # same active contacts and reach the same next state. (Whole trajectories are no test:
    # a contact at distance ~0 switches on or off with float rounding, and its impulse then
    # sends a falling Humanoid 0.1 rad elsewhere within two control steps; a 1e-6 m nudge of
    # the uncapped start does the same.)
    env = make(robot, "stairs")
    cap = physics.contact_cap(env.mj_model)
    capped, free = env.model, mjx.put_model(physics.without_contact_cap(env.mj_model), impl="jax")
    n, steps = 16, 12
    course = jax.jit(jax.vmap(env.sample_course))(jax.random.split(jax.random.PRNGKey(3), n))
    piece = np.linspace(1, 2 * env.config.num_steps - 1, n).astype(int)
    x = course.start[np.arange(n), piece] + 0.4 * course.length[np.arange(n), piece]
    height = course.height[np.arange(n), piece]
    qpos = np.tile(env.mj_model.qpos0, (n, 1)).astype(np.float32)
    qpos[:, X_QPOS[robot]], qpos[:, Z_QPOS[robot]] = x, height + 1.25
    actions = jax.random.uniform(jax.random.PRNGKey(4), (steps, n, env.spec.action_size),
                                 minval=-1.0, maxval=1.0)  # fmt: skip
    fields = ("qpos", "qvel", "ctrl", "qacc_warmstart")  # what a step starts from

    def one_step(model, course, s):
        d = mjx.make_data(model, impl="jax").replace(**s)
        pose = mjx.kinematics(model, d)  # where the steps go: under the robot
        d = mjx.step(env.arrange(model, course, env.torso_x(pose), env.robot_extent(pose)), d)
        dist = d._impl.contact.dist
        deepest = jnp.sort(jnp.where(dist < 0, dist, jnp.inf))[:cap]  # the active ones, sorted
        return {k: getattr(d, k) for k in fields}, deepest

    def stacked(outs):  # qpos, qvel, active contacts as (robot, substep, .)
        parts = [(o[0]["qpos"], o[0]["qvel"], o[1]) for o in outs]
        return [np.stack(x, 1) for x in zip(*parts, strict=True)]

    # The uncapped step also makes the rollout, in a Python loop: one compilation per model.
    step = jax.jit(jax.vmap(one_step, in_axes=(None, 0, 0)))  # batched over the robots
    d0 = mjx.make_data(free, impl="jax")
    s = {k: jnp.broadcast_to(getattr(d0, k), (n, *getattr(d0, k).shape)) for k in fields}
    s["qpos"] = jnp.asarray(qpos)
    # Committed to the device like the step's outputs that replace it: an uncommitted first
    # state would make the second call lower and compile each program again.
    s = jax.device_put(s, jax.devices()[0])
    out_a, out_c = [], []
    for t in range(steps * env.substeps):
        s["ctrl"] = actions[t // env.substeps]
        out_c.append(step(capped, course, s))
        out_a.append(step(free, course, s))
        s = dict(out_a[-1][0])
    (qa, va, active_a), (qc, vc, active_c) = stacked(out_a), stacked(out_c)
    assert mjx.make_data(free, impl="jax")._impl.ncon > 3 * cap  # the cap matters here
    on_steps = np.isfinite(active_a).sum(-1)
    assert 0 < on_steps.max() < cap  # contacts happen, within the cap
    np.testing.assert_array_equal(np.isfinite(active_c), np.isfinite(active_a))
    np.testing.assert_allclose(np.where(np.isfinite(active_a), active_c, 0),
                               np.where(np.isfinite(active_a), active_a, 0), atol=1e-6)  # fmt: skip
    # With the same active contacts, what remains is the solver's: 4 Newton iterations (the
    # XMLs' setting) do not converge, and the uncapped problem has more (inactive) rows, so a
    # Humanoid on the steps lands up to ~3e-3 apart in one velocity of up to ~50 (1e-4 of it).
    np.testing.assert_allclose(qc, qa, atol=5e-5)
    np.testing.assert_allclose(vc, va, rtol=1e-4, atol=5e-3)


@pytest.mark.parametrize("robot", robots("pole_balance"))
def test_pole_balance_failure(robot):
    _, (_, _, traj) = scripted(robot, "pole_balance")
    assert traj["reward"][0, 4] == 0.0 and traj["terminal"][0, 4] == 1.0
    assert traj["info"]["task_ended"][0, 4] == 1.0 and traj["info"]["fallen"][0, 4] == 0.0
    assert np.all(traj["reward"][:, 0] == 1.0)  # upright pole: +1 per step


@pytest.mark.parametrize("robot", envs.ROBOTS)
def test_back_wall_stops_the_robot_walking_backwards(robot):
    # As published: the obstacle courses have a back wall at x = -4 (the published corridor);
    # GoalWall and PoleBalance have none. MuJoCo C: the robot thrown backwards from x = -3.
    def min_torso_x(task):
        env = make(robot, task)
        m, torso = env.mj_model, env.robot.body_ids[0]
        d = mujoco.MjData(m)
        d.qpos[X_QPOS[robot]], d.qvel[X_QPOS[robot]] = -3.0, -4.0
        xs = []
        for _ in range(400):
            mujoco.mj_step(m, d)
            xs.append(d.xpos[torso, 0])
        return min(xs)

    for task in ("hurdles", "gaps"):
        assert -4.0 < min_torso_x(task) < -3.8, task  # the torso capsule (r 0.07) at the wall
    assert min_torso_x("pole_balance") < -4.5


@pytest.mark.parametrize("robot", robots("goal_wall"))
def test_goal_wall_hits(robot):
    _, (_, _, traj) = scripted(robot, "goal_wall")
    ended, r = traj["info"]["task_ended"], traj["reward"]
    for row, expected in ((4, 1.0), (6, 0.0), (7, 0.0)):  # in target, too low, robot past line
        hit = int(np.argmax(ended[:, row]))
        assert ended[hit, row] == 1.0 and traj["terminal"][hit, row] == 1.0, row
        assert r[hit, row] == expected and r[:, row].sum() == expected, (row, r[:, row])


@pytest.mark.parametrize("robot", robots("goal_wall"))
def test_goal_wall_scores_where_the_ball_first_touches(robot):
    """Published: the ball's (y, z) at its first wall contact decides. Row 0 touches 5 cm above
    the target and slides down into it within the control step: no score. Row 1 touches inside
    and slides up out of it: a score."""
    s = Script(robot, "goal_wall")
    env = s.env
    a, d = env.ball_qpos, env.ball_dof
    base = np.array(env.mj_model.body_pos[env.ball_body]) if robot == "walker" else 0.0
    r = float(env.mj_model.geom_size[env.ball_geom][0])
    for row, z, vz in ((0, 1.45, -6.0), (1, 1.35, 6.0)):
        target = np.array([env.wall_x - r + 0.005, 0.0, z]) - base  # 5 mm into the wall
        vertical = 1 if robot == "walker" else 2
        s.qpos(row, a, target[0])
        s.qpos(row, a + vertical, target[2])
        if robot == "humanoid":
            s.qpos(row, a + 1, target[1])
        s.qvel(row, d, 0.5)  # pressed against the wall while sliding along it
        s.qvel(row, d + vertical, vz)
    _, _, traj = s.run()
    ended, reward = traj["info"]["task_ended"], traj["reward"]
    assert ended[0, 0] == 1.0 and ended[0, 1] == 1.0  # both hit in the first control step
    assert reward[0, 0] == 0.0 and reward[0, 1] == 1.0, reward[0, :2]


def _roll_ball(m, env, steps=150):
    """The ball's (qpos, qvel) over `steps` physics steps after starting on the floor at 2 m/s
    away from the robot, sliding (no spin)."""
    d = mujoco.MjData(m)
    a, v = env.ball_qpos, env.ball_dof
    radius = float(m.geom_size[env.ball_geom][0])
    if env.planar:  # slides x, z are offsets from the body's start height
        d.qpos[a + 1] = radius - float(m.body_pos[env.ball_body][2])
    else:
        d.qpos[a + 2] = radius
    d.qvel[v] = 2.0
    n_pos, n_vel = (3, 3) if env.planar else (7, 6)
    out = []
    for _ in range(steps):
        mujoco.mj_step(m, d)
        out.append(np.concatenate([d.qpos[a : a + n_pos], d.qvel[v : v + n_vel]]))
    return np.array(out)


@pytest.mark.parametrize("robot", envs.ROBOTS)
def test_goal_wall_ball_rolls_as_published(robot):
    env = make(robot, "goal_wall")
    ours = _roll_ball(scene_model(env), env)
    published = _roll_ball(scene_model(env, published_ball_condim=6), env)
    # The explicit ball-floor pair reproduces the prioritized condim-6 contact (MuJoCo C).
    np.testing.assert_allclose(ours, published, atol=1e-6)
    # ...where a plain condim-3 contact would not roll the ball the same way.
    sliding_only = _roll_ball(scene_model(env, published_ball_condim=3), env)
    assert np.abs(sliding_only - published).max() > 1e-3
    # The ball slid, then rolled: it moved on and slowed down.
    assert 0.5 < ours[-1, 0] - ours[0, 0] and 0 < ours[-1, -6 if robot == "humanoid" else -3] < 2


@pytest.mark.parametrize("robot", envs.ROBOTS)
def test_goal_wall_ball_robot_contacts_are_capped(robot):
    env = make(robot, "goal_wall")
    m = env.mj_model
    d = mujoco.MjData(m)
    torso = env.robot.body_ids[0]
    mujoco.mj_forward(m, d)
    a = env.ball_qpos
    if env.planar:  # move the ball onto the torso
        d.qpos[a] = d.xpos[torso][0] - m.body_pos[env.ball_body][0]
        d.qpos[a + 1] = d.xpos[torso][2] - m.body_pos[env.ball_body][2]
    else:
        d.qpos[a : a + 3] = d.xpos[torso]
    mujoco.mj_forward(m, d)
    ball_contacts = [c for c in d.contact[: d.ncon] if env.ball_geom in (c.geom1, c.geom2)]
    assert ball_contacts
    for c in ball_contacts:  # robot geoms only: the floor and the wall are far
        assert c.dim == 3 and np.allclose(c.friction, [0.7, 0.7, 0.005, 0.005, 0.005])
    # In MJX they join the robot's capped condim-3 group: only the ball-floor (condim 6) and
    # ball-wall (condim 1) pairs come on top of the cap.
    assert int(env._template._impl.ncon) == physics.contact_cap(m) + 2


@pytest.mark.parametrize("robot", robots("stairs"))
def test_stairs_height_is_relative(robot):
    s, (_, final, traj) = scripted(robot, "stairs")
    env = s.env
    h = env.robot.height_feature
    # Row 6 hovers 1.3 m over the 6th step (1.2 m up): valid, its height feature ~1.3.
    assert traj["info"]["fallen"][0, 6] == 0.0
    assert abs(traj["features"][0, 6, h] - 1.3) < 0.05
    assert abs(traj["proprio"][0, 6, 0] - traj["features"][0, 6, h]) < 1e-5
    # The fall test reads the height above the step: 0.4 m above it (1.6 m above the floor) is
    # a fall, 1.3 m above it is not; over the floor before the stairs 1.6 m is no fall.
    data = jax.tree.map(lambda a: jnp.asarray(a[6]), final.data)
    course = jax.tree.map(lambda a: jnp.asarray(a[6]), final.task.course)
    x_on_step = float(course.start[5] + course.length[5] / 2)

    @jax.jit
    def fallen_at(x, z):
        q = data.qpos.at[X_QPOS[robot]].set(x).at[Z_QPOS[robot]].set(z)
        d = mjx.kinematics(env.model, data.replace(qpos=q))
        return env.robot.has_fallen(d, env.goal_features(d, course))

    assert bool(fallen_at(x_on_step, 1.2 + 0.4))
    assert not bool(fallen_at(x_on_step, 1.2 + 1.3))
    assert not bool(fallen_at(1.0, 1.6))


# -- courses: randomization and observations ----------------------------------------------------


def within(a, lo, hi, tol=1e-3):
    """Inside [lo, hi] up to float32 rounding of positions ~400 m down the course."""
    a = np.asarray(a)
    return bool(np.all(a >= lo - tol) and np.all(a <= hi + tol))


@pytest.mark.parametrize("robot", envs.ROBOTS)
@pytest.mark.parametrize("task", ("limbo", "hurdles_limbo"))
def test_every_bar_can_be_passed_in_a_valid_state(robot, task):
    # Passing a bar takes the torso under it, and the robot must stay valid: torso at least 0.9 m
    # high, and for the Walker |pitch| <= 1.4 rad (appendix B.1, B.2). The lowest the top of the
    # torso capsule (centred on the body) can then be: the Walker's, along the body's z axis,
    # tilted by 1.4 rad; the Humanoid's, across the body, held level. Appendix A's Humanoid bars,
    # U(0.9, 1.2), fail this (0.9 < 0.97): the published U(1.0, 1.3) is used.
    m = make(robot, task).mj_model
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "torso")
    assert m.geom_type[torso] == mujoco.mjtGeom.mjGEOM_CAPSULE and not np.any(m.geom_pos[torso])
    radius, half = m.geom_size[torso][:2]
    lowest_top = 0.9 + radius + (half * np.cos(1.4) if robot == "walker" else 0.0)
    assert make(robot, task).config.bar_height[0] > lowest_top + 0.02  # 2 cm to spare


@pytest.mark.parametrize("robot", envs.ROBOTS)
def test_course_randomization(robot):
    many = jax.random.split(jax.random.PRNGKey(3), 256)
    draw = lambda task: jax.device_get(jax.jit(jax.vmap(make(robot, task).sample_course))(many))  # noqa: E731
    bars = {"walker": (1.2, 1.5), "humanoid": (1.0, 1.3)}[robot]  # Humanoid: published, not A
    c = draw("hurdles")
    assert within(c.x[:, 0] - 1.0, 3, 6) and within(np.diff(c.x, axis=1), 3, 6)
    assert within(c.half_height, 0.1, 0.3)
    assert c.half_height.min() < 0.11 and c.half_height.max() > 0.29  # the range is used
    c = draw("limbo")
    assert within(c.height, *bars) and within(np.diff(c.x, axis=1), 3, 6)
    c = draw("hurdles_limbo")
    assert within(c.size[:, 0::2], 0.1, 0.3) and within(c.size[:, 1::2], *bars)
    c = draw("stairs")
    steps = np.concatenate([c.length[:, :10], c.length[:, 11:]], axis=1)
    assert within(steps, 0.5, 1.0) and np.allclose(c.length[:, 10], 6.0)
    assert np.allclose(c.start[:, 0], 3.0)
    assert np.allclose(c.start[:, 1:], c.start[:, :-1] + c.length[:, :-1], atol=1e-4)
    np.testing.assert_allclose(c.height[0], [0.2 * k for k in range(1, 11)] + [2.0]
                               + [2.0 - 0.2 * k for k in range(10)], atol=1e-6)  # fmt: skip
    assert c.centres.shape[1] == 20
    c = draw("gaps")
    lengths = {"walker": (0.5, 2.5), "humanoid": (1.0, 2.5)}[robot]
    assert np.allclose(c.gap_start[:, 0], 4.0)
    assert within(c.platform_start - c.gap_start, 0.2, 0.7)
    assert within(c.platform_length, *lengths)
    assert np.allclose(c.gap_start[:, 1:], c.platform_start[:, :-1] + c.platform_length[:, :-1],
                       atol=1e-4)  # fmt: skip


def geometry_of_pool(env, final, row):
    """World positions (from the simulation) and sizes of the pool geoms in row `row`."""
    pos = np.asarray(final.data.geom_xpos[row])[env.pool_ids]
    course = jax.tree.map(lambda a: jnp.asarray(a[row]), final.task.course)
    data = jax.tree.map(lambda a: jnp.asarray(a[row]), final.data)
    model = env.arrange(env.model, course, env.torso_x(data), env.robot_extent(data))
    return pos, np.asarray(model.geom_size)[env.pool_ids]


def test_one_slot_pool_holds_the_nearest_obstacle():
    from hsdjax.envs.tasks.base import TaskEnv, count_behind

    xs = jnp.array([4.0, 8.0, 13.0])
    # Before the first, between (switching midway: 6 and 10.5), past the last.
    for x, expected in [(-3.0, 0), (5.9, 0), (6.1, 1), (10.4, 1), (10.6, 2), (40.0, 2)]:
        got = TaskEnv.nearest(xs, count_behind(xs, jnp.float32(x)), jnp.float32(x))
        assert int(got) == expected, (x, int(got))


def test_stairs_pool_holds_the_step_a_leg_stretched_ahead_touches():
    """A valid Walker pose at the end of a 0.5 m step with the left leg raised forward. In the
    whole course as MuJoCo C geoms (every step a box), that leg touches the third step ahead;
    the pool must hold that step, where the leg touches it too. (Placed around the torso, the
    5 slots reached only 1 m past the torso's piece, and this step was missing.)"""
    env = envs.make("walker", "stairs", step_length=(0.5, 0.5))
    course = jax.tree.map(np.asarray, jax.jit(env.sample_course)(jax.random.PRNGKey(0)))
    qpos = np.array([1.336, 3.998, 0.005, 1.201, -0.964, -0.651, 1.509, -0.216, -0.012])
    step = 4  # x in [5.0, 5.5], top 1.0
    centre = (course.start[step] + course.length[step] / 2, 0.0, course.height[step] / 2)
    size = (course.length[step] / 2, 8.0, course.height[step] / 2)

    def leg_distance(model, box):  # signed distance (< 0: inside) of the left leg to geom `box`
        data = mujoco.MjData(model)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        legs = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
                for g in ("left_leg", "left_foot")]  # fmt: skip
        return min(mujoco.mj_geomDistance(model, data, g, box, 1.0, None) for g in legs)

    spec = env.scene_spec(env.robot)
    spec.worldbody.add_geom(name="whole_course_step", type=mujoco.mjtGeom.mjGEOM_BOX,
                            pos=list(map(float, centre)), size=list(map(float, size)))  # fmt: skip
    whole = spec.compile()
    box = mujoco.mj_name2id(whole, mujoco.mjtObj.mjOBJ_GEOM, "whole_course_step")
    assert leg_distance(whole, box) < 0  # the premise: the leg is inside that step

    pose = mjx.make_data(env.model, impl="jax").replace(qpos=jnp.asarray(qpos, jnp.float32))
    pose = mjx.kinematics(env.model, pose)
    placed = env.arrange(env.model, jax.tree.map(jnp.asarray, course), env.torso_x(pose),
                         env.robot_extent(pose))  # fmt: skip
    pooled = copy.copy(env.mj_model)
    ids = env.pool_ids
    pooled.geom_pos[ids] = np.asarray(placed.geom_pos)[ids]
    pooled.geom_size[ids] = np.asarray(placed.geom_size)[ids]
    slot = [g for g in ids if np.allclose(pooled.geom_pos[g], centre, atol=1e-5)]
    assert len(slot) == 1, "the pool does not hold the step under the leg"
    np.testing.assert_allclose(pooled.geom_size[slot[0]], size, atol=1e-5)
    assert leg_distance(pooled, slot[0]) < 0


@pytest.mark.parametrize("robot,task", pairs(OBSTACLE_TASKS))
def test_observation_matches_course_and_simulation(robot, task):
    s, (_, final, traj) = scripted(robot, task)
    env, row = s.env, 5
    extra = np.asarray(traj["extra"][-1, row])
    c = jax.tree.map(lambda a: np.asarray(a[row]), final.task.course)
    x = float(final.data.xpos[row, env.robot.body_ids[0], 0])
    pos, size = geometry_of_pool(env, final, row)
    if task in ("hurdles", "limbo", "hurdles_limbo"):
        k = 1 if task == "hurdles_limbo" else 0
        nxt = int(np.sum(c.x < x))
        assert abs(extra[k] - (c.x[nxt] - x)) < 1e-4
        # The pool geom at that obstacle, as simulated, has the observed position and height.
        g = int(np.argmin(np.abs(pos[:, 0] - c.x[nxt])))
        assert abs(pos[g, 0] - (x + extra[k])) < 1e-4
        is_bar = task == "limbo" or (task == "hurdles_limbo" and nxt % 2 == 1)
        if is_bar:  # capsule of radius 0.1 lying across: its top is centre + 0.1
            top = pos[g, 2] + 0.1
            assert abs(top - (c.height[nxt] + 0.2)) < 1e-5
        else:  # box: its top is centre + half height; published geometry puts it at 1.5h + 0.01
            h = c.size[nxt] if task == "hurdles_limbo" else c.half_height[nxt]
            top = pos[g, 2] + size[g, 2]
            assert abs(top - (1.5 * h + 0.01)) < 1e-5
        assert abs(extra[k + 1] - top) < 1e-5
        if task == "hurdles_limbo":
            assert extra[0] == float(nxt % 2)
        assert extra[-1] == 1.0
    elif task == "stairs":
        nxt = int(np.sum(c.centres < x))
        assert abs(extra[0] - (c.centres[nxt] - x)) < 1e-4
        assert abs(extra[1] - (c.centres[nxt + 1] - x)) < 1e-4
        # The first step (3 m ahead of the start) is in the pool: simulated box = course piece.
        g = int(np.argmin(np.abs(pos[:, 0] - (c.start[0] + c.length[0] / 2))))
        assert abs(pos[g, 2] + size[g, 2] - 0.2) < 1e-5 and abs(2 * size[g, 0] - c.length[0]) < 1e-5
    elif task == "gaps":
        assert abs(extra[0] - (c.gap_start[0] - x)) < 1e-4
        assert abs(extra[1] - (c.platform_start[0] - x)) < 1e-4
        g = int(np.argmin(np.abs(pos[:, 0] - (c.platform_start[0] + c.platform_length[0] / 2))))
        assert abs(pos[g, 2] + size[g, 2]) < 1e-5  # platform tops at z = 0
        assert abs(2 * size[g, 0] - c.platform_length[0]) < 1e-5


@pytest.mark.parametrize("robot", robots("goal_wall"))
def test_goal_wall_observation(robot):
    s, (_, final, traj) = scripted(robot, "goal_wall")
    env, row = s.env, 5
    ball = np.asarray(final.data.xpos[row, env.ball_body])
    torso = np.asarray(final.data.xpos[row, env.robot.body_ids[0]])
    extra = np.asarray(traj["extra"][-1, row])
    distance = {"walker": 2.5, "humanoid": 1.0}[robot]
    assert abs(ball[0] - distance) < 0.05  # placed ahead of the robot, with small noise
    assert abs(extra[0] - (ball[0] - torso[0])) < 1e-4
    assert abs(extra[1 if robot == "walker" else 2] - ball[2]) < 1e-4
    assert abs(env.wall_x - distance - 4.0) < 1e-6


@pytest.mark.parametrize("robot", robots("pole_balance"))
def test_pole_observation(robot):
    s, (_, final, traj) = scripted(robot, "pole_balance")
    env, row = s.env, 5
    extra = np.asarray(traj["extra"][-1, row])
    q = np.asarray(final.data.qpos[row])
    v = np.asarray(final.data.qvel[row])
    if robot == "walker":
        np.testing.assert_allclose(extra, [q[env.pole_qpos], v[env.pole_dof]], atol=1e-6)
    else:
        np.testing.assert_allclose(extra[:4], q[env.pole_qpos : env.pole_qpos + 4], atol=1e-6)
        np.testing.assert_allclose(extra[4:], v[env.pole_dof : env.pole_dof + 3], atol=1e-6)
    assert env.spec.proprio_size == env.robot.proprio_size  # the pole is not proprioception
