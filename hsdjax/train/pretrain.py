"""Unsupervised skill pre-training, Algorithm 1, as one compiled function per chunk of iterations.

One iteration collects `steps_per_iter` vectorized steps of `num_envs` pre-training environments
(random actions during warm-up, then the skill policy's samples), adds them to the on-device
replay buffer and runs `updates_per_iter` SAC updates, all inside `lax.scan`. `make_pretrain`
returns the pure pieces (PureJaxRL style); `pretrain` runs them in the host loop of
`hsdjax.train.driver`, which logs, evaluates and checkpoints between compiled chunks.

Progress is measured as in appendix F.4: a controllability estimate (a Q-function trained on the
0/1 "goal reached" reward, queried with replay states and random goals, per goal space) and a
deterministic evaluation giving success rate and final distance per goal space.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from hsdjax import envs as envs_lib
from hsdjax import goal_spaces as gs
from hsdjax import replay
from hsdjax.agents import sac as sac_lib
from hsdjax.agents.skill import export_skill
from hsdjax.nets import SkipQ
from hsdjax.train import driver, offpolicy
from hsdjax.train.config_checks import (
    check_choice,
    check_dtypes,
    check_env_overrides,
    check_eval_grid,
    check_ints,
    check_known_fields,
    check_seed,
    check_time_budget,
    overrides_from_json,
    with_overrides,
)
from hsdjax.train.single_run import EVAL_SEED  # the same evaluation seeds as every method

Array = jax.Array

# The mesh axis that environments, replay and mini-batches are split over (data parallelism).
DATA_AXIS = "data"


BOOTSTRAP_GOALS = ("same", "next")


@dataclasses.dataclass(frozen=True)
class SkillPretrainConfig:
    """Everything that defines a pre-training run. `PRESETS` holds the named ones.

    Schedule: an iteration is `steps_per_iter` steps of `num_envs` environments followed by
    `updates_per_iter` gradient steps on batches of `batch_size`; `iterations` of them make the
    run. Table 3 counts "environment steps per iteration" over all environments, i.e.
    num_envs * steps_per_iter here.
    """

    robot: str = "walker"
    """The robot: walker or humanoid."""
    preset: str = "custom"
    """The preset this configuration came from (a label in config.json)."""
    num_envs: int = 20
    """Pre-training environments stepped in parallel."""
    steps_per_iter: int = 50
    """Control steps of every environment per iteration (Table 3's samples per iteration are
    num_envs x steps_per_iter)."""
    updates_per_iter: int = 50
    """SAC (and controllability) gradient steps per iteration, after the warm-up."""
    batch_size: int = 256
    """Transitions per gradient step (a total over devices)."""
    iterations: int = 10_000
    """Iterations of the run (its length; may grow on --resume)."""
    warmup_samples: int = 10_000
    """Samples of uniform random actions before the policy acts and learning starts."""
    buffer_size: int = 3_000_000
    """Replay capacity in transitions (a total over devices)."""
    storage_dtype: str = "float32"
    """How replay stores observations: float32 or bfloat16 (half the memory)."""
    actor_lr: float = 1e-4
    """Adam learning rate of the skill policy (published 1e-4; Table 3: 1e-3)."""
    critic_lr: float = 1e-4
    """Adam learning rate of the twin Q-functions (published 1e-4; Table 3: 1e-3)."""
    alpha_lr: float = 1e-4
    """Adam learning rate of the entropy temperature (published 1e-4; Table 3: 1e-3)."""
    reach_lr: float = 1e-4
    """Adam learning rate of the controllability Q-function (published 1e-4; Table 3: 1e-3)."""
    init_alpha: float = 0.1
    """Initial entropy temperature."""
    tau: float = 0.005
    """Polyak rate of the target networks per update (the published polyak 0.995)."""
    hidden: int = 1024
    """Units per hidden layer of the policy and Q-networks (D2RL, 4 layers)."""
    matmul_dtype: str = "float32"
    """Matmul input precision: float32, or bfloat16 (float32 accumulation)."""
    discount: float | None = None
    """Discount; None is 1 - 1/horizon (Table 3)."""
    bootstrap_goal: str = "same"
    """Where a goal ends without a reset, the critic bootstraps from the successor state under the
    goal just pursued (same) or under the next goal (next, as the published code)."""
    env_overrides: tuple[tuple[str, Any], ...] = ()
    """Pre-training environment settings, e.g. (("ctrl_cost", 0.01),); --env NAME=VALUE."""
    refresh_period: int = 8
    """Control steps between refreshes of the environments' cached initial states."""
    chunk_iterations: int = 10
    """Iterations per compiled call: the logging granularity."""
    eval_every: int = 500
    """Iterations between evaluations (0: only at the end); a multiple of chunk_iterations."""
    eval_envs_per_space: int = 50
    """Deterministic evaluation goals per goal space (the published 50)."""
    controllability_samples: int = 512
    """Replay states per goal space for the controllability estimate."""
    checkpoint_every: int = 1000
    """Iterations between checkpoints (0: only at the end)."""
    time_budget_min: float = 0.0
    """Wall-clock limit in minutes, compilation included (0: none): the run stops after the first
    chunk past it, then evaluates, checkpoints and exports as at its end."""
    seed: int = 0
    """Seed of the run's PRNG key (< 2**32)."""

    @property
    def samples_per_iter(self) -> int:
        return self.num_envs * self.steps_per_iter

    @property
    def total_samples(self) -> int:
        return self.samples_per_iter * self.iterations

    def validate(self) -> None:
        check_choice("robot", self.robot, envs_lib.ROBOTS)
        check_choice("bootstrap_goal", self.bootstrap_goal, BOOTSTRAP_GOALS)
        positive = [
            "num_envs", "steps_per_iter", "updates_per_iter", "batch_size", "iterations",
            "buffer_size", "hidden", "refresh_period", "chunk_iterations",
            "eval_envs_per_space", "controllability_samples",
        ]  # fmt: skip
        check_ints(self, positive, 1)
        check_ints(self, ("warmup_samples", "eval_every", "checkpoint_every"), 0)
        check_seed(self.seed)
        check_eval_grid(self)
        for name in ("actor_lr", "critic_lr", "alpha_lr", "reach_lr", "init_alpha", "tau"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise ValueError(f"{name}={value!r} must be a positive number")
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"batch_size={self.batch_size} is larger than buffer_size={self.buffer_size}"
            )
        if self.samples_per_iter > self.buffer_size:
            raise ValueError(
                f"one iteration adds {self.samples_per_iter} samples (num_envs * steps_per_iter), "
                f"more than buffer_size={self.buffer_size}"
            )
        check_dtypes(self)
        d = self.discount
        if d is not None and (
            isinstance(d, bool) or not isinstance(d, int | float) or not 0 < d <= 1
        ):
            raise ValueError(f"discount={self.discount!r} must be in (0, 1] or None")
        if self.tau > 1:
            raise ValueError(f"tau={self.tau!r} must be in (0, 1]")
        check_time_budget(self)
        check_env_overrides(self, "pretrain")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["env_overrides"] = dict(self.env_overrides)
        return d

    @staticmethod
    def from_json(d: dict) -> SkillPretrainConfig:
        """The configuration `to_json` wrote (a run's config.json or checkpoint config)."""
        d = dict(d)
        d["env_overrides"] = overrides_from_json(d.get("env_overrides", {}))
        check_known_fields(SkillPretrainConfig, d)
        return SkillPretrainConfig(**d)


