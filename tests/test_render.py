"""Headless rendering (hsdjax.render): Walker Hurdles, 64x48 pixels, 3 steps."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import skip_without_gl
from PIL import Image

from hsdjax import envs, render
from hsdjax.cli import main

W, H = 64, 48


def red(frames: np.ndarray) -> np.ndarray:
    """Pixels of the obstacles' colour (0.8, 0.3, 0.3), shaded: red over twice green and blue
    (the walker's (0.7, 0.5, 0.3) and the blue floor are not)."""
    r, g, b = np.moveaxis(frames.astype(int), -1, 0)
    return (r > 40) & (r > 2 * g) & (r > 2 * b)


@pytest.fixture(scope="module")
def walker_hurdles():
    skip_without_gl()
    env = envs.make("walker", "hurdles", num_obstacles=8)
    traj = render.rollout(env, jax.random.PRNGKey(0), 3)
    # Hurdles in front of the torso (x ~ 0), all within the side view (x in about [-2.4, 2.4]):
    # hurdle 0 is in the pool (the model draws it), hurdle 1 at x = 1.8 only in the overlay.
    n = traj.course.x.shape[1]
    x = np.broadcast_to(0.8 + 1.0 * np.arange(n, dtype=np.float32), traj.course.x.shape)
    course = traj.course.replace(x=x, half_height=np.full_like(x, 0.3))
    return env, traj.replace(course=course)


def test_rollout_records_one_environment(walker_hurdles):
    env, traj = walker_hurdles
    assert len(traj) == 4  # the reset state and 3 steps
    assert traj.qpos.shape == (4, env.mj_model.nq) and traj.qvel.shape == (4, env.mj_model.nv)
    assert traj.torso.shape == (4, 3) and traj.course.x.shape == (4, 8)
    assert np.all(np.abs(traj.torso[:, 0]) < 0.5) and np.all(traj.torso[:, 2] > 0.8)


def test_frames_show_robot_pool_and_course(walker_hurdles):
    env, traj = walker_hurdles
    frames = render.render_frames(env, traj, W, H)
    assert frames.shape == (4, H, W, 3) and frames.dtype == np.uint8
    assert frames.reshape(4, -1).std(axis=1).min() > 10  # not blank or uniform
    assert not np.array_equal(frames[0], frames[-1])  # the walker moved

    # The overlay draws hurdle 1 (not in the pool), to the right of the torso (x runs right).
    pool_only = render.render_frames(env, traj, W, H, draw_course=False)
    added = red(frames[0]) & ~red(pool_only[0])
    assert added.sum() > 5
    assert np.flatnonzero(added.any(axis=0)).min() > W // 2

    # `arrange` puts hurdle 0 (the pool's) in front of the torso: move the whole course away and
    # it is gone; what disappears is obstacle-red, right of the centre as well.
    far = traj.replace(course=traj.course.replace(x=traj.course.x + 100.0))
    empty = render.render_frames(env, far, W, H, draw_course=False)
    pool_hurdle = red(pool_only[0]) & ~red(empty[0])
    assert pool_hurdle.sum() > 5
    assert np.flatnonzero(pool_hurdle.any(axis=0)).min() > W // 2
    assert not red(empty[0]).any()


def test_writers(walker_hurdles, tmp_path):
    env, traj = walker_hurdles
    frames = render.render_frames(env, traj, W, H, camera="wide")
    strip = render.save(frames, tmp_path / "strip.png", strip_frames=3)
    with Image.open(strip) as im:
        assert im.size == (3 * W, H)
        assert np.array_equal(np.asarray(im.convert("RGB"))[:, :W], frames[0])
    gif = render.save(frames, tmp_path / "clip.gif", fps=40)
    with Image.open(gif) as im:
        assert im.size == (W, H) and im.n_frames == 4
    pytest.importorskip("imageio_ffmpeg")
    mp4 = render.save(frames, tmp_path / "clip.mp4", fps=40)
    assert mp4.stat().st_size > 0


def test_course_table_covers_every_task():
    assert set(render.COURSE_GEOMS) == set(envs.TASKS)


def test_cli_rejects_bad_output_and_task(capsys):
    with pytest.raises(SystemExit, match=r"\.mp4', '\.gif', '\.png'"):
        main(["render", "--robot", "walker", "--task", "hurdles", "--out", "clip.avi"])
    with pytest.raises(SystemExit):
        main(["render", "--task", "nope", "--out", "clip.gif"])
    assert "invalid choice: 'nope'" in capsys.readouterr().err
