"""Headless rendering of environments with MuJoCo's `mujoco.Renderer`: videos, strips, overviews.

    traj = rollout(env, jax.random.PRNGKey(0), steps=200)        # random actions by default
    frames = render_frames(env, traj, width=480, height=320)     # (T, H, W, 3) uint8
    save(frames, "walker_hurdles.mp4", fps=1 / env.spec.control_dt)   # or .gif, or .png (strip)
    overview("walker", "docs/tasks_walker.png")                  # one tile per benchmark task

What a frame shows is what the simulation sees: the recorded qpos / qvel are copied into a
`mujoco.MjData` of `env.mj_model`, the task's pool of obstacle geoms is placed where
`env.arrange` puts it for that state (written into a private copy of the MjModel), and the rest of
the course, the obstacles not currently in the pool, is drawn as extra visual geoms appended to
the renderer's scene (`course_geoms` has one small function per task). The camera tracks the
torso: a side view for the Walker, a 3/4 view from behind for the Humanoid (`TrackingCamera`).
The Walker's cameras draw the corridor-wide (16 m) obstacles 2 m wide (`half_width`), a
picture-only narrowing: seen from inside the corridor, full-width ones run past the camera.

OpenGL backend. MuJoCo reads `MUJOCO_GL` once, when `mujoco` is first imported (`import hsdjax`
does that), and by default picks GLFW, which needs a display. Two ways to render headless:

* set it in the shell, before Python starts: `MUJOCO_GL=egl hsdjax render ...` (or `osmesa`);
  `os.environ["MUJOCO_GL"] = "egl"` also works if it runs before the first `import mujoco` /
  `import hsdjax`. An explicit choice is used as is (MuJoCo's own import fails if it names a
  backend whose library is missing, e.g. `osmesa` without libOSMesa).
* leave it unset: the first render probes `egl`, then `osmesa`, each in a short subprocess (a
  failed attempt in this process would pin PyOpenGL to the wrong platform), and installs the
  first that renders as the context class `mujoco.Renderer` uses. `gl_backend()` tells which.

EGL with Mesa (libEGL / libgbm, software llvmpipe without a GPU) renders on a CPU-only Linux
machine; OSMesa needs libOSMesa (`apt-get install libosmesa6`).
"""

from __future__ import annotations

import copy
import dataclasses
import os
import subprocess
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from hsdjax.seeds import check_seed as _check_seed

HEADLESS_BACKENDS = ("egl", "osmesa")
FORMATS = (".mp4", ".gif", ".png")
DEFAULT_OBSTACLE_RGBA = (0.8, 0.3, 0.3, 1.0)


class RenderError(RuntimeError):
    """Rendering is not possible here (no OpenGL backend, no video writer, bad output path)."""


# -- OpenGL backend ------------------------------------------------------------------------------

_BACKEND: str | None = None
_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string(
    "<mujoco><worldbody><light pos='0 0 3'/><geom type='sphere' size='1'/></worldbody></mujoco>")
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
with mujoco.Renderer(m, 8, 8) as r:
    r.update_scene(d)
    assert r.render().any(), "blank image"
"""


def _probe(backend: str) -> str | None:
    """None if a fresh process renders with `backend`, else why not."""
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                           text=True, timeout=120)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as e:
        return repr(e)
    if p.returncode == 0:
        return None
    lines = (p.stderr or p.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit code {p.returncode}"


def _install(backend: str) -> None:
    """Makes `mujoco.Renderer` create `backend` contexts in this process."""
    from mujoco.rendering.classic import gl_context

    pinned = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL.platform" in sys.modules and pinned not in (None, backend):
        raise RenderError(f"PyOpenGL is already loaded for platform {pinned!r}")
    os.environ["PYOPENGL_PLATFORM"] = backend
    os.environ["MUJOCO_GL"] = backend  # subprocesses agree
    if backend == "egl":
        from mujoco.egl import GLContext
    else:
        from mujoco.osmesa import GLContext
    gl_context.GLContext = GLContext


def gl_backend() -> str:
    """The OpenGL backend renders use in this process, chosen on first call (module docstring)."""
    global _BACKEND
    if _BACKEND is not None:
        return _BACKEND
    from mujoco.rendering.classic import gl_context

    chosen = getattr(gl_context, "_MUJOCO_GL", os.environ.get("MUJOCO_GL", "")).lower().strip()
    if chosen in ("egl", "osmesa", "glx", "glfw"):
        _BACKEND = chosen  # the user's explicit choice, set before mujoco was imported
        return chosen
    errors = []
    for backend in HEADLESS_BACKENDS:
        why = _probe(backend)
        if why is None:
            try:
                _install(backend)
            except (RenderError, ImportError, OSError) as e:
                why = str(e)
            else:
                _BACKEND = backend
                return backend
        errors.append(f"{backend}: {why}")
    raise RenderError(
        "no headless OpenGL backend works here (" + "; ".join(errors) + "). Install Mesa's EGL "
        "(apt-get install libegl1 libgbm1) or OSMesa (libosmesa6), or set MUJOCO_GL before "
        "starting Python."
    )


def make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """A `mujoco.Renderer` on the headless backend; `model`'s offscreen buffer grows to fit."""
    backend = gl_backend()
    vis = model.vis.global_
    vis.offwidth, vis.offheight = max(vis.offwidth, width), max(vis.offheight, height)
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # GL context or MjrContext creation; anything else is a bug upstream
        raise RenderError(f"cannot render with MUJOCO_GL={backend}: {e}") from e


