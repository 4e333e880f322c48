"""HSD-3 high-level training on a benchmark task (Algorithm 2, appendix D), one seed.

PureJaxRL / Brax style: `make_train(config, skill)` returns pure, jittable
`(init_fn, chunk_fn, evaluate_fn)`; `train` is the Python driver around compiled chunks that
logs JSONL metrics and evaluates. No host round-trips happen inside a chunk.

One iteration, all inside `lax.scan`:
  `steps_per_iter` times: N vmapped task environments take one control step each. An environment
  whose option ended (every c steps, c = 5, or 1 on PoleBalance; an episode end also ends it)
  first picks a new high-level action (F, g) from the high-level observation
  concat[task S^+, S^p]: uniformly at random (`HSD3.random_action`) while fewer than
  `warmup_samples` environment steps were taken, else sampled from pi_f, pi_g (`HSD3.act`). The
  action is back-projected to a fixed absolute target (`agents.hierarchy`), and the frozen skill
  acts deterministically (tanh of its mean) on concat[S^p, target - s^g, mask of F] for the
  option's steps.
  Then `updates_per_iter` HSD-3 updates (`HSD3.multi_update`) on uniform replay batches, once
  `warmup_samples` steps were collected.

High-level transitions (on-device replay, `hsdjax.replay`):
  dense_updates=True (default; reference 5.1 "DynE-style dense updates"): every environment step
  of an option of L steps (L = c, or fewer if the episode ended inside it) is one transition,
  stored when the option ends. For in-option step i (= `time`, the critic's extra input):
      obs      = high-level observation at step i
      action   = the option's (F, g), as chosen at its start
      reward   = sum_{m=i}^{L-1} gamma^(m-i) r_m          (task rewards, fall penalty included)
      discount = gamma^(L-i) = gamma^(k+1), k = L-1-i steps left after i
      next_obs = high-level observation after the option's last step (where the next option
                 starts; before an episode reset, so a time-limit end bootstraps correctly)
      terminal = the option's last step was terminal (a fall, or a task end): no bootstrap
  dense_updates=False: only i = 0 is stored (one transition per option: the discounted sum over
  the option, discount gamma^L, terminal if the episode terminated inside the option).
  Diagnostic fields kept in replay next to `HSD3Batch`'s: `step_reward` (r_i), `t` (the global
  environment step index of obs) and `env` (the environment index).

Evaluation (appendix E): `eval_episodes` episodes (50) with the deterministic high level
(argmax pi_f, tanh of pi_g's mean) and the deterministic skill, from environment seeds that are a
fixed function of `EVAL_SEED` and the episode index (identical for every evaluation of every run
and method). Per episode: `return`, the sum of rewards (fall penalty -1 included), `score`,
`info["episode_score"]` at the episode's end (the published metric: task reward without the fall
penalty; a fall step scores 0), and `length`. The reported numbers are their means.

Not implemented here: checkpointing / resume of high-level runs (the driver keeps the state in
memory; `HSD3TrainState` is a pytree that `checkpoint.Checkpointer` could save), data
parallelism over several devices, and the published code's absolute-x input of the high level.
The `paper` preset is Table 5 per robot (its learning rates are 10x those of the published
config, which are the dataclass defaults).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hsdjax import envs as envs_lib
from hsdjax import replay
from hsdjax.agents import hierarchy as hier
from hsdjax.agents import hsd3 as hsd3_lib
from hsdjax.train.checkpoint import Skill, load_skill
from hsdjax.train.config_checks import check_dtypes, check_ints

Array = jax.Array

# Evaluation episode e always starts from jax.random.fold_in(PRNGKey(EVAL_SEED), e).
EVAL_SEED = 20211206

# XLA options that halve CPU compile times of the MJX programs (slower code): for smoke runs
# and tests on a CPU, e.g. `train(..., compiler_options=FAST_COMPILE)`.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}

DEFAULT_ACTION_INTERVAL = 5
TASK_ACTION_INTERVAL = {"pole_balance": 1}


@dataclasses.dataclass(frozen=True)
class HSD3TrainConfig:
    """Everything that defines a high-level training run; `preset` gives the named ones.

    An iteration is `steps_per_iter` control steps of `num_envs` environments followed by
    `updates_per_iter` HSD-3 updates on batches of `batch_size`; `iterations` of them make the run.
    """

    robot: str = "walker"
    task: str = "hurdles"
    preset: str = "custom"
    num_envs: int = 1
    steps_per_iter: int = 50
    updates_per_iter: int = 50
    batch_size: int = 256
    iterations: int = 100_000
    warmup_samples: int = 10_000
    buffer_size: int = 1_000_000
    storage_dtype: str = "float32"
    action_interval: int | None = None  # c; None: 5, PoleBalance 1
    dense_updates: bool = True
    hidden: int = 256
    depth: int = 4
    discount: float = 0.99
    tau: float = 0.005
    task_lr: float = 3e-4
    subgoal_lr: float = 3e-4
    critic_lr: float = 1e-4
    alpha_lr: float = 1e-4
    init_alpha_d: float = 1.0
    init_alpha_c: float = 1.0
    target_entropy_factor_d: float = 0.5
    target_entropy_factor_c: float = 1.0
    matmul_dtype: str = "float32"
    env_overrides: tuple[tuple[str, Any], ...] = ()  # e.g. (("episode_length", 200),)
    refresh_period: int = 8  # steps between refreshes of cached resets (0: never refresh)
    chunk_iterations: int = 100  # iterations per compiled call (logging granularity)
    eval_every: int = 2000  # iterations between evaluations (0: only at the end)
    eval_episodes: int = 50
    seed: int = 0

    @property
    def samples_per_iter(self) -> int:
        return self.num_envs * self.steps_per_iter

    @property
    def total_samples(self) -> int:
        return self.samples_per_iter * self.iterations

    @property
    def interval(self) -> int:
        """c: control steps per high-level action."""
        if self.action_interval is not None:
            return self.action_interval
        return TASK_ACTION_INTERVAL.get(self.task, DEFAULT_ACTION_INTERVAL)

    def agent_config(self) -> hsd3_lib.HSD3Config:
        return hsd3_lib.HSD3Config(
            hidden=self.hidden, depth=self.depth, discount=self.discount, tau=self.tau,
            task_lr=self.task_lr, subgoal_lr=self.subgoal_lr, critic_lr=self.critic_lr,
            alpha_lr=self.alpha_lr, init_alpha_d=self.init_alpha_d,
            init_alpha_c=self.init_alpha_c,
            target_entropy_factor_d=self.target_entropy_factor_d,
            target_entropy_factor_c=self.target_entropy_factor_c,
            matmul_dtype=None if self.matmul_dtype == "float32" else jnp.bfloat16,
        )  # fmt: skip

    def validate(self) -> None:
        if self.robot not in envs_lib.ROBOTS:
            raise ValueError(f"unknown robot {self.robot!r}; valid robots: {list(envs_lib.ROBOTS)}")
        if self.task not in envs_lib.BENCHMARK_TASKS:
            raise ValueError(
                f"unknown task {self.task!r}; valid tasks: {list(envs_lib.BENCHMARK_TASKS)}"
            )
        positive = [
            "num_envs", "steps_per_iter", "updates_per_iter", "batch_size", "iterations",
            "buffer_size", "hidden", "depth", "chunk_iterations", "eval_episodes",
        ]  # fmt: skip
        check_ints(self, positive, 1)
        check_ints(self, ("warmup_samples", "eval_every", "refresh_period", "seed"), 0)
        c = self.interval
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ValueError(
                f"action_interval={self.action_interval!r} must be None or an int >= 1"
            )
        if not isinstance(self.dense_updates, bool):
            raise ValueError(f"dense_updates={self.dense_updates!r} must be a bool")
        if self.num_envs * c > self.buffer_size:
            raise ValueError(
                f"one step may store num_envs * c = {self.num_envs * c} transitions, more than "
                f"buffer_size={self.buffer_size}"
            )
        check_dtypes(self)
        self.agent_config()  # HSD3Config checks the learning rates, temperatures, discount, tau

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["env_overrides"] = dict(self.env_overrides)
        d["interval"] = self.interval
        return d


def _preset(name: str, robot: str, task: str) -> HSD3TrainConfig:
    walker = robot == "walker"
    base = dict(robot=robot, task=task, preset=name)
    if not walker:
        base["task_lr"] = 1e-4  # the published Humanoid config
    if name == "paper":
        # Table 5 per robot: Walker 1 environment, 50 samples and 50 updates of batch 256 per
        # iteration, replay 10^6, 10^3 warm-up samples, evaluation every 1000 iterations, and its
        # learning rates (10x those of the published config, which are HSD3TrainConfig's
        # defaults); Humanoid 5 environments x 100 steps (500 samples), batch 512, replay 2 * 10^6,
        # 10^4 warm-up, evaluation every 400 iterations. Walker's 5 * 10^6 samples are the budget
        # the appendix reports (Humanoid 5 * 10^7).
        lrs = (dict(task_lr=3e-3, subgoal_lr=3e-3, critic_lr=1e-3, alpha_lr=1e-3) if walker
               else dict(task_lr=1e-3, subgoal_lr=3e-3, critic_lr=1e-3, alpha_lr=1e-3))  # fmt: skip
        base.update(lrs)
        if walker:
            return HSD3TrainConfig(
                **base, num_envs=1, steps_per_iter=50, updates_per_iter=50, batch_size=256,
                iterations=100_000, warmup_samples=1_000, buffer_size=1_000_000,
                chunk_iterations=100, eval_every=1000,
            )  # fmt: skip
        return HSD3TrainConfig(
            **base, num_envs=5, steps_per_iter=100, updates_per_iter=50, batch_size=512,
            iterations=100_000, warmup_samples=10_000, buffer_size=2_000_000,
            chunk_iterations=20, eval_every=400,
        )  # fmt: skip
    if name == "parallel":
        # GPU: 64 environments one step each per iteration and 64 updates (the same
        # updates-per-sample ratio as `paper`), about the same number of samples.
        return HSD3TrainConfig(
            **base, num_envs=64, steps_per_iter=1, updates_per_iter=64, batch_size=256,
            iterations=78_125, warmup_samples=10_000, buffer_size=1_000_000,
            chunk_iterations=250, eval_every=1500,
        )  # fmt: skip
    if name == "smoke":
        # Tiny, for CPUs and tests: every stage runs, nothing is learned.
        return HSD3TrainConfig(
            **base, num_envs=2, steps_per_iter=4, updates_per_iter=2, batch_size=16,
            iterations=6, warmup_samples=8, buffer_size=512, hidden=16,
            chunk_iterations=3, eval_every=3, eval_episodes=2, refresh_period=0,
            env_overrides=(("episode_length", 20),),
        )  # fmt: skip
    raise ValueError(f"unknown preset {name!r}; valid presets: {list(PRESET_NAMES)}")


PRESET_NAMES = ("paper", "parallel", "smoke")


def preset(name: str, robot: str = "walker", task: str = "hurdles", **overrides) -> HSD3TrainConfig:
    """A named preset for `robot` on `task`, with field overrides; validated."""
    config = _preset(name, robot, task)
    valid = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"unknown config field(s) {unknown}; valid fields: {valid}")
    config = dataclasses.replace(config, **overrides)
    config.validate()
    return config


# ------------------------------------------------------------------------------------------------
# State


@struct.dataclass
class OptionBuffer:
    """Per environment, the current option's steps so far (slots 0..step-1 are filled)."""

    obs: Array  # (N, c, obs_size) high-level observations
    reward: Array  # (N, c) task rewards (0 in unfilled slots)
    t: Array  # (N, c) int32 global environment step index of each slot