def _preset(robot: str, name: str) -> SkillPretrainConfig:
    walker = robot == "walker"
    if name == "paper":
        # Table 3 exactly: 20 (Walker) or 40 (Humanoid) environments, 1000 / 5000 samples and
        # 50 updates per iteration, batch 256 / 1024, 10^4 / 3.7 * 10^4 iterations.
        return SkillPretrainConfig(
            robot=robot, preset=name,
            num_envs=20 if walker else 40,
            steps_per_iter=50 if walker else 125,
            updates_per_iter=50,
            batch_size=256 if walker else 1024,
            iterations=10_000 if walker else 37_000,
            warmup_samples=10_000,
            eval_every=400 if walker else 500,
            checkpoint_every=1000,
        )  # fmt: skip
    if name == "paper_parallel":
        # Table 3's schedule (same samples, updates, batch and samples per update) collected by
        # 1000 / 5000 environments taking one step per iteration instead of 20 / 40 taking 50 /
        # 125. Replay holds the same data; only the ordering of collection changes. On a GPU a
        # vectorized step costs about as much for 20 environments as for 1000, so this removes
        # the 50x sequential environment latency of `paper`.
        return dataclasses.replace(
            _preset(robot, "paper"), preset=name,
            num_envs=1000 if walker else 5000, steps_per_iter=1,
        )  # fmt: skip
    if name == "fast":
        # Massively parallel: 4096 environments and larger batches. Walker: 128k updates of
        # batch 1024 (paper: 500k of 256, about the same transitions sampled in all) on 3.3x the
        # paper's samples; Humanoid: 384k of 2048 (paper: 1.85M of 1024) on 1.06x its samples.
        # Both reuse each sample 4 times (paper: 12.8 and 10.2), in a fraction of the time.
        return SkillPretrainConfig(
            robot=robot, preset=name,
            num_envs=4096, steps_per_iter=2 if walker else 4,
            updates_per_iter=32, batch_size=1024 if walker else 2048,
            iterations=4_000 if walker else 12_000,
            warmup_samples=65_536,
            # Its one GPU run was tuned at Table 3's rates; batches 4-8x larger take them well.
            actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, reach_lr=1e-3,
            eval_every=500, checkpoint_every=1000, chunk_iterations=25,
        )  # fmt: skip
    if name == "smoke":
        # Tiny, for CPUs and tests: every stage runs, nothing is learned.
        return SkillPretrainConfig(
            robot=robot, preset=name,
            num_envs=4, steps_per_iter=4, updates_per_iter=2, batch_size=32,
            iterations=6, warmup_samples=32, buffer_size=2048, hidden=32,
            chunk_iterations=3, eval_every=3, eval_envs_per_space=1,
            controllability_samples=8, checkpoint_every=3,
            env_overrides=(("horizon", 8),),
        )  # fmt: skip
    raise ValueError(f"unknown preset {name!r}; valid presets: {list(PRESET_NAMES)}")