# -- trajectories --------------------------------------------------------------------------------


@struct.dataclass
class Trajectory:
    """What rendering needs of a sequence of states of one environment (leading axis: time)."""

    qpos: jax.Array  # (T, nq)
    qvel: jax.Array  # (T, nv)
    torso: jax.Array  # (T, 3) torso position
    extent: jax.Array  # (T, 2) the x span the robot's geoms may touch (tasks' `robot_extent`)
    course: Any  # the task's course pytree with a leading T axis, or None (pre-training)

    def __len__(self) -> int:
        return int(self.qpos.shape[0])


def _torso_id(env) -> int:
    return int(env.robot.body_ids[0])


def _course(state) -> Any:
    from hsdjax.envs.tasks.base import TaskState

    return state.task.course if isinstance(state.task, TaskState) else None


def record(env, state) -> Trajectory:
    """The `Trajectory` fields of a State (one environment, or stacked along a time axis)."""
    data = state.data
    torso = data.xpos[..., _torso_id(env), :]
    if hasattr(env, "robot_extent"):
        extent = env.robot_extent(data)
    else:  # pre-training: no course, nothing placed by it
        extent = jnp.stack([torso[..., 0], torso[..., 0]], axis=-1)
    return Trajectory(data.qpos, data.qvel, torso, extent, _course(state))


def as_trajectory(env, states) -> Trajectory:
    """A Trajectory from a Trajectory, a State, a time-stacked State or a list of States."""
    if isinstance(states, Trajectory):
        traj = states
    elif isinstance(states, Sequence):
        if not states:
            raise ValueError("no states to render")
        traj = jax.tree.map(lambda *xs: jnp.stack(xs), *[record(env, s) for s in states])
    else:
        traj = record(env, states)
        if traj.qpos.ndim == 1:
            traj = jax.tree.map(lambda x: x[None], traj)
    if traj.qpos.ndim != 2:
        raise ValueError(
            f"expected the states of one environment (qpos of shape (T, nq)), got qpos of shape "
            f"{traj.qpos.shape}: render a batch one environment at a time"
        )
    return jax.device_get(traj)


def rollout(
    env, key: jax.Array, steps: int, policy: Callable | None = None, keep: Callable | None = None
) -> Trajectory | tuple[Trajectory, Any]:
    """`steps` control steps of one environment from `env.reset`, in one jitted scan.

    Actions are uniform in [-1, 1] unless `policy(obs, key) -> action` is given (a traceable
    function of the `Observation` the environment returns). Returns the `Trajectory` of the
    initial state and of every step (T = steps + 1); episodes that end reset inside `env.step`.
    With `keep(state) -> pytree`, returns (the Trajectory, `keep` of the State after every step,
    leading axis steps), e.g. rewards or info to caption the frames with.
    """
    if steps < 0:
        raise ValueError(f"steps={steps} must be >= 0")
    k_reset, k_act = jax.random.split(key)
    nu = env.spec.action_size

    def act(obs, k):
        if policy is None:
            return jax.random.uniform(k, (nu,), minval=-1.0, maxval=1.0)
        return policy(obs, k)

    @jax.jit
    def run(k_reset, k_act):
        s0 = env.reset(k_reset)

        def body(s, k):
            s = env.step(s, act(s.obs, k))
            return s, (record(env, s), None if keep is None else keep(s))

        _, (traj, kept) = jax.lax.scan(body, s0, jax.random.split(k_act, steps))
        first = jax.tree.map(lambda x: x[None], record(env, s0))
        traj = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, traj)
        return traj if keep is None else (traj, kept)

    return jax.device_get(run(k_reset, k_act))