@struct.dataclass
class HSD3TrainState:
    agent: hsd3_lib.HSD3State
    skill_params: Any  # the frozen skill's parameters (an argument, not a compiled constant)
    replay: replay.ReplayState
    envs: envs_lib.State  # batched over num_envs
    option: hier.Option  # batched over num_envs
    buffer: OptionBuffer
    episode_return: Array  # (N,) running sum of rewards of the current episodes
    key: Array
    iteration: Array  # int32
    samples: Array  # int32 environment steps taken so far (all environments)


def _where(cond: Array, on_true: Any, on_false: Any) -> Any:
    """tree_where with a (N,) condition broadcast over each leaf's trailing axes."""

    def pick(a, b):
        c = jnp.reshape(cond, cond.shape + (1,) * (jnp.ndim(a) - cond.ndim))
        return jnp.where(c, a, b)

    return jax.tree.map(pick, on_true, on_false)


def _nan_to_zero(x: Array) -> Array:
    return jnp.where(jnp.isfinite(x), x, 0.0)


def _reward_to_go_weights(gamma: float, c: int) -> np.ndarray:
    """W (c, c) with W[i, m] = gamma^(m - i) for m >= i, else 0: rewards-to-go = r @ W.T."""
    i, m = np.meshgrid(np.arange(c), np.arange(c), indexing="ij")
    return np.where(m >= i, np.power(gamma, np.maximum(m - i, 0)), 0.0).astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class HSD3Trainer:
    """The pure functions of a high-level training run (all jittable); built by `make_trainer`.

    Jitted versions (compiled once per trainer, shared by the driver and tests) are the
    `*_jit` cached properties.
    """

    config: HSD3TrainConfig
    env: envs_lib.RobotEnv
    skill: Skill
    agent: hsd3_lib.HSD3
    compiler_options: tuple[tuple[str, Any], ...] = ()  # XLA options for every compilation

    @property
    def goal_space(self):
        return self.env.spec.goal_space

    @property
    def obs_size(self) -> int:
        return self.env.spec.extra_size + self.env.spec.proprio_size

    @property
    def interval(self) -> int:
        return self.config.interval

    @property
    def episode_length(self) -> int:
        return int(self.env.config.episode_length)

    # -- init ----------------------------------------------------------------------------------

    def reset_envs(self, keys: Array) -> envs_lib.State:
        """vmapped env.reset over keys (E, 2)."""
        return jax.vmap(self.env.reset)(keys)

    def empty_option(self, states: envs_lib.State) -> hier.Option:
        """A placeholder option with step 0 everywhere: a new action is chosen at once."""
        n = states.reset.shape[0]
        return hier.start_option(
            self.goal_space,
            states.obs.goal_features,
            jnp.zeros((n,), jnp.int32),
            jnp.zeros((n, self.goal_space.dim), jnp.float32),
        )

    def transition_example(self) -> dict:
        f = jax.ShapeDtypeStruct
        n, o = self.goal_space.dim, self.obs_size
        return {
            "obs": f((o,), jnp.float32),
            "action_subset": f((), jnp.int32),
            "action_goal": f((n,), jnp.float32),
            "reward": f((), jnp.float32),
            "discount": f((), jnp.float32),
            "terminal": f((), jnp.float32),
            "next_obs": f((o,), jnp.float32),
            "time": f((), jnp.int32),
            # diagnostics (not read by the updates)
            "step_reward": f((), jnp.float32),
            "t": f((), jnp.int32),
            "env": f((), jnp.int32),
        }

    def init_from_envs(self, key: Array, env_states: envs_lib.State) -> HSD3TrainState:
        """The initial state around already reset environments (jittable, no physics)."""
        cfg = self.config
        n, c = cfg.num_envs, self.interval
        storage = jnp.float32 if cfg.storage_dtype == "float32" else jnp.bfloat16
        k_agent, key = jax.random.split(key)
        return HSD3TrainState(
            agent=self.agent.init(k_agent),
            skill_params=jax.tree.map(jnp.asarray, self.skill.params),
            replay=replay.init(self.transition_example(), cfg.buffer_size, storage),
            envs=env_states,
            option=self.empty_option(env_states),
            buffer=OptionBuffer(
                obs=jnp.zeros((n, c, self.obs_size), jnp.float32),
                reward=jnp.zeros((n, c), jnp.float32),
                t=jnp.zeros((n, c), jnp.int32),
            ),
            episode_return=jnp.zeros((n,), jnp.float32),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            samples=jnp.zeros((), jnp.int32),
        )

    def env_keys(self, key: Array) -> Array:
        return jax.random.split(jax.random.fold_in(key, 1), self.config.num_envs)

    def init(self, key: Array) -> HSD3TrainState:
        """Pure init: reset the training environments, fresh agent, empty replay."""
        return self.init_from_envs(key, self.reset_envs(self.env_keys(key)))

    # -- acting --------------------------------------------------------------------------------

    def _control_step(self, skill_params, states, option: hier.Option, subset, goal):
        """Starts (F, g) where the option ended, then one deterministic skill step."""
        fresh = hier.start_option(self.goal_space, states.obs.goal_features, subset, goal)
        new = option.step == 0
        option = _where(new, fresh, option)
        skill_obs = hier.skill_input(self.goal_space, option, states.obs)
        action = hier.skill_action(self.skill, skill_obs, skill_params)
        nxt = jax.vmap(self.env.step)(states, action)
        end = (option.step + 1 >= self.interval) | (nxt.done > 0)
        return nxt, option, new, end

    def _env_step(self, carry, t: Array):
        """One control step of all training environments; stores finished options' transitions."""
        cfg, c = self.config, self.interval
        gamma = cfg.discount
        states, option, buf, rb, ep_ret, key, (policy_params, skill_params), warm = carry
        n = cfg.num_envs
        key, k_act, k_rand, k_ref = jax.random.split(key, 4)
        hl = hier.high_level_observation(states.obs)
        r_subset, r_goal = self.agent.random_action(k_rand, (n,))
        p_subset, p_goal = self.agent.act(policy_params, hl, k_act)
        subset = jnp.where(warm, r_subset, p_subset)
        goal = jnp.where(warm, r_goal, p_goal)
        nxt, option, new, end = self._control_step(skill_params, states, option, subset, goal)
        reward = _nan_to_zero(nxt.reward).astype(jnp.float32)

        # Slot i of the option buffer.
        i = option.step
        slot = jax.nn.one_hot(i, c, dtype=jnp.float32) > 0  # (N, c)
        t_env = jnp.full((n,), t, jnp.int32)
        buf = OptionBuffer(
            obs=jnp.where(slot[..., None], hl[:, None, :], buf.obs),
            reward=jnp.where(slot, reward[:, None], jnp.where(new[:, None], 0.0, buf.reward)),
            t=jnp.where(slot, t_env[:, None], buf.t),
        )

        # Transitions of options that ended with this step (slots 0..i).
        w = jnp.asarray(_reward_to_go_weights(gamma, c))
        to_go = buf.reward @ w.T  # (N, c): sum_{m >= j} gamma^(m-j) r_m (unfilled slots are 0)
        j = jnp.arange(c, dtype=jnp.int32)
        length = i + 1
        valid = end[:, None] & (j[None, :] <= i[:, None])
        if not cfg.dense_updates:
            valid = valid & (j[None, :] == 0)
        steps_left = jnp.maximum(length[:, None] - j[None, :], 0).astype(jnp.float32)
        discount = jnp.power(jnp.float32(gamma), steps_left)
        bcast = lambda x: jnp.broadcast_to(x[:, None], (n, c, *x.shape[1:]))  # noqa: E731
        transitions = {
            "obs": buf.obs,
            "action_subset": bcast(option.subset),
            "action_goal": bcast(option.goal),
            "reward": to_go,
            "discount": discount,
            "terminal": bcast(nxt.terminal.astype(jnp.float32)),
            "next_obs": bcast(hier.high_level_observation(nxt.next_obs)),
            "time": jnp.broadcast_to(j, (n, c)),
            "step_reward": buf.reward,
            "t": buf.t,
            "env": jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, c)),
        }
        flat = jax.tree.map(lambda x: x.reshape((n * c, *x.shape[2:])), transitions)
        rb = replay.add(rb, flat, where=valid.reshape(-1))
        option = option.replace(step=jnp.where(end, 0, i + 1))

        done = nxt.done > 0
        ep_ret = ep_ret + reward
        stats = {
            "reward": jnp.sum(reward),
            "episodes": jnp.sum(done),
            "episode_return": jnp.sum(jnp.where(done, ep_ret, 0.0)),
            "episode_score": jnp.sum(jnp.where(done, nxt.info["episode_score"], 0.0)),
            "falls": jnp.sum(nxt.info["fallen"]),
            "terminals": jnp.sum(nxt.terminal),
            "options": jnp.sum(new),
            "transitions": jnp.sum(valid),
        }
        ep_ret = jnp.where(done, 0.0, ep_ret)
        if cfg.refresh_period:
            nxt = jax.lax.cond(
                t % cfg.refresh_period == cfg.refresh_period - 1,
                lambda s: envs_lib.refresh_initial_states(
                    self.env, s, k_ref, max(1, cfg.num_envs // 4)
                ),
                lambda s: s,
                nxt,
            )
        params = (policy_params, skill_params)
        return (nxt, option, buf, rb, ep_ret, key, params, warm), stats

    # -- one iteration -------------------------------------------------------------------------

    def collect(self, ts: HSD3TrainState) -> tuple[HSD3TrainState, dict]:
        cfg = self.config
        warm = ts.samples < cfg.warmup_samples
        key, k_collect = jax.random.split(ts.key)
        carry = (
            ts.envs, ts.option, ts.buffer, ts.replay, ts.episode_return, k_collect,
            (ts.agent.policy_params, ts.skill_params), warm,
        )  # fmt: skip
        t0 = ts.iteration * cfg.steps_per_iter
        carry, stats = jax.lax.scan(self._env_step, carry, t0 + jnp.arange(cfg.steps_per_iter))
        envs, option, buf, rb, ep_ret, _, _, _ = carry
        ts = ts.replace(
            envs=envs, option=option, buffer=buf, replay=rb, episode_return=ep_ret, key=key,
            samples=ts.samples + cfg.samples_per_iter,
        )  # fmt: skip
        return ts, jax.tree.map(jnp.sum, stats)

    def learn(self, ts: HSD3TrainState) -> tuple[HSD3TrainState, dict]:
        """`updates_per_iter` HSD-3 updates, skipped during warm-up (and on an empty replay)."""
        cfg = self.config

        def updates(ts: HSD3TrainState):
            key, k = jax.random.split(ts.key)
            agent, metrics = self.agent.multi_update(
                ts.agent, ts.replay, k, cfg.updates_per_iter, cfg.batch_size
            )
            metrics = {f"learn/{name}": v for name, v in metrics.items()}
            return ts.replace(agent=agent, key=key), {**metrics, "learn/active": jnp.float32(1)}

        def skip(ts: HSD3TrainState):
            shapes = jax.eval_shape(updates, ts)[1]
            return ts, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        ready = (ts.samples >= cfg.warmup_samples) & (ts.replay.size > 0)
        return jax.lax.cond(ready, updates, skip, ts)

    def iteration(self, ts: HSD3TrainState) -> tuple[HSD3TrainState, dict]:
        ts, collect_stats = self.collect(ts)
        ts, learn_stats = self.learn(ts)
        return ts.replace(iteration=ts.iteration + 1), {**collect_stats, **learn_stats}

    def chunk(self, ts: HSD3TrainState, length: int | None = None) -> tuple[HSD3TrainState, dict]:
        """`length` (default `chunk_iterations`, static) iterations in one lax.scan.

        Metrics: `train/*` over the chunk's steps (means per step, per finished episode, counts),
        `learn/*` averaged over the iterations that updated.
        """
        length = self.config.chunk_iterations if length is None else length
        ts, stats = jax.lax.scan(lambda s, _: self.iteration(s), ts, None, length=length)
        steps = jnp.float32(length * self.config.samples_per_iter)
        sums = {k: jnp.sum(stats[k]) for k in (
            "reward", "episodes", "episode_return", "episode_score", "falls", "terminals",
            "options", "transitions",
        )}  # fmt: skip
        episodes = jnp.maximum(sums["episodes"], 1.0)
        active = stats["learn/active"]
        n_active = jnp.sum(active)
        out = {
            "train/reward_per_step": sums["reward"] / steps,
            "train/episodes": sums["episodes"],
            "train/episode_return_mean": sums["episode_return"] / episodes,
            "train/episode_score_mean": sums["episode_score"] / episodes,
            "train/falls": sums["falls"],
            "train/terminals": sums["terminals"],
            "train/options": sums["options"],
            "train/transitions": sums["transitions"],
            "learn/iterations": n_active,
        }
        for k, v in stats.items():
            if k.startswith("learn/") and k != "learn/active":
                out[k] = jnp.sum(v * active) / jnp.maximum(n_active, 1.0)
        return ts, out

    # -- evaluation ----------------------------------------------------------------------------

    def eval_keys(self, num: int | None = None) -> Array:
        """Reset keys of the evaluation episodes: episode e uses fold_in(PRNGKey(EVAL_SEED), e)."""
        num = self.config.eval_episodes if num is None else num
        base = jax.random.PRNGKey(EVAL_SEED)
        return jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.arange(num))

    def eval_initial_states(self) -> envs_lib.State:
        return self.reset_envs(self.eval_keys())

    def evaluate_from(
        self, policy_params, states: envs_lib.State, key: Array, skill_params=None
    ) -> dict:
        """Deterministic episodes from `states` (one per environment): per-episode `return`,
        `score` (info["episode_score"] at the episode's end) and `length`. `skill_params`
        defaults to the skill's own."""
        skill_params = self.skill.params if skill_params is None else skill_params
        e = states.reset.shape[0]
        option = self.empty_option(states)
        zeros = jnp.zeros((e,), jnp.float32)

        def cond(carry):
            t, _, _, active, *_ = carry
            return (t < self.episode_length) & jnp.any(active)

        def body(carry):
            t, states, option, active, ret, score, length, key = carry
            key, k = jax.random.split(key)
            hl = hier.high_level_observation(states.obs)
            subset, goal = self.agent.act(policy_params, hl, k, deterministic=True)
            nxt, option, _, end = self._control_step(skill_params, states, option, subset, goal)
            option = option.replace(step=jnp.where(end, 0, option.step + 1))
            ret = ret + jnp.where(active, _nan_to_zero(nxt.reward), 0.0)
            ended = active & (nxt.done > 0)
            score = jnp.where(ended, nxt.info["episode_score"], score)
            length = length + active.astype(jnp.int32)
            return t + 1, nxt, option, active & ~ended, ret, score, length, key

        init = (
            jnp.zeros((), jnp.int32), states, option, jnp.ones((e,), bool), zeros, zeros,
            jnp.zeros((e,), jnp.int32), key,
        )  # fmt: skip
        _, _, _, _, ret, score, length, _ = jax.lax.while_loop(cond, body, init)
        return {"return": ret, "score": score, "length": length}

    def evaluate(self, policy_params, key: Array) -> dict:
        """Pure evaluation on the fixed seeds (resets included)."""
        return self.evaluate_from(policy_params, self.eval_initial_states(), key)

    # -- compiled, cached (one compilation per trainer and argument shapes) ------------------

    @functools.cached_property
    def reset_jit(self):
        return jax.jit(self.reset_envs)

    @functools.cached_property
    def init_from_envs_jit(self):
        return jax.jit(self.init_from_envs)

    @functools.cached_property
    def chunk_jit(self):
        return jax.jit(self.chunk, static_argnums=1, donate_argnums=0)

    @functools.cached_property
    def evaluate_from_jit(self):
        return jax.jit(self.evaluate_from)

    @functools.cached_property
    def _compiled(self) -> dict:
        return {}

    def _call(self, name: str, jitted, args: tuple, static: tuple = ()):
        """jitted(*args, *static) through an ahead-of-time executable compiled with
        `compiler_options`, cached by name, static arguments and argument shapes."""
        leaves, treedef = jax.tree.flatten(args)
        shapes = tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves)
        key = (name, static, treedef, shapes)
        exe = self._compiled.get(key)
        if exe is None:
            options = dict(self.compiler_options) or None
            exe = jitted.lower(*args, *static).compile(options)
            self._compiled[key] = exe
        return exe(*args)

    def reset_call(self, keys: Array) -> envs_lib.State:
        return self._call("reset", self.reset_jit, (keys,))

    @functools.cached_property
    def eval_states(self) -> envs_lib.State:
        """The evaluation episodes' initial states, computed once (with `reset_call`, so a run
        whose num_envs equals eval_episodes compiles the reset once)."""
        return self.reset_call(self.eval_keys())

    def init_state(self, key: Array) -> HSD3TrainState:
        """`init` through the compiled pieces; every leaf its own buffer (donation)."""
        states = self.reset_call(self.env_keys(key))
        ts = self._call("init", self.init_from_envs_jit, (key, states))
        ts = jax.tree.map(jnp.copy, ts)
        return jax.device_put(ts, jax.devices()[0])

    def chunk_call(self, state: HSD3TrainState, length: int | None = None):
        """`chunk(state, length)` compiled (the state is donated)."""
        length = self.config.chunk_iterations if length is None else length
        return self._call("chunk", self.chunk_jit, (state,), (length,))

    def run_evaluation(self, policy_params, key: Array | None = None) -> dict[str, np.ndarray]:
        """Evaluation on the fixed seeds (compiled once per trainer), as host numpy arrays."""
        key = jax.random.PRNGKey(EVAL_SEED) if key is None else key
        args = (policy_params, self.eval_states, key, self.skill.params)
        return jax.device_get(self._call("eval", self.evaluate_from_jit, args))