PRESET_NAMES = ("paper", "paper_parallel", "fast", "smoke")


def preset(robot: str, name: str, **overrides) -> SkillPretrainConfig:
    """A named preset for `robot`, with field overrides; validated."""
    check_choice("robot", robot, envs_lib.ROBOTS)
    return with_overrides(_preset(robot, name), overrides)


def make_env(config: SkillPretrainConfig) -> envs_lib.PretrainEnv:
    return envs_lib.make(config.robot, "pretrain", **dict(config.env_overrides))


# ------------------------------------------------------------------------------------------------
# State


@struct.dataclass
class ReachState:
    """The controllability Q-function R(s, a) ~ P(goal reached before the goal ends)."""

    params: Any
    target_params: Any
    opt_state: Any


@struct.dataclass
class TrainState:
    sac: sac_lib.SACState
    reach: ReachState
    replay: replay.ReplayState
    envs: envs_lib.State  # batched over num_envs
    key: Array
    iteration: Array  # int32
    samples: Array  # int32 environment samples collected so far


def policy_input(obs: envs_lib.Observation) -> Array:
    """The skill policy's input: concat(S^p, relative goal, goal-space mask)."""
    return jnp.concatenate([obs.proprio, obs.extra], axis=-1)


@dataclasses.dataclass(frozen=True, eq=False)
class Pretrainer:
    """The pure functions of a pre-training run (all jittable); built by `make_pretrain`."""

    config: SkillPretrainConfig
    env: envs_lib.PretrainEnv
    sac: sac_lib.SAC
    reach_net: SkipQ
    reach_opt: optax.GradientTransformation
    discount: float
    mesh: Mesh  # devices of the data-parallel axis; `config` sizes are totals over all of them

    @property
    def num_devices(self) -> int:
        return self.mesh.size

    # Jitted once per trainer: `pretrain(..., trainer=result.trainer)` (resuming, or another run
    # of the same configuration in this process) reuses the traced programs.
    @functools.cached_property
    def init_jit(self):
        return jax.jit(self.init)

    @functools.cached_property
    def chunk_jit(self):
        return jax.jit(self.chunk, static_argnums=1, donate_argnums=0)

    @functools.cached_property
    def evaluate_jit(self):
        return jax.jit(self.evaluate)

    @functools.cached_property
    def controllability_jit(self):
        return jax.jit(self.controllability)

    @property
    def local_envs(self) -> int:
        return self.config.num_envs // self.num_devices

    @property
    def local_batch(self) -> int:
        return self.config.batch_size // self.num_devices

    # -- init ----------------------------------------------------------------------------------

    def init(self, key: Array) -> TrainState:
        """The global state: environments and replay are split over the devices along their
        leading axis (each device owns a contiguous block and its own write pointer); networks,
        optimizers and counters are replicated. Put it on the devices with `shardings`."""
        cfg = self.config
        k_sac, k_reach, k_env, key = jax.random.split(key, 4)
        env_states = jax.vmap(self.env.reset)(jax.random.split(k_env, cfg.num_envs))
        obs = jnp.zeros((1, self.env.spec.observation_size))
        act = jnp.zeros((1, self.env.spec.action_size))
        reach_params = self.reach_net.init(k_reach, obs, act)
        example = self._transition_example()
        storage = jnp.float32 if cfg.storage_dtype == "float32" else jnp.bfloat16
        # Every leaf gets its own buffer: `pretrain` donates the state, and XLA refuses a buffer
        # donated twice (the reach target starts as the online params; a reset's obs and
        # next_obs, and its goal index and info["goal_space"], are the same arrays).
        copy = lambda tree: jax.tree.map(jnp.copy, tree)  # noqa: E731
        return TrainState(
            sac=self.sac.init(k_sac),
            reach=ReachState(reach_params, copy(reach_params), self.reach_opt.init(reach_params)),
            replay=self._split_pointers(replay.init(example, cfg.buffer_size, storage)),
            envs=copy(env_states),
            key=jax.random.split(key, self.num_devices),
            iteration=jnp.zeros((), jnp.int32),
            samples=jnp.zeros((), jnp.int32),
        )

    def _split_pointers(self, buffer: replay.ReplayState) -> replay.ReplayState:
        zeros = lambda: jnp.zeros((self.num_devices,), jnp.int32)  # noqa: E731  (two buffers)
        return buffer.replace(insert_pos=zeros(), size=zeros())

    def partition_specs(self) -> TrainState:
        """A TrainState-shaped prefix tree of PartitionSpecs (see `init`)."""
        split = P(DATA_AXIS)
        return TrainState(
            sac=P(), reach=P(),
            replay=replay.ReplayState(data=split, insert_pos=split, size=split),
            envs=split, key=split, iteration=P(), samples=P(),
        )  # fmt: skip

    def shardings(self, ts: TrainState) -> TrainState:
        """NamedShardings for every leaf of `ts`, for jax.device_put."""
        specs = self.partition_specs()
        return jax.tree.map(
            lambda spec, sub: jax.tree.map(lambda _: NamedSharding(self.mesh, spec), sub),
            specs, ts, is_leaf=lambda x: isinstance(x, P),
        )  # fmt: skip

    def _transition_example(self) -> dict:
        spec = self.env.spec
        f = jax.ShapeDtypeStruct
        return {
            "obs": f((spec.observation_size,), jnp.float32),
            "action": f((spec.action_size,), jnp.float32),
            "reward": f((), jnp.float32),
            "next_obs": f((spec.observation_size,), jnp.float32),
            "terminal": f((), jnp.float32),
            "reached": f((), jnp.float32),  # the controllability Q's reward
            "goal_done": f((), jnp.float32),  # the goal ended: the controllability Q stops there
            "goal_features": f((spec.goal_feature_size,), jnp.float32),  # s^g of obs
        }

    # -- one iteration -------------------------------------------------------------------------

    def collect(self, ts: TrainState) -> TrainState:
        """`steps_per_iter` vectorized environment steps; transitions go to replay."""
        cfg, env = self.config, self.env
        n, nu = self.local_envs, env.spec.action_size
        warm = ts.samples < cfg.warmup_samples

        def one(carry, t):
            states, key = carry
            key, k_rand, k_pol, k_ref = jax.random.split(key, 4)
            obs = policy_input(states.obs)
            random = jax.random.uniform(k_rand, (n, nu), minval=-1.0, maxval=1.0)
            policy = self.sac.act(ts.sac.actor_params, obs, k_pol)
            action = jnp.where(warm, random, policy)
            nxt = jax.vmap(env.step)(states, action)
            successor = nxt.next_obs
            if cfg.bootstrap_goal == "next":  # the same physics state, the next goal's input
                switched = ((nxt.done > 0) & (nxt.reset == 0))[:, None]
                successor = jax.tree.map(
                    lambda a, b: jnp.where(switched, a, b), nxt.obs, nxt.next_obs
                )
            transition = {
                "obs": obs,
                "action": action,
                "reward": nxt.reward,
                "next_obs": policy_input(successor),
                "terminal": nxt.terminal,
                "reached": nxt.info["reached"],
                # A goal cut short by the random resample could still have been reached: R
                # bootstraps through it (published: RandomReset is not a LastStepOfTask).
                "goal_done": nxt.done * (1.0 - nxt.info["cut_short"]),
                "goal_features": states.obs.goal_features,
            }
            nxt = envs_lib.maybe_refresh_initial_states(
                env, nxt, k_ref, t, cfg.refresh_period, envs_lib.refresh_count(self.local_envs)
            )
            episode = {
                "reward": nxt.reward,
                "reached": nxt.info["reached"],
                "goal_done": nxt.done,
                "fallen": nxt.info["fallen"],
                "physics_error": nxt.info["physics_error"],
            }
            return (nxt, key), (transition, episode)

        key, k_collect = jax.random.split(ts.key)
        # The refresh schedule counts steps over the whole run, not within the iteration: with
        # fewer steps per iteration than refresh_period (paper_parallel takes 1) a per-iteration
        # count never reached it, and every reset reused the state drawn at init.
        t0 = ts.samples // cfg.num_envs
        (states, _), (transitions, episode) = jax.lax.scan(
            one, (ts.envs, k_collect), t0 + jnp.arange(cfg.steps_per_iter)
        )
        flat = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), transitions)
        stats = {
            "train/reward_per_step": jnp.mean(episode["reward"]),
            "train/goals_ended": jnp.sum(episode["goal_done"]),
            "train/goals_reached": jnp.sum(episode["reached"]),
            "train/falls": jnp.sum(episode["fallen"]),
            "train/physics_errors": jnp.sum(episode["physics_error"]),
        }
        ts = ts.replace(
            envs=states,
            replay=replay.add(ts.replay, flat),
            key=key,
            samples=ts.samples + cfg.samples_per_iter,
        )
        return ts, stats

    def reach_update(self, reach: ReachState, actor_params, batch: dict, key: Array):
        """TD update of R: target = reached + (1 - goal_done) R_target(s', a'), in [0, 1], with
        a' ~ pi(s') drawn with `key` (as the published sacmt; not the mean action)."""
        next_action = self.sac.act(actor_params, batch["next_obs"], key)
        next_r = self.reach_net.apply(reach.target_params, batch["next_obs"], next_action)
        target = batch["reached"] + (1.0 - batch["goal_done"]) * next_r
        target = jax.lax.stop_gradient(jnp.clip(target, 0.0, 1.0))

        def loss_fn(params):
            r = self.reach_net.apply(params, batch["obs"], batch["action"])
            return jnp.mean(jnp.square(r - target)), None

        params, opt_state, loss, _ = self.sac.gradient_step(
            loss_fn, reach.params, self.reach_opt, reach.opt_state
        )
        target_params = sac_lib.polyak_update(reach.target_params, params, self.config.tau)
        return ReachState(params, target_params, opt_state), loss

    def learn(self, ts: TrainState) -> tuple[TrainState, dict]:
        """`updates_per_iter` SAC (and controllability) updates, skipped during warm-up."""
        cfg = self.config

        def update(carry, batch, k_sac, k_reach):
            sac_state, reach = carry
            sac_state, metrics = self.sac.update(sac_state, batch, k_sac)
            reach, reach_loss = self.reach_update(reach, sac_state.actor_params, batch, k_reach)
            return (sac_state, reach), {**metrics, "reach_loss": self.sac._mean(reach_loss)}

        def updates(ts: TrainState):
            key, k = jax.random.split(ts.key)
            (sac_state, reach), metrics = offpolicy.scan_updates(
                update, (ts.sac, ts.reach), ts.replay, k, cfg.updates_per_iter,
                self.local_batch, update_keys=2,
            )  # fmt: skip
            metrics = {f"learn/{name}": v for name, v in metrics.items()}
            return ts.replace(sac=sac_state, reach=reach, key=key), metrics

        def skip(ts: TrainState):
            shapes = jax.eval_shape(updates, ts)[1]
            return ts, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        return jax.lax.cond(ts.samples >= cfg.warmup_samples, updates, skip, ts)

    def iteration(self, ts: TrainState) -> tuple[TrainState, dict]:
        ts, collect_stats = self.collect(ts)
        ts, learn_stats = self.learn(ts)
        return ts.replace(iteration=ts.iteration + 1), {**collect_stats, **learn_stats}

    def local_chunk(self, ts: TrainState, length: int) -> tuple[TrainState, dict]:
        """One device's `length` iterations in one lax.scan; metrics averaged (counts summed)
        over iterations and devices. Runs inside `chunk`'s shard_map, on this device's block."""
        ts = ts.replace(
            replay=ts.replay.replace(insert_pos=ts.replay.insert_pos[0], size=ts.replay.size[0]),
            key=ts.key[0],
        )
        ts, stats = jax.lax.scan(lambda s, _: self.iteration(s), ts, None, length=length)
        is_count = lambda k: k.startswith("train/") and k != "train/reward_per_step"  # noqa: E731
        stats = {
            k: jax.lax.psum(jnp.sum(v), DATA_AXIS) if is_count(k)
            else jax.lax.pmean(jnp.mean(v), DATA_AXIS)
            for k, v in stats.items()
        }  # fmt: skip
        ts = ts.replace(
            replay=ts.replay.replace(
                insert_pos=ts.replay.insert_pos[None], size=ts.replay.size[None]
            ),
            key=ts.key[None],
        )
        return ts, stats

    def chunk(self, ts: TrainState, length: int) -> tuple[TrainState, dict]:
        """`length` iterations on all devices (jit with `length` static)."""
        specs = self.partition_specs()
        run = jax.shard_map(
            lambda t: self.local_chunk(t, length),
            mesh=self.mesh, in_specs=(specs,), out_specs=(specs, P()), check_vma=False,
        )  # fmt: skip
        return run(ts)

    def first_shard(self, buffer: replay.ReplayState) -> replay.ReplayState:
        """The replay block of the first device, as a plain buffer."""
        cap = self.config.buffer_size // self.num_devices
        return replay.ReplayState(
            data=jax.tree.map(lambda x: x[:cap], buffer.data),
            insert_pos=buffer.insert_pos[0],
            size=buffer.size[0],
        )

    # -- progress measures ---------------------------------------------------------------------

    def controllability(self, ts: TrainState, key: Array) -> Array:
        """Per goal space: mean R(s, pi(s, g)) over replay states s and goals g ~ U[-1, 1]^F."""
        cfg, space = self.config, self.env.goal_space
        masks = space.subsets
        m = cfg.controllability_samples
        k_sample, k_goal = jax.random.split(key)
        batch = replay.sample(self.first_shard(ts.replay), k_sample, m)
        p = self.env.spec.proprio_size
        proprio, features = batch["obs"][:, :p], batch["goal_features"]

        def per_space(mask, k):
            mask_b = jnp.broadcast_to(mask, features.shape)
            target = jax.vmap(gs.sample_goal, in_axes=(None, 0, 0, 0))(
                space, jax.random.split(k, m), features, mask_b
            )
            rel = gs.relative_goal(space, features, target, mask_b)
            obs = jnp.concatenate([proprio, rel, mask_b], axis=-1)
            mean, _ = self.sac.actor.apply(ts.sac.actor_params, obs)
            r = self.reach_net.apply(ts.reach.params, obs, jnp.tanh(mean))
            return jnp.mean(jnp.clip(r, 0.0, 1.0))

        return jax.vmap(per_space)(masks, jax.random.split(k_goal, masks.shape[0]))

    @functools.cached_property
    def eval_env(self) -> envs_lib.PretrainEnv:
        """The training environment without the random goal resample: an evaluation goal ends
        only when reached, at the horizon or in a fall, never by chance (Table 3's Humanoid
        resamples with probability 0.01 a step, which would end half of the 72-step goals)."""
        env = copy.copy(self.env)
        env.config = dataclasses.replace(env.config, resample_prob=0.0)
        return env

    def evaluate(self, actor_params) -> dict[str, Array]:
        """Deterministic skill, `eval_envs_per_space` goals per goal space, fixed seeds.

        Each episode draws one goal in its goal space and runs until that goal ends (reached,
        horizon, or a fall). Returns per goal space the success rate, the mean final distance
        and the mean squared action (over the action's entries and the goal's steps).
        """
        cfg, env = self.config, self.eval_env
        masks = env.goal_space.subsets
        k = cfg.eval_envs_per_space
        spaces = jnp.repeat(jnp.arange(masks.shape[0]), k)
        keys = jax.random.split(jax.random.PRNGKey(EVAL_SEED), spaces.shape[0])

        def start(key, space):
            k_reset, k_goal = jax.random.split(key)
            state = env.reset(k_reset)
            features = state.obs.goal_features
            target = gs.sample_goal(env.goal_space, k_goal, features, masks[space])
            goal = state.task.replace(subset=space, mask=masks[space], target=target)
            return state.replace(task=goal, obs=env.observe(state.data, features, goal))

        states = jax.vmap(start)(keys, spaces)
        horizon = env.config.horizon

        def one(carry, _):
            states, active, reached, final, action_sq, steps = carry
            mean, _ = self.sac.actor.apply(actor_params, policy_input(states.obs))
            action = jnp.tanh(mean)
            nxt = jax.vmap(env.step)(states, action)
            ended = active & (nxt.done > 0)
            reached = reached | (active & (nxt.info["reached"] > 0))
            final = jnp.where(ended, nxt.info["distance"], final)
            action_sq = action_sq + jnp.where(active, jnp.mean(action * action, axis=-1), 0.0)
            steps = steps + active
            return (nxt, active & ~ended, reached, final, action_sq, steps), None

        n = spaces.shape[0]
        zeros = jnp.zeros(n)
        init = (states, jnp.ones(n, bool), jnp.zeros(n, bool), zeros, zeros, zeros)
        (_, _, reached, final, action_sq, steps), _ = jax.lax.scan(one, init, None, horizon)
        per_space = lambda x: x.reshape(masks.shape[0], k).mean(axis=1)  # noqa: E731
        return {
            "success": per_space(reached.astype(jnp.float32)),
            "final_distance": per_space(final),
            "action_sq": per_space(action_sq / jnp.maximum(steps, 1.0)),
        }


