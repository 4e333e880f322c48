"""Measures the MJX physics settings of assets/*.xml: speed and behaviour of each candidate.

    python benchmarks/physics_settings.py               # GPU: 4,096 envs; CPU: 32
    python benchmarks/physics_settings.py --envs 1024 --robots humanoid

Each variant changes solver options of the robot's model (timestep and substeps so that one
control step stays 0.025 s, solver, iterations, line-search iterations, eulerdamp) and reports:
- speed: raw MJX control steps/s at `--envs` environments (random actions, one lax.scan);
- fidelity: RMS error of the goal features after 0.5 s (20 control steps) of random actions from
  64 noisy initial states, against MuJoCo C at a fine reference setting (0.5 ms, Newton with
  100 iterations); a smaller error means the cheap setting tracks the accurate dynamics;
- behaviour: the Humanoid holding its initial pose with PD targets for 4 s must stay standing
  (final torso height reported); the Walker with zero torque must fall like the reference
  (time until the torso is below 0.9 m, MJX vs C).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, time_compiled, write_rows  # noqa: E402

from hsdjax.envs import physics  # noqa: E402
from hsdjax.robots import ROBOTS  # noqa: E402

CONTROL_DT = 0.025


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    timestep: float = 0.005
    solver: str = "newton"
    iterations: int = 4
    ls_iterations: int = 8
    eulerdamp: bool = False

    @property
    def substeps(self) -> int:
        return round(CONTROL_DT / self.timestep)


VARIANTS = (
    Variant("chosen (5 ms x 5, Newton 4/8, no eulerdamp)"),
    Variant("published timestep (walker 2.5 ms x 10)", timestep=0.0025),
    Variant(
        "MuJoCo defaults (Newton 100/50, eulerdamp)",
        iterations=100,
        ls_iterations=50,
        eulerdamp=True,
    ),  # fmt: skip
    Variant("Newton 1/4", iterations=1, ls_iterations=4),
    Variant("Newton 2/4", iterations=2, ls_iterations=4),
    Variant("CG 4/8", solver="cg"),
    Variant("eulerdamp on", eulerdamp=True),
)
REFERENCE = Variant("reference", timestep=0.0005, iterations=100, ls_iterations=50, eulerdamp=True)


def configure(robot, v: Variant) -> mujoco.MjModel:
    m = mujoco.MjModel.from_xml_path(str(robot.xml))
    m.opt.timestep = v.timestep
    m.opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[
        v.solver
    ]
    m.opt.iterations = v.iterations
    m.opt.ls_iterations = v.ls_iterations
    flag = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    m.opt.disableflags = (m.opt.disableflags & ~flag) | (0 if v.eulerdamp else flag)
    return m


def initial_states(robot, n: int, seed: int = 0):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    qpos, qvel = jax.vmap(robot.noisy_initial_state)(keys)
    return np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)


def c_rollout(m, qpos, qvel, actions, substeps):
    """MuJoCo C: qpos of each state after its action sequence (one control step per action)."""
    d = mujoco.MjData(m)
    out = []
    for i in range(qpos.shape[0]):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        for t in range(actions.shape[1]):
            d.ctrl[:] = actions[i, t]
            for _ in range(substeps):
                mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    return np.stack(out)


def features_of(robot, m, qpos):
    d = mujoco.MjData(m)
    feats = []
    mx = mjx.put_model(m, impl="jax")
    f = jax.jit(lambda dx: robot.goal_features(mjx.kinematics(mx, dx)))
    for q in qpos:
        d.qpos[:] = q
        feats.append(np.asarray(f(mjx.put_data(m, d, impl="jax"))))
    return np.stack(feats)


def mjx_rollout(m, qpos, qvel, actions, substeps):
    mx = mjx.put_model(m, impl="jax")
    template = mjx.make_data(mx, impl="jax")

    @jax.jit
    def run(qpos, qvel, actions):
        def one(q, v, acts):
            d = template.replace(qpos=q, qvel=v)

            def body(d, a):
                return physics.physics_substeps(mx, d, a, substeps)[0], None

            d, _ = jax.lax.scan(body, d, acts)
            return d.qpos

        return jax.vmap(one)(qpos, qvel, actions)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return np.asarray(run(f32(qpos), f32(qvel), f32(actions)), np.float64)


def standing_test(robot, m, substeps, use_mjx: bool, seconds: float = 4.0):
    """Humanoid: PD targets = initial pose. Walker: zero torque. Torso height over time."""
    steps = int(seconds / CONTROL_DT)
    d = mujoco.MjData(m)
    hold = np.zeros(m.nu)
    if robot.name == "humanoid":
        # u such that centre + halfrange * u = 0 (the standing pose of qpos0), clipped.
        centre = m.actuator_biasprm[:, 0] / -m.actuator_biasprm[:, 1]
        halfrange = m.actuator_gainprm[:, 0] / -m.actuator_biasprm[:, 1]
        hold = np.clip(-centre / halfrange, -1, 1)
    z_index = 0 if robot.name == "walker" else 2
    actions = np.tile(hold, (1, steps, 1))
    if use_mjx:
        heights = []
        mx = mjx.put_model(m, impl="jax")
        dx = mjx.make_data(mx, impl="jax")
        step = jax.jit(lambda dx, a: physics.physics_substeps(mx, dx, a, substeps)[0])
        for t in range(steps):
            dx = step(dx, jnp.asarray(actions[0, t], jnp.float32))
            heights.append(float(dx.qpos[z_index]))
    else:
        heights = []
        for t in range(steps):
            d.ctrl[:] = actions[0, t]
            for _ in range(substeps):
                mujoco.mj_step(m, d)
            heights.append(float(d.qpos[z_index]))
    heights = np.array(heights)
    below = np.nonzero(heights < 0.9)[0]
    return {
        "final_height": round(float(heights[-1]), 3),
        "fall_time_s": None if below.size == 0 else round(float((below[0] + 1) * CONTROL_DT), 3),
    }


def speed(m, robot_name: str, substeps: int, n: int, steps: int, repeats: int) -> dict:
    mx = mjx.put_model(m, impl="jax")
    robot = ROBOTS[robot_name]
    qpos, qvel = jax.vmap(robot.noisy_initial_state)(jax.random.split(jax.random.PRNGKey(0), n))
    data = jax.vmap(lambda q, v: mjx.make_data(mx, impl="jax").replace(qpos=q, qvel=v))(qpos, qvel)

    @jax.jit
    def run(data, key):
        def body(carry, _):
            data, key = carry
            key, k = jax.random.split(key)
            a = jax.random.uniform(k, (n, m.nu), minval=-1.0, maxval=1.0)
            step = lambda d, a: physics.physics_substeps(mx, d, a, substeps)[0]  # noqa: E731
            return (jax.vmap(step)(data, a), key), None

        (data, _), _ = jax.lax.scan(body, (data, key), None, length=steps)
        return data.qpos

    compile_s, run_s, _ = time_compiled(run, (data, jax.random.PRNGKey(1)), repeats)
    return {"compile_s": round(compile_s, 2), "steps_per_s": round(n * steps / run_s, 1)}


def main(argv=None) -> None:
    gpu = jax.devices()[0].platform == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    p.add_argument("--envs", type=int, default=4096 if gpu else 32)
    p.add_argument("--steps", type=int, default=100 if gpu else 5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--states", type=int, default=64)
    p.add_argument("--no-speed", action="store_true", help="skip the speed measurement")
    p.add_argument("--no-fidelity", action="store_true", help="skip fidelity and behaviour")
    p.add_argument("--variants", nargs="+", type=int, default=None,
                   help="indices into VARIANTS (default all)")  # fmt: skip
    p.add_argument("--out", default=None)
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)
    facts = device_facts()
    rows = []
    for robot_name in args.robots:
        robot = ROBOTS[robot_name]
        fidelity = not args.no_fidelity
        if fidelity:
            qpos, qvel = initial_states(robot, args.states)
            rng = np.random.default_rng(0)
            actions = rng.uniform(-1, 1, (args.states, 20, robot.action_size))
            ref_m = configure(robot, REFERENCE)
            ref_q = c_rollout(ref_m, qpos, qvel, actions, REFERENCE.substeps)
            ref_f = features_of(robot, ref_m, ref_q)
            ref_stand = standing_test(robot, ref_m, REFERENCE.substeps, use_mjx=False)
        chosen = VARIANTS if args.variants is None else [VARIANTS[i] for i in args.variants]
        for v in chosen:
            if robot_name == "humanoid" and v.timestep == 0.0025:
                continue  # the published Humanoid already uses 5 ms x 5
            m = configure(robot, v)
            row = {"robot": robot_name, "variant": v.name, **dataclasses.asdict(v),
                   "substeps": v.substeps}  # fmt: skip
            line = f"{robot_name:9s} {v.name:45s}"
            if not args.no_speed:
                row.update(envs=args.envs, **speed(m, robot_name, v.substeps, args.envs,
                                                   args.steps, args.repeats))  # fmt: skip
                line += f" {row['steps_per_s']:>11,.0f} steps/s at {args.envs} envs"
            if fidelity:
                q = mjx_rollout(m, qpos, qvel, actions, v.substeps)
                f = features_of(robot, m, q)
                ok = np.all(np.isfinite(f), axis=1)
                rms = np.sqrt(np.mean((f[ok] - ref_f[ok]) ** 2, axis=0))
                names = robot.goal_space.names
                row.update({
                    "feature_rms_error_0.5s": dict(
                        zip(names, np.round(rms, 4).tolist(), strict=True)
                    ),
                    "feature_rms_error_mean": round(float(rms.mean()), 4),
                    "nonfinite_rollouts": int((~ok).sum()),
                    "stand_test_mjx": standing_test(robot, m, v.substeps, use_mjx=True),
                    "stand_test_c_reference": ref_stand,
                })  # fmt: skip
                line += (f"  rms {row['feature_rms_error_mean']:.4f}  stand "
                         f"{row['stand_test_mjx']} (C ref {ref_stand})")  # fmt: skip
            rows.append(row)
            print(line, flush=True)
            path = write_rows("physics_settings", facts, rows, args)
    print("wrote", path)


if __name__ == "__main__":
    main()