def check_skill(skill: Skill, env: envs_lib.RobotEnv, robot: str) -> None:
    """ValueError unless `skill` was pre-trained for this robot and goal space."""
    spec = env.spec
    if skill.config.get("robot") != robot:
        raise ValueError(f"the skill is for robot {skill.config.get('robot')!r}, not {robot!r}")
    expected = spec.proprio_size + 2 * spec.goal_space.dim
    if skill.obs_size != expected or skill.action_size != spec.action_size:
        raise ValueError(
            f"skill network sizes (obs {skill.obs_size}, action {skill.action_size}) do not "
            f"match the {robot} (obs {expected} = proprio + relative goal + mask, action "
            f"{spec.action_size})"
        )
    if tuple(skill.goal_space.names) != tuple(spec.goal_space.names):
        raise ValueError(
            f"skill goal features {skill.goal_space.names} differ from the environment's "
            f"{spec.goal_space.names}"
        )


def make_trainer(
    config: HSD3TrainConfig, skill: Skill, compiler_options: dict | None = None
) -> HSD3Trainer:
    """The run's pure functions; `compiler_options` (e.g. `FAST_COMPILE`) are passed to XLA for
    the trainer's own compilations (`init_state`, `chunk_call`, `run_evaluation`)."""
    config.validate()
    env = envs_lib.make(config.robot, config.task, **dict(config.env_overrides))
    check_skill(skill, env, config.robot)
    obs_size = env.spec.extra_size + env.spec.proprio_size
    agent = hsd3_lib.make_hsd3(obs_size, env.spec.goal_space, config.agent_config())
    options = tuple(sorted((compiler_options or {}).items()))
    return HSD3Trainer(config=config, env=env, skill=skill, agent=agent, compiler_options=options)