def make_pretrain(config: SkillPretrainConfig, devices=None) -> Pretrainer:
    """The run's pure functions, data-parallel over `devices` (default: all local devices)."""
    config.validate()
    devices = jax.local_devices() if devices is None else list(devices)
    d = len(devices)
    for name in ("num_envs", "batch_size", "buffer_size"):
        if getattr(config, name) % d:
            raise ValueError(
                f"{name}={getattr(config, name)} must be divisible by the {d} devices it is "
                f"split over (use CUDA_VISIBLE_DEVICES to choose fewer)"
            )
    env = make_env(config)
    discount = config.discount if config.discount is not None else 1.0 - 1.0 / env.config.horizon
    matmul = None if config.matmul_dtype == "float32" else jnp.bfloat16
    sac_config = sac_lib.SACConfig(
        discount=discount,
        tau=config.tau,
        actor_lr=config.actor_lr,
        critic_lr=config.critic_lr,
        alpha_lr=config.alpha_lr,
        init_alpha=config.init_alpha,
        hidden=config.hidden,
        matmul_dtype=matmul,
    )
    agent = sac_lib.make_sac(
        env.spec.observation_size, env.spec.action_size, sac_config, axis_name=DATA_AXIS
    )
    return Pretrainer(
        config=config,
        env=env,
        sac=agent,
        reach_net=SkipQ(config.hidden, matmul_dtype=matmul),
        reach_opt=optax.adam(config.reach_lr),
        discount=discount,
        mesh=Mesh(np.array(devices), (DATA_AXIS,)),
    )