# -- the course beyond the pool ------------------------------------------------------------------

BOX, CAPSULE = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE


def _hurdles(course):
    from hsdjax.envs.tasks.hurdles import hurdle_geom

    return [(BOX, *hurdle_geom(course.x, course.half_height))]


def _bars(x, height):
    from hsdjax.envs.tasks.base import CORRIDOR_HALF_WIDTH
    from hsdjax.envs.tasks.limbo import BAR_RADIUS, bar_geom

    size = np.tile([BAR_RADIUS, CORRIDOR_HALF_WIDTH, 0.0], (len(x), 1))
    return (CAPSULE, bar_geom(x, height), size)


def _limbo(course):
    return [_bars(course.x, course.height)]


def _hurdles_limbo(course):
    from hsdjax.envs.tasks.hurdles import hurdle_geom

    x, size = np.asarray(course.x), np.asarray(course.size)
    return [(BOX, *hurdle_geom(x[0::2], size[0::2])), _bars(x[1::2], size[1::2])]


def _stairs(course):
    from hsdjax.envs.tasks.base import CORRIDOR_HALF_WIDTH

    start, length, height = (np.asarray(a) for a in (course.start, course.length, course.height))
    pos = np.stack([start + length / 2, 0 * length, height / 2], -1)
    size = np.stack([length / 2, np.full_like(length, CORRIDOR_HALF_WIDTH), height / 2], -1)
    return [(BOX, pos, size)]


def _gaps(course):
    from hsdjax.envs.tasks.base import CORRIDOR_HALF_WIDTH
    from hsdjax.envs.tasks.gaps import PLATFORM_HALF_THICKNESS as T

    start, length = np.asarray(course.platform_start), np.asarray(course.platform_length)
    pos = np.stack([start + length / 2, 0 * length, np.full_like(length, -T)], -1)
    size = np.stack([length / 2, np.full_like(length, CORRIDOR_HALF_WIDTH),
                     np.full_like(length, T)], -1)  # fmt: skip
    return [(BOX, pos, size)]


# Every obstacle of a course as (geom type, pos (N, 3), size (N, 3)), per task. Tasks whose props
# (ball, wall, pole) are ordinary model geoms draw nothing extra.
COURSE_GEOMS: dict[str, Callable[[Any], list]] = {
    "hurdles": _hurdles,
    "limbo": _limbo,
    "hurdles_limbo": _hurdles_limbo,
    "stairs": _stairs,
    "gaps": _gaps,
    "goal_wall": lambda course: [],
    "pole_balance": lambda course: [],
    "pretrain": lambda course: [],
}