def make_train(config: HSD3TrainConfig, skill: Skill):
    """(init_fn, chunk_fn, evaluate_fn), pure and jittable:

    init_fn(key) -> HSD3TrainState
    chunk_fn(state) -> (state, metrics): `chunk_iterations` iterations in one lax.scan
    evaluate_fn(policy_params, key) -> {"return", "score", "length"}: (eval_episodes,) each,
        deterministic policies on the fixed evaluation seeds (`policy_params` is
        `state.agent.policy_params`)
    """
    trainer = make_trainer(config, skill)
    return trainer.init, trainer.chunk, trainer.evaluate


# ------------------------------------------------------------------------------------------------
# The driver


@dataclasses.dataclass
class HSD3Result:
    config: HSD3TrainConfig
    state: HSD3TrainState
    evaluation: dict[str, np.ndarray] | None  # last evaluation, per episode
    evaluations: list[dict]  # every evaluation's summary (iteration, samples, means)
    out_dir: Path | None
    wall_clock_s: float
    trainer: HSD3Trainer


def eval_summary(evaluation: dict) -> dict[str, float]:
    ret = np.asarray(evaluation["return"], np.float64)
    score = np.asarray(evaluation["score"], np.float64)
    return {
        "eval/return_mean": float(ret.mean()),
        "eval/return_std": float(ret.std()),
        "eval/score_mean": float(score.mean()),
        "eval/score_std": float(score.std()),
        "eval/length_mean": float(np.mean(evaluation["length"])),
    }