# ------------------------------------------------------------------------------------------------
# The run


# The driver's own fields: they do not enter the compiled programs, so runs that differ only in
# them can share one trainer (`pretrain(..., trainer=...)`).
DRIVER_FIELDS = (
    "iterations", "chunk_iterations", "eval_every", "checkpoint_every", "time_budget_min", "seed",
)  # fmt: skip


@dataclasses.dataclass
class PretrainResult:
    config: SkillPretrainConfig
    state: TrainState
    evaluation: dict[str, np.ndarray]  # last evaluation: success, final_distance per goal space
    controllability: np.ndarray
    out_dir: Path | None
    wall_clock_s: float
    trainer: Pretrainer  # its compiled programs, for another run of the same configuration


RESUME_MAY_CHANGE = ("iterations", "time_budget_min", "checkpoint_every")


def pretrain(config: SkillPretrainConfig, out_dir: str | Path | None = None,
             resume: bool = False, progress: bool = True,
             trainer: Pretrainer | None = None) -> PretrainResult:  # fmt: skip
    """Runs pre-training; with `out_dir`, writes metrics, checkpoints and the exported skill.

    `trainer`: the `result.trainer` of an earlier call whose configuration differs at most in
    `DRIVER_FIELDS` (e.g. resuming in the same process), to reuse its compiled programs instead
    of tracing them again.
    """
    if trainer is not None:
        driver.check_reuse("trainer", trainer.config.to_json(), config.to_json(), DRIVER_FIELDS)
    config.validate()
    done = driver.drive(lambda: _job(config, trainer or make_pretrain(config)),
                        driver.Plan.of(config), config.to_json(), out_dir, resume=resume,
                        progress=progress, may_change=RESUME_MAY_CHANGE)  # fmt: skip
    evaluation = dict(done.evaluation)  # the last one's `COLUMNS`
    ctrl = evaluation.pop("controllability")
    out = Path(out_dir) if out_dir is not None else None
    return PretrainResult(config, done.state, evaluation, ctrl, out, done.wall_clock_s,
                          done.programs)  # fmt: skip