def course_geoms(task: str, course) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Every obstacle of one course (no time axis) as (geom type, pos (N, 3), size (N, 3))."""
    if course is None or task not in COURSE_GEOMS:
        return []
    return [
        (t, np.asarray(p, float), np.asarray(s, float)) for t, p, s in COURSE_GEOMS[task](course)
    ]


def _add_course(scene, obstacles, pool, model, data, near_x: float, view: float,
                half_width: float | None = None) -> int:  # fmt: skip
    """Appends the obstacles not in the pool and within `view` m of `near_x` to `scene` (at most
    `half_width` to either side of y = 0); returns how many did not fit in `scene.maxgeom`."""
    pool_ids, pool_pos = pool
    dropped = 0
    for geom_type, pos, size in obstacles:
        same = pool_ids[model.geom_type[pool_ids] == geom_type]
        if len(same):
            mat, rgba = data.geom_xmat[same[0]], model.geom_rgba[same[0]]
            placed = pool_pos[model.geom_type[pool_ids] == geom_type]
        else:
            mat, rgba = np.eye(3).ravel(), np.array(DEFAULT_OBSTACLE_RGBA)
            placed = np.zeros((0, 3))
        for p, s in zip(pos, size, strict=True):
            if abs(p[0] - near_x) > view + s[0]:
                continue
            if len(placed) and np.min(np.abs(placed - p).max(-1)) < 1e-3:
                continue  # this obstacle is in the pool right now: the model draws it
            if scene.ngeom >= scene.maxgeom:
                dropped += 1
                continue
            if half_width is not None:
                s = np.array([s[0], min(s[1], half_width), s[2]])
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], geom_type, s, p, mat, rgba)
            scene.ngeom += 1
    return dropped


# -- cameras -------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrackingCamera:
    """A free camera looking at a point that follows the torso along x (and y, `follow_y`),
    `height` m above the ground under it (Stairs' steps, 0 elsewhere), `ahead` m in front."""

    distance: float = 4.5
    azimuth: float = 90.0  # degrees; 90: from -y looking along +y (x runs to the right)
    elevation: float = -10.0
    height: float = 0.9
    ahead: float = 0.0
    follow_y: bool = False
    # Draw corridor-wide obstacles (16 m across y) only this far to either side of y = 0: a
    # picture-only narrowing that keeps a side view from inside the corridor readable (the
    # Walker never leaves y = 0). None draws them at their true width.
    half_width: float | None = None

    def mjv(self, torso: np.ndarray, ground: float) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        y = torso[1] if self.follow_y else 0.0
        cam.lookat[:] = (torso[0] + self.ahead, y, ground + self.height)
        cam.distance, cam.azimuth, cam.elevation = self.distance, self.azimuth, self.elevation
        return cam


CAMERAS = {
    ("walker", "track"): TrackingCamera(half_width=1.0),
    ("humanoid", "track"): TrackingCamera(
        distance=5.5, azimuth=55.0, elevation=-20.0, height=0.9, ahead=0.5, follow_y=True
    ),  # fmt: skip
    ("walker", "wide"): TrackingCamera(
        distance=9.0, azimuth=75.0, elevation=-15.0, height=1.0, ahead=3.5, half_width=1.0
    ),  # fmt: skip
    ("humanoid", "wide"): TrackingCamera(
        distance=11.0, azimuth=55.0, elevation=-22.0, height=0.8, ahead=4.0, follow_y=True
    ),  # fmt: skip
}


def default_camera(robot: str, kind: str = "track") -> TrackingCamera:
    try:
        return CAMERAS[(robot, kind)]
    except KeyError:
        kinds = sorted({k for _, k in CAMERAS})
        raise ValueError(f"unknown camera {kind!r}; valid: {kinds}") from None


# -- rendering -----------------------------------------------------------------------------------


GROUND_SMOOTHING = 0.15  # per frame: the camera eases onto a new step's height (Stairs)


def _smooth(values: np.ndarray, rate: float) -> np.ndarray:
    """Exponential smoothing along time, starting at the first value."""
    out = np.array(values, float)
    for t in range(1, len(out)):
        out[t] = out[t - 1] + rate * (out[t] - out[t - 1])
    return out


def _corridor_wide(model: mujoco.MjModel) -> np.ndarray:
    """World-body geoms as wide as the corridor (obstacles, Gaps' lava and start platform)."""
    from hsdjax.envs.tasks.base import CORRIDOR_HALF_WIDTH

    wide = np.abs(model.geom_size[:, 1] - CORRIDOR_HALF_WIDTH) < 1e-6
    kinds = np.isin(model.geom_type, [BOX, CAPSULE, mujoco.mjtGeom.mjGEOM_PLANE])
    return np.flatnonzero(wide & kinds & (model.geom_bodyid == 0))


def _arranged(env, traj: Trajectory):
    """Per frame: the pool's (pos, size) as `env.arrange` places it, and the ground height under
    the torso; None where the environment has no course or no pool."""
    if traj.course is None or not hasattr(env, "arrange"):
        return None, np.zeros(len(traj))
    ids = np.asarray(env.pool_ids, int)

    def one(course, x, extent):
        ground = env.surface_height(course, x)
        if len(ids) == 0:
            return jnp.zeros((0, 3)), jnp.zeros((0, 3)), ground
        m = env.arrange(env.model, course, x, extent)
        return m.geom_pos[ids], m.geom_size[ids], ground

    pos, size, ground = jax.device_get(
        jax.jit(jax.vmap(one))(traj.course, traj.torso[:, 0], traj.extent)
    )
    return (np.asarray(pos, float), np.asarray(size, float)), np.asarray(ground, float)


def render_frames(
    env,
    states,
    width: int = 480,
    height: int = 320,
    camera: TrackingCamera | str | None = None,
    draw_course: bool = True,
    view: float = 40.0,
) -> np.ndarray:
    """Renders the states of one environment; returns (T, height, width, 3) uint8 frames.

    `states`: a `Trajectory` (from `rollout`), a State, a time-stacked State or a list of States.
    `camera`: a `TrackingCamera`, "track" / "wide" (the robot's defaults; None is "track") or the
    name of a camera of the model. `draw_course` adds the obstacles not in the pool that lie
    within `view` m of the torso along x; without it the picture shows the pool only.
    """
    traj = as_trajectory(env, states)
    if isinstance(camera, TrackingCamera):
        cam = camera
    elif camera is None or (env.robot.name, camera) in CAMERAS:
        cam = default_camera(env.robot.name, camera or "track")
    elif mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0:
        cam = camera  # a camera of the model, by name
    else:
        raise ValueError(f"no camera {camera!r} in the model; try 'track' or 'wide'")
    task = getattr(env, "name", "") or env.spec.task
    model = copy.copy(env.mj_model)  # a deep copy (mj_copyModel): env.mj_model stays as is
    data = mujoco.MjData(model)
    pool, ground = _arranged(env, traj)
    ground = _smooth(ground, GROUND_SMOOTHING)
    ids = np.asarray(getattr(env, "pool_ids", []), int)
    frames = np.empty((len(traj), height, width, 3), np.uint8)
    dropped = 0
    half_width = None if isinstance(cam, str) else cam.half_width
    wide = _corridor_wide(model) if half_width is not None else np.zeros(0, int)
    if len(wide):  # before the GL context exists: it builds planes' meshes from the model
        model.geom_size[wide, 1] = half_width
    with make_renderer(model, width, height) as renderer:
        for t in range(len(traj)):
            data.qpos[:], data.qvel[:] = traj.qpos[t], traj.qvel[t]
            if pool is not None and len(ids):
                model.geom_pos[ids], model.geom_size[ids] = pool[0][t], pool[1][t]
            if len(wide):
                model.geom_size[wide, 1] = half_width
            mujoco.mj_forward(model, data)
            torso = np.asarray(traj.torso[t], float)
            renderer.update_scene(data, cam if isinstance(cam, str) else cam.mjv(torso, ground[t]))
            if draw_course and traj.course is not None:
                course = jax.tree.map(lambda a, t=t: a[t], traj.course)
                placed = pool[0][t] if pool is not None else np.zeros((0, 3))
                dropped += _add_course(renderer.scene, course_geoms(task, course), (ids, placed),
                                       model, data, torso[0], view, half_width)  # fmt: skip
            frames[t] = renderer.render()
    if dropped:
        warnings.warn(f"{dropped} obstacle geoms did not fit in the scene (maxgeom)", stacklevel=2)
    return frames


# -- writers -------------------------------------------------------------------------------------


def check_output(path: str | os.PathLike) -> str:
    """The lower-case extension of `path` if it is one `save` writes, else a ValueError."""
    ext = Path(path).suffix.lower()
    if ext not in FORMATS:
        raise ValueError(
            f"cannot write {str(path)!r}: the extension must be one of {list(FORMATS)}"
        )
    return ext


def check_size(**sizes: int) -> None:
    """A ValueError naming the first of `sizes` (steps, width, height) that is not an int >= 1."""
    for name, value in sizes.items():
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name}={value!r} must be an integer >= 1")


