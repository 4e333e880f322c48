"""What an environment needs to know about a robot: its model, observations and fall test."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import cached_property
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hsdjax._mjx import mjx
from hsdjax.goal_spaces import GoalSpace

# The top-level assets/ through the link hsdjax/_assets, which a wheel carries as package data.
ASSETS = Path(__file__).resolve().parents[1] / "_assets"

# Appendix A: qpos + U(-0.1, 0.1), qvel + 0.1 N(0, 1) at every reset.
QPOS_NOISE = 0.1
QVEL_NOISE = 0.1


@dataclasses.dataclass(frozen=True)
class Robot:
    """A robot: its MJCF, how one control step is simulated, and its features.

    name: "walker" or "humanoid".
    xml: path of the MJCF in assets/.
    substeps: physics steps per 0.025 s control step.
    goal_space: the feature ranges and primitive groups of appendix B.
    bodies: robot bodies whose external contact forces enter S^p (world body excluded).
    delta_qpos: qpos entries left out of S^p (global x, and y): goals in them are relative.
    free_quat: qpos address of a free joint's quaternion (re-normalized after reset noise), or None.
    goal_features: mjx.Data -> S^g, shape (goal_space.dim,).
    has_fallen: (mjx.Data, goal features) -> bool, the invalid states of appendix B.
    height_feature: index of the torso height in the goal features (Stairs makes it relative).
    """

    name: str
    xml: Path
    substeps: int
    goal_space: GoalSpace
    bodies: tuple[str, ...]
    delta_qpos: tuple[int, ...]
    free_quat: int | None
    goal_features: Callable[[mjx.Data], jax.Array]
    has_fallen: Callable[[mjx.Data, jax.Array], jax.Array]
    height_feature: int

    @cached_property
    def mj_model(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_path(str(self.xml))

    @property
    def control_dt(self) -> float:
        return float(self.mj_model.opt.timestep) * self.substeps

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @cached_property
    def body_ids(self) -> np.ndarray:
        m = self.mj_model
        return np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in self.bodies])

    @cached_property
    def proprio_qpos(self) -> np.ndarray:
        return np.array([i for i in range(self.mj_model.nq) if i not in self.delta_qpos])

    @property
    def proprio_size(self) -> int:
        return len(self.proprio_qpos) + self.mj_model.nv + 6 * len(self.bodies)

    def proprioception(self, data: mjx.Data, cfrc_ext: jax.Array) -> jax.Array:
        """S^p: qpos without the global position, qvel, and contact wrenches clipped to [-1, 1]."""
        # Task models append their own joints (ball, pole) after the robot's: slice them off.
        forces = jnp.clip(cfrc_ext[self.body_ids], -1.0, 1.0).reshape(-1)
        qvel = data.qvel[: self.mj_model.nv]
        return jnp.concatenate([data.qpos[self.proprio_qpos], qvel, forces])

    def noisy_initial_state(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(qpos, qvel) of appendix A's reset: qpos0 + U(-0.1, 0.1), 0.1 N(0, 1)."""
        m = self.mj_model
        k_pos, k_vel = jax.random.split(key)
        qpos = jnp.asarray(m.qpos0, jnp.float32) + jax.random.uniform(
            k_pos, (m.nq,), minval=-QPOS_NOISE, maxval=QPOS_NOISE
        )
        qvel = QVEL_NOISE * jax.random.normal(k_vel, (m.nv,))
        if self.free_quat is not None:
            # The published code leaves the noisy quaternion unnormalized; MuJoCo normalizes it
            # during integration anyway, so we normalize it up front for consistent features.
            sl = slice(self.free_quat, self.free_quat + 4)
            qpos = qpos.at[sl].set(qpos[sl] / jnp.linalg.norm(qpos[sl]))
        return qpos, qvel
