"""The physics core shared by every environment: one control step of MJX, and contact forces.

A control step is `substeps` calls of `mjx.step` (0.025 s for both robots) followed by the
external contact forces that the proprioceptive observation needs, then a kinematics pass.

Contact forces: MuJoCo computes them in `mj_rnePostConstraint`, which also runs two passes over
the body tree for accelerations and internal forces that nothing here reads;
`external_contact_forces` computes only `cfrc_ext`, for a fraction of the cost (it is tested
against MuJoCo C's `cfrc_ext`).

Kinematics: `mjx.step` integrates after its forward pass, so without that pass the body poses
(`xpos`, `xmat`: the feet in the goal features, a task's torso x, the pole's tilt) would be one
5 ms substep older than `qpos`; the published environments step with dm_control, which
recomputes positions after every step.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hsdjax._mjx import mjx, support

# A substep monitor reads the data after every physics substep and returns a pytree of booleans;
# the control step folds them over the substeps, by default with a logical OR (contact events
# such as Gaps' lava must be caught at every substep, not only at the end of the control step).
# A task whose event is what held at the first substep of something (GoalWall: where the ball
# was when it first touched the wall) passes its own fold, `combine(seen, new) -> seen`.
SubstepMonitor = Callable[[mjx.Model, mjx.Data], Any]
CombineEvents = Callable[[Any, Any], Any]


# `mjx.step` and `mjx.kinematics` jitted once for the process: jit caches their jaxprs per model
# structure and shapes, so the physics of a reset, a step and an evaluation (and of every later
# program, e.g. a test's) is traced from MJX's Python once instead of once per call site and
# program. XLA inlines the calls: the compiled program and its results are the same (bitwise,
# checked on Walker GoalWall), and tracing is a large share of building a program on a CPU.
_mjx_step = jax.jit(mjx.step)
_mjx_kinematics = jax.jit(mjx.kinematics)


def any_substep(seen: Any, new: Any) -> Any:
    return jax.tree.map(jnp.logical_or, seen, new)


def control_step(
    model: mjx.Model,
    data: mjx.Data,
    ctrl: jax.Array,
    substeps: int,
    monitor: SubstepMonitor | None = None,
    combine: CombineEvents = any_substep,
) -> tuple[mjx.Data, Any]:
    """One control step: `substeps` physics steps with a constant control, then `cfrc_ext`.

    Returns the data and `monitor` folded over the substeps by `combine` (None without a
    monitor; all False before the first substep). The data holds `cfrc_ext` of the last
    substep's contacts, as after MuJoCo's `mj_rnePostConstraint`, and body poses of the new
    `qpos`, as after `mj_kinematics`.
    """
    data, seen = physics_substeps(model, data, ctrl, substeps, monitor, combine)
    # cfrc_ext reads the last substep's contacts and subtree centres, which kinematics keeps.
    return _mjx_kinematics(model, with_contact_forces(model, data)), seen


def with_contact_forces(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    return data.tree_replace({"_impl.cfrc_ext": external_contact_forces(model, data)})


def contact_forces(data: mjx.Data) -> jax.Array:
    """The `cfrc_ext` stored by `control_step`."""
    return data._impl.cfrc_ext


def physics_substeps(
    model: mjx.Model,
    data: mjx.Data,
    ctrl: jax.Array,
    substeps: int,
    monitor: SubstepMonitor | None = None,
    combine: CombineEvents = any_substep,
) -> tuple[mjx.Data, Any]:
    """Raw MJX physics: `substeps` calls of `mjx.step` with a constant control."""
    data = data.replace(ctrl=ctrl)

    if monitor is None:
        data = jax.lax.fori_loop(0, substeps, lambda _, d: _mjx_step(model, d), data)
        return data, None

    def body(carry, _):
        d, seen = carry
        d = _mjx_step(model, d)
        seen = combine(seen, monitor(model, d))
        return (d, seen), None

    seen0 = jax.tree.map(
        lambda s: jnp.zeros(s.shape, bool), jax.eval_shape(lambda: monitor(model, data))
    )
    (data, seen), _ = jax.lax.scan(body, (data, seen0), None, length=substeps)
    return data, seen


def external_contact_forces(model: mjx.Model, data: mjx.Data) -> jax.Array:
    """`cfrc_ext` of MuJoCo (nbody, 6): contact wrench on each body, (torque, force), world frame.

    The torque is taken about the centre of mass of the body's kinematic tree (subtree_com of its
    root body), as in MuJoCo. Only contact forces are included (the robots have no equality
    constraints and we apply no perturbation forces).
    """
    contact = data._impl.contact
    nbody = model.nbody
    if contact.dim.size == 0:
        return jnp.zeros((nbody, 6), data.qpos.dtype)

    forces, index = [], []
    for dim in sorted(set(np.asarray(contact.dim).tolist())):
        force, idx = support.contact_force_dim(model, data, dim)  # contact frame, (n, 6)
        forces.append(force)
        index.append(idx)
    index = np.concatenate(index)
    local = jnp.concatenate(forces)

    frame = contact.frame[index]  # rows are the contact frame's axes in world coordinates
    force_world = jnp.einsum("ni,nij->nj", local[:, :3], frame)
    torque_world = jnp.einsum("ni,nij->nj", local[:, 3:], frame)
    pos = contact.pos[index]

    geom_body = jnp.asarray(np.asarray(model.geom_bodyid))
    geom = contact.geom[index]
    body1, body2 = geom_body[geom[:, 0]], geom_body[geom[:, 1]]
    root_com = data.subtree_com[jnp.asarray(np.asarray(model.body_rootid))]

    def wrench_on(body, sign):
        # Moving the point of application from the contact to the tree's centre of mass adds
        # (pos - com) x force to the torque.
        arm = pos - root_com[body]
        torque = torque_world + jnp.cross(arm, force_world)
        wrench = sign * jnp.concatenate([torque, force_world], axis=-1)
        return jnp.where((body != 0)[:, None], wrench, 0.0)

    # The contact force acts on geom 2's body and, with opposite sign, on geom 1's body.
    wrenches = jnp.concatenate([wrench_on(body1, -1.0), wrench_on(body2, 1.0)])
    bodies = jnp.concatenate([body1, body2])
    return jax.ops.segment_sum(wrenches, bodies, num_segments=nbody)


def is_finite_state(data: mjx.Data, max_abs_qvel: float) -> jax.Array:
    """False for NaN or infinite positions/velocities, and for velocities beyond `max_abs_qvel`.

    MJX does not raise on a diverging simulation; an exploding state is caught here and treated
    as an invalid state by the environments (reward -1, reset), so no NaN leaves `step`.
    """
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    bounded = jnp.all(jnp.abs(data.qvel) < max_abs_qvel)
    return finite & bounded


def contact_cap(mj_model: mujoco.MjModel) -> int | None:
    """The model's MJX contact cap (numeric `max_contact_points`, assets/README.md), or None."""
    i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points")
    return int(mj_model.numeric_data[i]) if i >= 0 else None


def without_contact_cap(mj_model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of `mj_model` with MJX's contact cap lifted (MJX's default: every candidate)."""
    m = copy.copy(mj_model)
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points")
    if i >= 0:
        m.numeric_data[i] = -1
    return m