# Per goal space, what an evaluation measures, and its name in the records ("eval_success/x").
COLUMNS = {"success": "eval_success", "final_distance": "eval_distance",
           "action_sq": "eval_action_sq", "controllability": "controllability"}  # fmt: skip


def _job(config: SkillPretrainConfig, trainer: Pretrainer) -> driver.Job:
    """Pre-training in the driver's loop: its programs, its evaluation (success and
    controllability per goal space) and the skill it exports."""
    names = gs.subset_names(trainer.env.goal_space)

    def evaluate(state: TrainState, record: dict):  # the evaluation: `COLUMNS`, per goal space
        evaluation = jax.device_get(trainer.evaluate_jit(state.sac.actor_params))
        key = jax.random.fold_in(jax.random.PRNGKey(EVAL_SEED), record["iteration"])
        evaluation["controllability"] = trainer.controllability_jit(state, key)
        cols = {k: np.asarray(evaluation[k]) for k in COLUMNS}
        fields = {f"eval/{k}_mean": float(v.mean()) for k, v in cols.items()}
        fields.update({f"{COLUMNS[k]}/{name}": float(v[i])
                       for i, name in enumerate(names) for k, v in cols.items()})  # fmt: skip
        return cols, fields

    def final(cols: dict, record: dict) -> dict:
        rows = {name: {k: float(v[i]) for k, v in cols.items()} for i, name in enumerate(names)}
        return {"goal_spaces": list(names), **{k: v.tolist() for k, v in cols.items()},
                "success_mean": float(cols["success"].mean()), "per_goal_space": rows,
                "iteration": record["iteration"], "samples": record["samples"]}  # fmt: skip

    def export(state: TrainState, out: Path) -> None:
        driver.require_finite(state.sac.actor_params, "skill parameters: not exported")
        export_skill(out / "skill", trainer, state.sac.actor_params)

    return driver.Job(
        # One compiled program: run op by op, the batched MJX reset dispatches (and compiles)
        # every operation separately, which takes longer than the whole program.
        init=lambda: trainer.init_jit(jax.random.PRNGKey(config.seed)),
        # Committed to the devices like the chunk's outputs: with the uncommitted arrays of
        # `init`, the second chunk call would see other argument signatures and compile again.
        commit=lambda state: jax.device_put(state, trainer.shardings(state)),
        chunk=trainer.chunk_jit, evaluate=evaluate, final=final,
        params=lambda state: (state.sac, state.reach), export=export, programs=trainer,
    )  # fmt: skip