def train(
    config: HSD3TrainConfig,
    skill_dir: str | Path | Skill,
    out_dir: str | Path | None = None,
    progress: bool = True,
    compiler_options: dict | None = None,
) -> HSD3Result:
    """Runs high-level training with the skill in `skill_dir` (or a loaded `Skill`).

    With `out_dir`: config.json, metrics.jsonl (+ TensorBoard) through `RunLogger`, and
    final_evaluation.json with the last evaluation's per-episode returns and scores. No
    checkpoints are written (not implemented yet). `compiler_options`: see `make_trainer`.
    """
    from hsdjax.train import logging as run_logging

    skill = skill_dir if isinstance(skill_dir, Skill) else load_skill(skill_dir)
    trainer = make_trainer(config, skill, compiler_options)
    out = Path(out_dir) if out_dir is not None else None
    logger = run_logging.RunLogger(out, config.to_json(), progress=progress) if out else None
    state = trainer.init_state(jax.random.PRNGKey(config.seed))

    t_start = time.perf_counter()
    last_eval, evaluations, it = None, [], 0
    while it < config.iterations:
        length = min(config.chunk_iterations, config.iterations - it)
        t0 = time.perf_counter()
        state, stats = trainer.chunk_call(state, length)
        stats = jax.device_get(stats)
        dt = time.perf_counter() - t0
        it = int(state.iteration)
        record = {k: float(v) for k, v in stats.items()}
        record.update(
            iteration=it,
            samples=int(state.samples),
            chunk_s=dt,
            env_steps_per_s=length * config.samples_per_iter / dt,
            updates_per_s=length * config.updates_per_iter / dt,
        )
        bad = [k for k, v in record.items() if isinstance(v, float) and not math.isfinite(v)]
        if bad:
            record["nonfinite_metrics"] = ",".join(bad)
        due_eval = (config.eval_every and it % config.eval_every < length) or (
            it >= config.iterations
        )
        if due_eval:
            key = jax.random.fold_in(jax.random.PRNGKey(EVAL_SEED), it)
            last_eval = trainer.run_evaluation(state.agent.policy_params, key)
            summary = eval_summary(last_eval)
            record.update(summary)
            evaluations.append({"iteration": it, "samples": int(state.samples), **summary})
        if logger is not None:
            logger.log(record, done_iters=it, total_iters=config.iterations)
        elif progress:
            print(
                f"iter {it}/{config.iterations} samples {record['samples']} "
                f"{record['env_steps_per_s']:.0f} env steps/s "
                f"reward/step {record['train/reward_per_step']:.4g}",
                flush=True,
            )
    wall = time.perf_counter() - t_start
    if out is not None:
        if last_eval is not None:
            (out / "final_evaluation.json").write_text(json.dumps({
                "robot": config.robot, "task": config.task, "eval_seed": EVAL_SEED,
                "return": np.asarray(last_eval["return"]).tolist(),
                "score": np.asarray(last_eval["score"]).tolist(),
                "length": np.asarray(last_eval["length"]).tolist(),
                **eval_summary(last_eval),
                "iteration": it, "samples": int(state.samples), "wall_clock_s": wall,
            }, indent=1))  # fmt: skip
        logger.close()
    return HSD3Result(config, state, last_eval, evaluations, out, wall, trainer)


__all__ = [
    "EVAL_SEED",
    "FAST_COMPILE",
    "HSD3Result",
    "HSD3TrainConfig",
    "HSD3TrainState",
    "HSD3Trainer",
    "PRESET_NAMES",
    "OptionBuffer",
    "eval_summary",
    "make_train",
    "make_trainer",
    "preset",
    "train",
]
