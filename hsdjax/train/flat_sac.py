"""The flat SAC baseline on a benchmark task (appendix E), one seed.

One SAC agent (`hsdjax.agents.sac`, D2RL networks: a tanh-Gaussian policy and a twin critic)
acts in the robot's native action space on the high-level observation concat[task S^+, S^p]
(`agents.hierarchy.high_level_observation`, the same input as HSD-3's high level) and learns
from the sparse task reward, on the off-policy core (`hsdjax.train.offpolicy`): this module is
its config, its environment step and its state. `hsdjax.train.downstream` is the driver (many
seeds in one program, logging, checkpoints).

Every environment step is one transition in replay:
    obs      = observation the action was taken in
    action   = the action taken, in [-1, 1]^|A| (uniform during the warm-up, else the policy's)
    reward   = task reward (fall penalty -1 included; non-finite -> 0)
               + forward_bonus * torso x velocity after the step (0 on a physics error)
    next_obs = the env's `next_obs` (the state reached, before any reset, so a time-limit end
               bootstraps from the true successor)
    terminal = the env's `terminal` (a fall, a physics error or a task end): no bootstrap;
               a time-limit end is done but not terminal
Diagnostic fields next to `sac.BATCH_KEYS` (not read by the updates): `task_reward` (the
unshaped reward), `t` (the global environment step index of obs) and `env` (its index). The
published `warmup_samples` is `randexp_samples`.

Forward shaping (`forward_bonus`, default 0: the published baseline has none; appendix A notes
that a simple forward reward helps flat agents on the locomotion tasks). The velocity is the x
velocity of the robot's root joint (the torso's): the Walker's `rootx` slide joint (qvel[1]; qvel[0]
is `rootz`), the Humanoid's free joint (qvel[0], world frame), read from the step's `next_obs`
(S^p holds qvel). Shaping only changes the rewards stored in replay: every `train/*` reward,
return and score metric and every evaluation use the unshaped task reward.

Evaluation (appendix E): `eval_episodes` episodes (50) with the deterministic policy (tanh of its
mean) on the fixed seeds of every method (`single_run.EVAL_SEED`). Per episode: `return` (the sum
of task rewards), `score` (`info["episode_score"]` at the episode's end) and `length`.

Presets: `offpolicy.schedule`'s. The dataclass defaults are the published walker_sac config (hsd3
`config/agent/sac.yaml` and `walker_sac.yaml`: Adam lr 3e-4 for policy and critic, temperature
lr 1e-4, alpha0 0.1, batch 256, 50 updates every 50 samples, 1000 warm-up / random samples,
replay 10^6, 10^7 samples); every preset keeps these learning rates (appendix E's "learning rate
of 0.003 for neural networks" is 10x them; `--actor-lr 3e-3 --critic-lr 3e-3` restores it).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from hsdjax import envs as envs_lib
from hsdjax import replay, simhash
from hsdjax.agents import hierarchy as hier
from hsdjax.agents import sac as sac_lib
from hsdjax.train import offpolicy
from hsdjax.train.compiled import FAST_COMPILE
from hsdjax.train.config_checks import with_overrides
from hsdjax.train.offpolicy import PRESET_NAMES
from hsdjax.train.single_run import EVAL_SEED, nan_to_zero

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class FlatSACConfig(offpolicy.OffPolicyConfig):
    """Everything that defines a flat SAC run; `preset` gives the named ones."""

    # The published walker_sac values of the shared fields (their docstrings: OffPolicyConfig).
    iterations: int = 200_000
    warmup_samples: int = 1_000
    eval_every: int = 1000

    actor_lr: float = 3e-4
    """Adam learning rate of the policy (published 3e-4; appendix E: 3e-3)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critic (published 3e-4; appendix E: 3e-3)."""
    alpha_lr: float = 1e-4
    """Adam learning rate of the entropy temperature (published 1e-4)."""
    init_alpha: float = 0.1
    """Initial entropy temperature."""
    target_entropy: float | None = None
    """Target entropy; None is minus the action dimension."""
    forward_bonus: float = 0.0
    """Reward shaping in training only: reward += forward_bonus x torso x velocity (m/s)."""

    def agent_config(self) -> sac_lib.SACConfig:
        return sac_lib.SACConfig(
            discount=self.discount, tau=self.tau, actor_lr=self.actor_lr,
            critic_lr=self.critic_lr, alpha_lr=self.alpha_lr, init_alpha=self.init_alpha,
            target_entropy=self.target_entropy, hidden=self.hidden, depth=self.depth,
            matmul_dtype=self.agent_matmul_dtype,
        )  # fmt: skip

    def validate(self) -> None:
        fb = self.forward_bonus
        if isinstance(fb, bool) or not isinstance(fb, int | float) or not math.isfinite(fb):
            raise ValueError(f"forward_bonus={fb!r} must be a finite number")
        super().validate()


def preset(name: str, robot: str = "walker", task: str = "hurdles", **overrides) -> FlatSACConfig:
    """A named preset for `robot` on `task`, with field overrides; validated."""
    fields = offpolicy.schedule(name, robot)
    if name == "smoke":
        fields["warmup_samples"] = 16  # the first two iterations
    return with_overrides(FlatSACConfig(robot=robot, task=task, preset=name, **fields), overrides)


@struct.dataclass
class FlatSACTrainState:
    agent: sac_lib.SACState
    replay: replay.ReplayState
    envs: envs_lib.State  # batched over num_envs
    episode_return: Array  # (N,) running sum of task rewards of the current episodes
    key: Array
    iteration: Array  # int32
    samples: Array  # int32 environment steps taken so far (all environments)
    states_seen: simhash.StateCounter | None  # unique visited states (appendix F.3)


def forward_velocity_index(robot) -> int:
    """Index in S^p of the root joint's x velocity (the torso's forward velocity).

    S^p = concat[qpos without the global position, qvel, contact forces]; the x velocity is the
    dof of the root body's x slide joint (Walker `rootx`) or the first dof of its free joint
    (Humanoid, world-frame linear velocity).
    """
    m = robot.mj_model
    root = int(robot.body_ids[0])
    for j in range(m.njnt):
        if m.jnt_bodyid[j] != root:
            continue
        kind = m.jnt_type[j]
        if kind == mujoco.mjtJoint.mjJNT_FREE or (
            kind == mujoco.mjtJoint.mjJNT_SLIDE and np.allclose(m.jnt_axis[j], (1.0, 0.0, 0.0))
        ):
            return len(robot.proprio_qpos) + int(m.jnt_dofadr[j])
    raise ValueError(f"the {robot.name}'s root body has no x slide or free joint")


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class FlatSACTrainer(offpolicy.OffPolicyTrainer):
    """The pure functions of a flat SAC run (all jittable, vmappable over runs); built by
    `make_trainer`. Compiled versions (once per trainer and argument shapes) are the `*_jit`
    cached properties and the `*_call` / `run_evaluation` helpers."""

    config: FlatSACConfig
    agent: sac_lib.SAC

    @property
    def action_size(self) -> int:
        return self.env.spec.action_size

    @functools.cached_property
    def velocity_index(self) -> int:
        """Where S^p holds the torso's x velocity (`forward_velocity_index`)."""
        return forward_velocity_index(self.env.robot)

    def transition_example(self) -> dict:
        """One stored transition, less `offpolicy.DIAGNOSTICS` (added by `init_fields`);
        `task_reward` is a diagnostic too (the updates do not read it)."""
        obs, action, scalar = (
            jax.ShapeDtypeStruct(shape, jnp.float32)
            for shape in ((self.obs_size,), (self.action_size,), ())
        )
        return {"obs": obs, "action": action, "reward": scalar, "next_obs": obs,
                "terminal": scalar, "task_reward": scalar}  # fmt: skip

    def init_from_envs(self, key: Array, env_states: envs_lib.State) -> FlatSACTrainState:
        """The initial state around already reset environments (jittable, no physics)."""
        k_agent, key = jax.random.split(key)
        agent = self.agent.init(k_agent)
        return FlatSACTrainState(
            **self.init_fields(key, agent, self.transition_example(), env_states)
        )

    def shaping(self, nxt: envs_lib.State) -> Array:
        """forward_bonus * torso x velocity after the step, (N,); 0 on a physics error."""
        if not self.config.forward_bonus:
            return jnp.zeros_like(nxt.reward)
        velocity = nxt.next_obs.proprio[..., self.velocity_index]
        bonus = jnp.float32(self.config.forward_bonus) * velocity
        return jnp.where(nxt.info["physics_error"] > 0, 0.0, nan_to_zero(bonus))

    def policy_action(self, ts: FlatSACTrainState, obs: Array, key: Array) -> Array:
        """The policy's sampled actions (N, action_size) at `obs` (a subclass may act
        otherwise: the Switching Ensemble, with each environment's member)."""
        return self.agent.act(ts.agent.actor_params, obs, key)

    def transition_extras(self, ts: FlatSACTrainState) -> dict:
        """What a subclass stores with each transition besides flat SAC's fields."""
        return {}

    def after_step(self, ts: FlatSACTrainState, nxt: envs_lib.State, t: Array, key: Array):
        """The state after the step's bookkeeping (a subclass's own, e.g. member switches)."""
        return ts

    def step(self, ts: FlatSACTrainState, key: Array, t: Array, warm: Array):
        """One control step of all training environments; every step is one transition."""
        n = self.config.num_envs
        key, k_act, k_rand, k_ref = jax.random.split(key, 4)
        obs = hier.high_level_observation(ts.envs.obs)
        random_action = jax.random.uniform(k_rand, (n, self.action_size), minval=-1.0, maxval=1.0)
        action = jnp.where(warm, random_action, self.policy_action(ts, obs, k_act))
        nxt = jax.vmap(self.env.step)(ts.envs, action)
        task_reward = nan_to_zero(nxt.reward).astype(jnp.float32)
        bonus = self.shaping(nxt)
        transitions = {
            "obs": obs,
            "action": action,
            "reward": task_reward + bonus,
            "next_obs": hier.high_level_observation(nxt.next_obs),
            "terminal": nxt.terminal.astype(jnp.float32),
            "task_reward": task_reward,
            "t": jnp.full((n,), t, jnp.int32),
            "env": jnp.arange(n, dtype=jnp.int32),
            **self.transition_extras(ts),
        }
        episode_return, stats = offpolicy.episode_stats(nxt, task_reward, ts.episode_return)
        stats["forward_bonus_per_step"] = jnp.sum(bonus)
        stats["physics_errors"] = jnp.sum(nxt.info["physics_error"])
        ts = ts.replace(envs=self.refresh(nxt, k_ref, t), episode_return=episode_return)
        # A key of its own for the subclass, derived so that flat SAC's key chain is unchanged.
        ts = self.after_step(ts, nxt, t, jax.random.fold_in(k_ref, 1))
        return ts, key, transitions, None, stats

    def greedy_policy(self, state):
        """Deterministic actions (tanh of the policy mean), no carry; `state` is a
        `FlatSACTrainState` or the actor parameters (`state.agent.actor_params`). See
        `SingleRunTrainer.evaluate_from`, which runs it on the evaluation episodes."""
        params = state.agent.actor_params if isinstance(state, FlatSACTrainState) else state

        def step(states, carry, key):
            obs = hier.high_level_observation(states.obs)
            action = self.agent.act(params, obs, key, deterministic=True)
            return jax.vmap(self.env.step)(states, action), carry

        return (lambda states: ()), step


