"""The flat SAC baseline on a benchmark task (reference 5.4, appendix E), one seed.

One SAC agent (`hsdjax.agents.sac`, D2RL networks: a tanh-Gaussian policy and a twin critic)
acts in the robot's native action space on the high-level observation concat[task S^+, S^p]
(`agents.hierarchy.high_level_observation`, the same input as HSD-3's high level) and learns
from the sparse task reward. Same structure as `hsdjax.train.hsd3`: `make_trainer(config)`
returns a `FlatSACTrainer` of pure, jittable functions (`init`, `chunk`, `evaluate_from`; no
host round-trips, vmappable over independent runs) and cached compiled helpers for single runs;
`hsdjax.train.downstream` is the driver (many seeds in one program, logging, checkpoints).

One iteration, all inside `lax.scan`:
  `steps_per_iter` times: N vmapped task environments take one control step each, with actions
  drawn uniformly from [-1, 1]^|A| while fewer than `warmup_samples` environment steps were
  taken (checked at the iteration's start), else sampled from the policy. Every step is one
  transition in the on-device replay (`hsdjax.replay`):
      obs      = observation the action was taken in
      action   = the action taken, in [-1, 1]^|A|
      reward   = task reward (fall penalty -1 included; non-finite -> 0)
                 + forward_bonus * torso x velocity after the step (0 on a physics error)
      next_obs = the env's `next_obs` (the state reached, before any reset, so a time-limit end
                 bootstraps from the true successor)
      terminal = the env's `terminal` (a fall, a physics error or a task end): no bootstrap;
                 a time-limit end is done but not terminal
  Diagnostic fields next to `sac.BATCH_KEYS` (not read by the updates): `task_reward` (the
  unshaped reward), `t` (the global environment step index of obs) and `env` (its index).
  Then `updates_per_iter` SAC updates (`SAC.multi_update`) on uniform batches, once
  `warmup_samples` steps were collected (the published `warmup_samples` = `randexp_samples`).

Forward shaping (`forward_bonus`, default 0: the published baseline has none; appendix A notes
that a simple forward reward helps flat agents on the locomotion tasks). The velocity is the x
velocity of the robot's root joint (the torso's): the Walker's `rootx` slide joint (qvel[1]; qvel[0]
is `rootz`), the Humanoid's free joint (qvel[0], world frame), read from the step's `next_obs`
(S^p holds qvel). Shaping only changes the rewards stored in replay: every `train/*` reward,
return and score metric and every evaluation use the unshaped task reward.

Evaluation (appendix E): `eval_episodes` episodes (50) with the deterministic policy (tanh of its
mean), from the same fixed seeds as `hsdjax.train.hsd3` (episode e resets with
fold_in(PRNGKey(EVAL_SEED), e)), so every method is evaluated on identical episodes. Per episode:
`return` (the sum of task rewards), `score` (`info["episode_score"]` at the episode's end) and
`length`.

Presets. The dataclass defaults are the published walker_sac config (hsd3 `config/agent/sac.yaml`
and `walker_sac.yaml`: Adam lr 3e-4 for policy and critic, temperature lr 1e-4, alpha0 0.1,
batch 256, 50 updates every 50 samples, 1000 warm-up / random samples, replay 10^6, 10^7
samples). `paper` keeps these learning rates (appendix E's "learning rate of 0.003 for neural
networks" is 10x them; `--actor-lr 3e-3 --critic-lr 3e-3` restores it) with
the published sizes per robot (Humanoid: `humanoid_sac.yaml`, 5 environments, batch 512, 50
updates per 500 samples, 10^4 warm-up, replay 2 * 10^6) and the budgets of `hsd3`'s `paper`
preset (5 * 10^6 Walker samples, 5 * 10^7 Humanoid) for like-for-like comparisons.

Not implemented here (as in `hsd3`): data parallelism over several devices.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from hsdjax import envs as envs_lib
from hsdjax import replay
from hsdjax.agents import hierarchy as hier
from hsdjax.agents import sac as sac_lib
from hsdjax.train.compiled import FAST_COMPILE
from hsdjax.train.config_checks import (
    check_choice,
    check_dtypes,
    check_env_overrides,
    check_eval_grid,
    check_ints,
    check_seed,
    with_overrides,
)
from hsdjax.train.single_run import EVAL_SEED, SingleRunTrainer
from hsdjax.train.single_run import nan_to_zero as _nan_to_zero

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class FlatSACConfig:
    """Everything that defines a flat SAC run; `preset` gives the named ones.

    An iteration is `steps_per_iter` control steps of `num_envs` environments followed by
    `updates_per_iter` SAC updates on batches of `batch_size`; `iterations` of them make the run.
    """

    robot: str = "walker"
    """The robot: walker or humanoid."""
    task: str = "hurdles"
    """The benchmark task."""
    preset: str = "custom"
    """The preset this configuration came from (a label in config.json)."""
    num_envs: int = 1
    """Task environments per run, stepped in parallel."""
    steps_per_iter: int = 50
    """Control steps of every environment per iteration."""
    updates_per_iter: int = 50
    """SAC gradient steps per iteration, after the warm-up."""
    batch_size: int = 256
    """Transitions per gradient step."""
    iterations: int = 200_000
    """Iterations of the run (its length; may grow on --resume)."""
    warmup_samples: int = 1_000
    """Samples of uniform random actions before the policy acts and learning starts."""
    buffer_size: int = 1_000_000
    """Replay capacity per run, in transitions."""
    storage_dtype: str = "float32"
    """How replay stores observations: float32 or bfloat16 (half the memory)."""
    hidden: int = 256
    """Units per hidden layer of the policy and critic."""
    depth: int = 4
    """Hidden layers of the policy and critic (D2RL)."""
    discount: float = 0.99
    """Discount per control step."""
    tau: float = 0.005
    """Polyak rate of the target critic per update."""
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
    matmul_dtype: str = "float32"
    """Matmul input precision: float32, or bfloat16 (float32 accumulation)."""
    env_overrides: tuple[tuple[str, Any], ...] = ()
    """Task settings, e.g. (("episode_length", 200),); --env NAME=VALUE."""
    refresh_period: int = 8
    """Control steps between refreshes of cached initial states (0: never)."""
    chunk_iterations: int = 100
    """Iterations per compiled call: the logging granularity."""
    eval_every: int = 1000
    """Iterations between evaluations (0: only at the end); a multiple of chunk_iterations."""
    eval_episodes: int = 50
    """Deterministic evaluation episodes on the fixed seeds (appendix E: 50)."""
    seed: int = 0
    """Seed of the first run (run r: seed + r; < 2**32)."""

    @property
    def samples_per_iter(self) -> int:
        return self.num_envs * self.steps_per_iter

    @property
    def total_samples(self) -> int:
        return self.samples_per_iter * self.iterations

    def agent_config(self) -> sac_lib.SACConfig:
        return sac_lib.SACConfig(
            discount=self.discount, tau=self.tau, actor_lr=self.actor_lr,
            critic_lr=self.critic_lr, alpha_lr=self.alpha_lr, init_alpha=self.init_alpha,
            target_entropy=self.target_entropy, hidden=self.hidden, depth=self.depth,
            matmul_dtype=None if self.matmul_dtype == "float32" else jnp.bfloat16,
        )  # fmt: skip

    def validate(self) -> None:
        check_choice("robot", self.robot, envs_lib.ROBOTS)
        check_choice("task", self.task, envs_lib.BENCHMARK_TASKS)
        positive = [
            "num_envs", "steps_per_iter", "updates_per_iter", "batch_size", "iterations",
            "buffer_size", "hidden", "depth", "chunk_iterations", "eval_episodes",
        ]  # fmt: skip
        check_ints(self, positive, 1)
        check_ints(self, ("warmup_samples", "eval_every", "refresh_period"), 0)
        check_seed(self.seed)
        check_eval_grid(self)
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size={self.batch_size} exceeds buffer_size={self.buffer_size}")
        if self.num_envs > self.buffer_size:
            raise ValueError(
                f"one step stores num_envs={self.num_envs} transitions, more than "
                f"buffer_size={self.buffer_size}"
            )
        fb = self.forward_bonus
        if isinstance(fb, bool) or not isinstance(fb, int | float) or not math.isfinite(fb):
            raise ValueError(f"forward_bonus={fb!r} must be a finite number")
        check_env_overrides(self)
        check_dtypes(self)
        self.agent_config()  # SACConfig checks learning rates, temperature, discount, tau

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["env_overrides"] = dict(self.env_overrides)
        return d


def _preset(name: str, robot: str, task: str) -> FlatSACConfig:
    walker = robot == "walker"
    base = dict(robot=robot, task=task, preset=name)
    if name == "paper":
        # The published config's learning rates (the defaults; appendix E's 0.003 is 10x them)
        # and initial temperature 0.1. Sizes per robot as published; budgets as hsd3's paper
        # preset (Walker 5 * 10^6 samples, Humanoid 5 * 10^7), evaluations every 5 * 10^4 /
        # 2 * 10^5 samples as published.
        if walker:
            return FlatSACConfig(
                **base, num_envs=1, steps_per_iter=50, updates_per_iter=50, batch_size=256,
                iterations=100_000, warmup_samples=1_000, buffer_size=1_000_000,
                chunk_iterations=100, eval_every=1000,
            )  # fmt: skip
        return FlatSACConfig(
            **base, num_envs=5, steps_per_iter=100, updates_per_iter=50, batch_size=512,
            iterations=100_000, warmup_samples=10_000, buffer_size=2_000_000,
            chunk_iterations=20, eval_every=400,
        )  # fmt: skip
    if name == "parallel":
        # GPU: 64 environments per iteration with the published updates-per-sample ratio
        # (Walker 1, Humanoid 0.1) and batch sizes, about the paper preset's samples and its
        # warm-up (Walker 10^3, Humanoid 10^4); the published learning rates (the defaults).
        if walker:
            return FlatSACConfig(
                **base, num_envs=64, steps_per_iter=1, updates_per_iter=64, batch_size=256,
                iterations=78_125, warmup_samples=1_000, buffer_size=1_000_000,
                chunk_iterations=250, eval_every=1500,
            )  # fmt: skip
        return FlatSACConfig(
            **base, num_envs=64, steps_per_iter=8, updates_per_iter=50, batch_size=512,
            iterations=97_656, warmup_samples=10_000, buffer_size=2_000_000,
            chunk_iterations=25, eval_every=400,
        )  # fmt: skip
    if name == "smoke":
        # Tiny, for CPUs and tests: every stage runs (warm-up is the first two iterations),
        # nothing is learned.
        return FlatSACConfig(
            **base, num_envs=2, steps_per_iter=4, updates_per_iter=2, batch_size=16,
            iterations=6, warmup_samples=16, buffer_size=512, hidden=16,
            chunk_iterations=3, eval_every=3, eval_episodes=2, refresh_period=0,
            env_overrides=(("episode_length", 20),),
        )  # fmt: skip
    raise ValueError(f"unknown preset {name!r}; valid presets: {list(PRESET_NAMES)}")


PRESET_NAMES = ("paper", "parallel", "smoke")


def preset(name: str, robot: str = "walker", task: str = "hurdles", **overrides) -> FlatSACConfig:
    """A named preset for `robot` on `task`, with field overrides; validated."""
    return with_overrides(_preset(name, robot, task), overrides)


# ------------------------------------------------------------------------------------------------
# State


@struct.dataclass
class FlatSACTrainState:
    agent: sac_lib.SACState
    replay: replay.ReplayState
    envs: envs_lib.State  # batched over num_envs
    episode_return: Array  # (N,) running sum of task rewards of the current episodes
    key: Array
    iteration: Array  # int32
    samples: Array  # int32 environment steps taken so far (all environments)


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


@dataclasses.dataclass(frozen=True, eq=False)
class FlatSACTrainer(SingleRunTrainer):
    """The pure functions of a flat SAC run (all jittable, vmappable over runs); built by
    `make_trainer`. Compiled versions (once per trainer and argument shapes) are the `*_jit`
    cached properties and the `*_call` / `run_evaluation` helpers."""

    config: FlatSACConfig
    env: envs_lib.RobotEnv
    agent: sac_lib.SAC
    compiler_options: tuple[tuple[str, Any], ...] = ()  # XLA options for every compilation
    # The vmap axis over independent runs when `chunk` is vmapped (`downstream.MultiRun`), so
    # that the cached-reset refresh stays a real branch (`envs.maybe_refresh_initial_states`).
    run_axis: str | None = None

    @property
    def obs_size(self) -> int:
        return self.env.spec.extra_size + self.env.spec.proprio_size

    @property
    def action_size(self) -> int:
        return self.env.spec.action_size

    @property
    def episode_length(self) -> int:
        return int(self.env.config.episode_length)

    @functools.cached_property
    def velocity_index(self) -> int:
        """Where S^p holds the torso's x velocity (`forward_velocity_index`)."""
        return forward_velocity_index(self.env.robot)

    # -- init ----------------------------------------------------------------------------------

    def reset_envs(self, keys: Array) -> envs_lib.State:
        """vmapped env.reset over keys (E, 2)."""
        return jax.vmap(self.env.reset)(keys)

    def transition_example(self) -> dict:
        f = jax.ShapeDtypeStruct
        o = self.obs_size
        return {
            "obs": f((o,), jnp.float32),
            "action": f((self.action_size,), jnp.float32),
            "reward": f((), jnp.float32),
            "next_obs": f((o,), jnp.float32),
            "terminal": f((), jnp.float32),
            # diagnostics (not read by the updates)
            "task_reward": f((), jnp.float32),
            "t": f((), jnp.int32),
            "env": f((), jnp.int32),
        }

    def init_from_envs(self, key: Array, env_states: envs_lib.State) -> FlatSACTrainState:
        """The initial state around already reset environments (jittable, no physics)."""
        cfg = self.config
        storage = jnp.float32 if cfg.storage_dtype == "float32" else jnp.bfloat16
        k_agent, key = jax.random.split(key)
        return FlatSACTrainState(
            agent=self.agent.init(k_agent),
            replay=replay.init(self.transition_example(), cfg.buffer_size, storage),
            envs=env_states,
            episode_return=jnp.zeros((cfg.num_envs,), jnp.float32),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            samples=jnp.zeros((), jnp.int32),
        )

    def env_keys(self, key: Array) -> Array:
        return jax.random.split(jax.random.fold_in(key, 1), self.config.num_envs)

    def init(self, key: Array) -> FlatSACTrainState:
        """Pure init: reset the training environments, fresh agent, empty replay."""
        return self.init_from_envs(key, self.reset_envs(self.env_keys(key)))

    # -- acting --------------------------------------------------------------------------------

    def shaping(self, nxt: envs_lib.State) -> Array:
        """forward_bonus * torso x velocity after the step, (N,); 0 on a physics error."""
        if not self.config.forward_bonus:
            return jnp.zeros_like(nxt.reward)
        velocity = nxt.next_obs.proprio[..., self.velocity_index]
        bonus = jnp.float32(self.config.forward_bonus) * velocity
        return jnp.where(nxt.info["physics_error"] > 0, 0.0, _nan_to_zero(bonus))

    def _env_step(self, carry, t: Array):
        """One control step of all training environments; every step is stored."""
        cfg = self.config
        states, rb, ep_ret, key, actor_params, warm = carry
        n = cfg.num_envs
        key, k_act, k_rand, k_ref = jax.random.split(key, 4)
        obs = hier.high_level_observation(states.obs)
        random_action = jax.random.uniform(k_rand, (n, self.action_size), minval=-1.0, maxval=1.0)
        action = jnp.where(warm, random_action, self.agent.act(actor_params, obs, k_act))
        nxt = jax.vmap(self.env.step)(states, action)
        task_reward = _nan_to_zero(nxt.reward).astype(jnp.float32)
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
        }
        rb = replay.add(rb, transitions)

        done = nxt.done > 0
        ep_ret = ep_ret + task_reward
        stats = {
            "reward": jnp.sum(task_reward),
            "forward_bonus": jnp.sum(bonus),
            "episodes": jnp.sum(done),
            "episode_return": jnp.sum(jnp.where(done, ep_ret, 0.0)),
            "episode_score": jnp.sum(jnp.where(done, nxt.info["episode_score"], 0.0)),
            "falls": jnp.sum(nxt.info["fallen"]),
            "terminals": jnp.sum(nxt.terminal),
            "physics_errors": jnp.sum(nxt.info["physics_error"]),
        }
        ep_ret = jnp.where(done, 0.0, ep_ret)
        if cfg.refresh_period:
            nxt = envs_lib.maybe_refresh_initial_states(
                self.env, nxt, k_ref, t, cfg.refresh_period,
                envs_lib.refresh_count(cfg.num_envs), axis_name=self.run_axis,
            )  # fmt: skip
        return (nxt, rb, ep_ret, key, actor_params, warm), stats

    # -- one iteration -------------------------------------------------------------------------

    def collect(self, ts: FlatSACTrainState) -> tuple[FlatSACTrainState, dict]:
        cfg = self.config
        warm = ts.samples < cfg.warmup_samples
        key, k_collect = jax.random.split(ts.key)
        carry = (ts.envs, ts.replay, ts.episode_return, k_collect, ts.agent.actor_params, warm)
        t0 = ts.iteration * cfg.steps_per_iter
        carry, stats = jax.lax.scan(self._env_step, carry, t0 + jnp.arange(cfg.steps_per_iter))
        envs, rb, ep_ret, _, _, _ = carry
        ts = ts.replace(
            envs=envs, replay=rb, episode_return=ep_ret, key=key,
            samples=ts.samples + cfg.samples_per_iter,
        )  # fmt: skip
        return ts, jax.tree.map(jnp.sum, stats)

    def learn(self, ts: FlatSACTrainState) -> tuple[FlatSACTrainState, dict]:
        """`updates_per_iter` SAC updates, skipped during warm-up (and on an empty replay)."""
        cfg = self.config

        def updates(ts: FlatSACTrainState):
            key, k = jax.random.split(ts.key)
            agent, metrics = self.agent.multi_update(
                ts.agent, ts.replay, k, cfg.updates_per_iter, cfg.batch_size
            )
            metrics = {f"learn/{name}": v for name, v in metrics.items()}
            return ts.replace(agent=agent, key=key), {**metrics, "learn/active": jnp.float32(1)}

        def skip(ts: FlatSACTrainState):
            shapes = jax.eval_shape(updates, ts)[1]
            return ts, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        ready = (ts.samples >= cfg.warmup_samples) & (ts.replay.size > 0)
        return jax.lax.cond(ready, updates, skip, ts)

    def iteration(self, ts: FlatSACTrainState) -> tuple[FlatSACTrainState, dict]:
        ts, collect_stats = self.collect(ts)
        ts, learn_stats = self.learn(ts)
        return ts.replace(iteration=ts.iteration + 1), {**collect_stats, **learn_stats}

    def chunk(
        self, ts: FlatSACTrainState, length: int | None = None
    ) -> tuple[FlatSACTrainState, dict]:
        """`length` (default `chunk_iterations`, static) iterations in one lax.scan.

        Metrics: `train/*` over the chunk's steps (means per step, per finished episode, counts;
        task rewards, unshaped), `learn/*` averaged over the iterations that updated.
        """
        length = self.config.chunk_iterations if length is None else length
        ts, stats = jax.lax.scan(lambda s, _: self.iteration(s), ts, None, length=length)
        steps = jnp.float32(length * self.config.samples_per_iter)
        sums = {k: jnp.sum(stats[k]) for k in (
            "reward", "forward_bonus", "episodes", "episode_return", "episode_score", "falls",
            "terminals", "physics_errors",
        )}  # fmt: skip
        episodes = jnp.maximum(sums["episodes"], 1.0)
        active = stats["learn/active"]
        n_active = jnp.sum(active)
        out = {
            "train/reward_per_step": sums["reward"] / steps,
            "train/forward_bonus_per_step": sums["forward_bonus"] / steps,
            "train/episodes": sums["episodes"],
            "train/episode_return_mean": sums["episode_return"] / episodes,
            "train/episode_score_mean": sums["episode_score"] / episodes,
            "train/falls": sums["falls"],
            "train/terminals": sums["terminals"],
            "train/physics_errors": sums["physics_errors"],
            "learn/iterations": n_active,
        }
        for k, v in stats.items():
            if k.startswith("learn/") and k != "learn/active":
                out[k] = jnp.sum(v * active) / jnp.maximum(n_active, 1.0)
        return ts, out

    # -- evaluation ----------------------------------------------------------------------------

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
    config.validate()
    env = envs_lib.make(config.robot, config.task, **dict(config.env_overrides))
    obs_size = env.spec.extra_size + env.spec.proprio_size
    agent = sac_lib.make_sac(obs_size, env.spec.action_size, config.agent_config())
    options = tuple(sorted((compiler_options or {}).items()))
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