def check_seed(seed) -> None:
    """`hsdjax.seeds.check_seed`, numpy integers accepted (as `check_size` accepts them)."""
    _check_seed(int(seed) if isinstance(seed, np.integer) else seed)


def strip(frames: np.ndarray, count: int = 6) -> np.ndarray:
    """`count` evenly spaced frames (all of them if fewer) side by side: (H, n * W, 3)."""
    idx = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    return np.concatenate(list(frames[idx]), axis=1)


def save(frames: np.ndarray, path, fps: float = 40.0, strip_frames: int = 6) -> Path:
    """Writes `frames` (T, H, W, 3): .mp4 (imageio + imageio-ffmpeg), .gif (Pillow) or .png (a
    horizontal strip of `strip_frames` evenly spaced frames, Pillow)."""
    from PIL import Image

    ext = check_output(path)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = np.asarray(frames, np.uint8)
    if ext == ".png":
        Image.fromarray(strip(frames, strip_frames)).save(path)
    elif ext == ".gif":
        images = [Image.fromarray(f) for f in frames]
        duration = max(20, round(1000 / fps))  # ms; viewers slow GIF frames under 20 ms down
        images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0)
    else:
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise RenderError(
                "writing .mp4 needs imageio and imageio-ffmpeg (pip install imageio "
                "imageio-ffmpeg); or write a .gif instead"
            ) from None
        h, w = frames.shape[1] // 2 * 2, frames.shape[2] // 2 * 2  # H.264 wants even sizes
        with warnings.catch_warnings():  # ffmpeg runs as a subprocess; JAX warns about fork
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
            with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                                    pixelformat="yuv420p") as writer:  # fmt: skip
                for f in frames:
                    writer.append_data(f[:h, :w])
    return path