def make_trainer(config: FlatSACConfig, compiler_options: dict | None = None) -> FlatSACTrainer:
    """The run's pure functions; `compiler_options` (e.g. `FAST_COMPILE`) are passed to XLA for
    the trainer's own compilations (`init_state`, `chunk_call`, `run_evaluation`)."""
    env = offpolicy.task_env(config)
    agent = sac_lib.make_sac(offpolicy.obs_size(env), env.spec.action_size, config.agent_config())
    options = offpolicy.compiler_options_tuple(compiler_options)
    return FlatSACTrainer(config=config, env=env, agent=agent, compiler_options=options)


def make_train(config: FlatSACConfig):
    """(init_fn, chunk_fn, evaluate_fn), pure and jittable:

    init_fn(key) -> FlatSACTrainState
    chunk_fn(state) -> (state, metrics): `chunk_iterations` iterations in one lax.scan
    evaluate_fn(state, key) -> {"return", "score", "length"}: (eval_episodes,) each,
        the deterministic policy on the fixed evaluation seeds
    """
    trainer = make_trainer(config)
    return trainer.init, trainer.chunk, trainer.evaluate


__all__ = [
    "EVAL_SEED",
    "FAST_COMPILE",
    "FlatSACConfig",
    "FlatSACTrainState",
    "FlatSACTrainer",
    "PRESET_NAMES",
    "forward_velocity_index",
    "make_train",
    "make_trainer",
    "preset",
]