def render_video(robot: str, task: str, out, steps: int = 200, seed: int = 0, width: int = 480,
                 height: int = 320, camera: str = "track", policy=None) -> Path:  # fmt: skip
    """A random-action (or `policy`) rollout of `robot` on `task` written to `out`."""
    from hsdjax import envs

    check_output(out)
    check_size(steps=steps, width=width, height=height)
    check_seed(seed)
    env = envs.make(robot, task)
    traj = rollout(env, jax.random.PRNGKey(seed), steps, policy)
    frames = render_frames(env, traj, width, height, camera=camera)
    return save(frames, out, fps=1.0 / env.spec.control_dt)


# -- overview ------------------------------------------------------------------------------------


def _label(image: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(image)
    draw = ImageDraw.Draw(im)
    box = draw.textbbox((6, 4), text)
    draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
    draw.text((6, 4), text, fill=(255, 255, 255))
    return np.asarray(im)


def caption(frames: np.ndarray, texts: Sequence[str]) -> np.ndarray:
    """Each frame with its line of text in the top-left corner (white on black)."""
    if len(texts) != len(frames):
        raise ValueError(f"{len(texts)} captions for {len(frames)} frames")
    return np.stack([_label(f, t) for f, t in zip(frames, texts, strict=True)])


def grid(images: Sequence[np.ndarray], columns: int = 4) -> np.ndarray:
    """Equal-sized images in rows of `columns`, black where the last row is short."""
    h, w, _ = images[0].shape
    rows = -(-len(images) // columns)
    out = np.zeros((rows * h, min(columns, len(images)) * w, 3), np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, columns)
        out[r * h : (r + 1) * h, c * w : (c + 1) * w] = im
    return out


def overview(robot: str, out, tasks: Sequence[str] | None = None, width: int = 480,
             height: int = 320, seed: int = 0, columns: int = 4) -> dict:  # fmt: skip
    """Each benchmark task just after reset, in a wide shot of the start of its course (the
    paper's Table 2). `out` a .png: the labelled grid there; a directory: one PNG per task
    (`<robot>_<task>.png`) and the grid `tasks_<robot>.png`. Tasks that fail to build are skipped
    with a warning. Returns {"grid": path, "tasks": {task: path or None}, "failed": {task: error}}.
    """
    from PIL import Image

    from hsdjax import envs

    check_size(width=width, height=height, columns=columns)
    check_seed(seed)
    out = Path(out)
    to_dir = out.suffix.lower() != ".png"
    grid_path = out / f"tasks_{robot}.png" if to_dir else out
    grid_path.parent.mkdir(parents=True, exist_ok=True)
    tiles, paths, failed = [], {}, {}
    for task in tasks or envs.BENCHMARK_TASKS:
        try:
            env = envs.make(robot, task)
            state = jax.jit(env.reset)(jax.random.PRNGKey(seed))
            frame = render_frames(env, state, width, height, camera="wide")[0]
        except RenderError:
            raise
        except Exception as e:  # a task under construction must not stop the others
            warnings.warn(f"overview: skipping {robot}/{task}: {e!r}", stacklevel=2)
            failed[task] = repr(e)
            continue
        paths[task] = None
        if to_dir:
            paths[task] = out / f"{robot}_{task}.png"
            Image.fromarray(frame).save(paths[task])
        tiles.append(_label(frame, f"{robot} / {task}"))
    if not tiles:
        raise RenderError(f"no task of {robot} could be rendered: {failed}")
    Image.fromarray(grid(tiles, columns)).save(grid_path)
    return {"grid": grid_path, "tasks": paths, "failed": failed}
