"""The off-policy core of the task-training methods: flat SAC (`hsdjax.train.flat_sac`) and HSD-3
with its variants SD, SD* and HSD-Bandit (`hsdjax.train.hsd3`) plug their own environment step
and agent update into one jittable training iteration (`iteration`, read top to bottom):

  collect  `steps_per_iter` calls of the method's `step` in one `lax.scan`, each stepping the N
           task environments once and handing back the transitions it stores (the method
           decides what a transition is: an action, an option's steps); with actions drawn
           uniformly at random while fewer than `warmup_samples` environment steps were taken
           (checked at the iteration's start);
  store    each step's transitions go to the on-device replay (`hsdjax.replay`) as they come;
  learn    once `warmup_samples` steps were collected, `scan_updates`: `updates_per_iter`
           updates, each on its own uniform replay batch of `batch_size`, in one `lax.scan`.

`chunk` runs `length` iterations in one `lax.scan` and reduces their statistics to the logged
metrics. `OffPolicyTrainer` holds what a method's trainer shares around its step: the task
environment, the agent, init, chunk and the cached-reset refresh; `OffPolicyConfig` the run's
schedule, and `schedule` the named presets' schedules (the same for every method: appendix E
trains the baselines with HSD-3's hyper-parameters).

A method's step is `step(state, key, t, warm) -> (state, key, transitions, where, stats)`: `state`
its train state (a flax struct dataclass with at least `agent`, `replay`, `key`, `iteration` and
`samples`, and optionally `states_seen`, a `simhash.StateCounter` of the visited states), `key`
the collection's key chain, `t` the global step index of the environments' current step, `warm`
whether actions are random; `transitions` a batch for `replay.add` (with its `where` mask, or
None to store all), `stats` sums over the environments of this step, named as
the chunk reports them (`train/NAME`): the chunk's total, divided by the chunk's samples where
NAME ends in `_per_step` and by its finished episodes (the stat `episodes`) where it ends in
`_mean` (`episode_stats` gives those every method logs).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from hsdjax import envs as envs_lib
from hsdjax import replay, simhash
from hsdjax.agents import hierarchy as hier
from hsdjax.train.config_checks import (
    check_choice,
    check_dtypes,
    check_env_overrides,
    check_eval_grid,
    check_ints,
    check_seed,
)
from hsdjax.train.single_run import SingleRunTrainer

Array = jax.Array
State = Any  # a method's train state (see the module docstring)
StepFn = Callable[[State, Array, Array, Array], tuple[State, Array, Any, Array | None, dict]]
UpdateFn = Callable[..., tuple[Any, dict]]  # update(agent_state, batch, *keys)


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig:
    """The fields every off-policy run has; a method's config adds its agent's (`agent_config`).

    An iteration is `steps_per_iter` control steps of `num_envs` environments followed by
    `updates_per_iter` updates on batches of `batch_size`; `iterations` of them make the run.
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
    """Gradient steps of the agent per iteration, after the warm-up."""
    batch_size: int = 256
    """Transitions per gradient step."""
    iterations: int = 100_000
    """Iterations of the run (its length; may grow on --resume)."""
    warmup_samples: int = 10_000
    """Samples of uniform random actions before the policy acts and learning starts."""
    buffer_size: int = 1_000_000
    """Replay capacity per run, in transitions."""
    storage_dtype: str = "float32"
    """How replay stores observations: float32 or bfloat16 (half the memory)."""
    hidden: int = 256
    """Units per hidden layer of the agent's networks (HSD-3: of the high level)."""
    depth: int = 4
    """Hidden layers of the agent's networks (D2RL)."""
    discount: float = 0.99
    """Discount per control step."""
    tau: float = 0.005
    """Polyak rate of the target critic per update."""
    matmul_dtype: str = "float32"
    """Matmul input precision: float32, or bfloat16 (float32 accumulation)."""
    env_overrides: tuple[tuple[str, Any], ...] = ()
    """Task settings, e.g. (("episode_length", 200),); --env NAME=VALUE."""
    refresh_period: int = 8
    """Control steps between refreshes of cached initial states (0: never)."""
    chunk_iterations: int = 100
    """Iterations per compiled call: the logging granularity."""
    eval_every: int = 2000
    """Iterations between evaluations (0: only at the end); a multiple of chunk_iterations."""
    eval_episodes: int = 50
    """Deterministic evaluation episodes on the fixed seeds (appendix E: 50)."""
    seed: int = 0
    """Seed of the first run (run r: seed + r; < 2**32)."""
    simhash_bits: int = simhash.DEFAULT_BITS
    """SimHash code bits for counting unique visited states (appendix F.3; 2**bits bytes per
    run; 0: no count)."""

    @property
    def samples_per_iter(self) -> int:
        return self.num_envs * self.steps_per_iter

    @property
    def total_samples(self) -> int:
        return self.samples_per_iter * self.iterations

    @property
    def transitions_per_step(self) -> int:
        """The most transitions one control step stores (one per environment)."""
        return self.num_envs

    @property
    def agent_matmul_dtype(self):
        """`matmul_dtype` as the agents take it: None (float32) or jnp.bfloat16."""
        return None if self.matmul_dtype == "float32" else jnp.bfloat16

    def agent_config(self) -> Any:
        raise NotImplementedError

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
        if self.simhash_bits != 0:
            simhash.check_bits(self.simhash_bits)
        check_eval_grid(self)
        if self.transitions_per_step > self.buffer_size:
            raise ValueError(
                f"one step may store {self.transitions_per_step} transitions, more than "
                f"buffer_size={self.buffer_size}"
            )
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size={self.batch_size} exceeds buffer_size={self.buffer_size}")
        check_env_overrides(self)
        check_dtypes(self)
        self.agent_config()  # the agent's config checks its learning rates, temperatures, ...

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["env_overrides"] = dict(self.env_overrides)
        return d


PRESET_NAMES = ("paper", "parallel", "smoke")

# paper: Table 5 per robot with the published configs' sizes and budgets (Walker 5 * 10^6
# samples, the appendix's; Humanoid 5 * 10^7), evaluations every 5 * 10^4 / 2 * 10^5 samples as
# published. parallel: for a GPU, 64 environments per iteration with Table 5's updates per sample
# (Walker 1, Humanoid 0.1), batch, replay and warm-up, about paper's samples.
_SCHEDULE_FIELDS = (
    "num_envs", "steps_per_iter", "updates_per_iter", "batch_size", "iterations",
    "warmup_samples", "buffer_size", "chunk_iterations", "eval_every",
)  # fmt: skip
_SCHEDULES = {
    ("paper", "walker"):      (1, 50, 50, 256, 100_000, 1_000, 1_000_000, 100, 1000),
    ("paper", "humanoid"):    (5, 100, 50, 512, 100_000, 10_000, 2_000_000, 20, 400),
    ("parallel", "walker"):   (64, 1, 64, 256, 78_125, 1_000, 1_000_000, 250, 1500),
    ("parallel", "humanoid"): (64, 8, 50, 512, 97_656, 10_000, 2_000_000, 25, 400),
}  # fmt: skip
# Tiny, for CPUs and tests: every stage runs, nothing is learned (warm-up: the method's).
_SMOKE = dict(
    num_envs=2, steps_per_iter=4, updates_per_iter=2, batch_size=16, iterations=6,
    buffer_size=512, hidden=16, chunk_iterations=3, eval_every=3, eval_episodes=2,
    refresh_period=0, env_overrides=(("episode_length", 20),), simhash_bits=10,
)  # fmt: skip


def schedule(name: str, robot: str) -> dict[str, Any]:
    """The fields of preset `name` for `robot` that every method shares."""
    if name not in PRESET_NAMES:
        raise ValueError(f"unknown preset {name!r}; valid presets: {list(PRESET_NAMES)}")
    if name == "smoke":
        return dict(_SMOKE)
    values = _SCHEDULES[name, "walker" if robot == "walker" else "humanoid"]
    return dict(zip(_SCHEDULE_FIELDS, values, strict=True))


# ------------------------------------------------------------------------------------------------
# The iteration


def scan_updates(
    update: UpdateFn,
    state: Any,
    buffer: replay.ReplayState,
    key: Array,
    num_updates: int,
    batch_size: int,
    update_keys: int = 1,
) -> tuple[Any, dict[str, Array]]:
    """`num_updates` calls of `update(state, batch, *keys)` in one `lax.scan`, each on its own
    uniform replay sample of `batch_size`; returns the last state and the metrics averaged over
    the updates. Update i splits `jax.random.split(key, num_updates)[i]` into the sampling key
    and `update_keys` keys for `update`. `num_updates`, `batch_size` and `update_keys` are
    static."""
    if isinstance(num_updates, bool) or not isinstance(num_updates, int) or num_updates < 1:
        raise ValueError(f"num_updates must be a positive int, got {num_updates!r}")

    def one(state, k):
        k_sample, *k_update = jax.random.split(k, 1 + update_keys)
        return update(state, replay.sample(buffer, k_sample, batch_size), *k_update)

    state, metrics = jax.lax.scan(one, state, jax.random.split(key, num_updates))
    return state, jax.tree.map(jnp.mean, metrics)


def iteration(
    ts: State, config: OffPolicyConfig, step: StepFn, update: UpdateFn
) -> tuple[State, dict[str, Array]]:
    """One training iteration: collect and store `steps_per_iter` steps, then learn (skipped
    during warm-up and on an empty replay). Returns the step stats summed over the steps and the
    `learn/*` metrics (zeros and `learn/active` 0 where it did not learn)."""
    warm = ts.samples < config.warmup_samples

    def collect(carry, t):
        ts, key = carry
        if getattr(ts, "states_seen", None) is not None:  # the states the step acts in
            # appendix F.3 hashes the full observation, obstacles and ball included
            seen = ts.states_seen.add(hier.high_level_observation(ts.envs.obs))
            ts = ts.replace(states_seen=seen)
        ts, key, transitions, where, stats = step(ts, key, t, warm)
        return (ts.replace(replay=replay.add(ts.replay, transitions, where)), key), stats

    key, k_collect = jax.random.split(ts.key)
    t0 = ts.iteration * config.steps_per_iter
    (ts, _), stats = jax.lax.scan(collect, (ts, k_collect), t0 + jnp.arange(config.steps_per_iter))
    ts = ts.replace(key=key, samples=ts.samples + config.samples_per_iter)

    def learn(ts):
        key, k = jax.random.split(ts.key)
        agent, metrics = scan_updates(
            update, ts.agent, ts.replay, k, config.updates_per_iter, config.batch_size
        )
        metrics = {f"learn/{name}": v for name, v in metrics.items()}
        return ts.replace(agent=agent, key=key), {**metrics, "learn/active": jnp.float32(1)}

    def skip(ts):
        shapes = jax.eval_shape(learn, ts)[1]
        return ts, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    ready = (ts.samples >= config.warmup_samples) & (ts.replay.size > 0)
    ts, learn_stats = jax.lax.cond(ready, learn, skip, ts)
    stats = jax.tree.map(jnp.sum, stats)
    return ts.replace(iteration=ts.iteration + 1), {**stats, **learn_stats}


def chunk(
    ts: State, length: int, config: OffPolicyConfig, step: StepFn, update: UpdateFn
) -> tuple[State, dict[str, Array]]:
    """`length` (static) iterations in one `lax.scan`. Metrics: `train/*` over the chunk's steps
    (see the module docstring), `learn/iterations` (the iterations that learned) and `learn/*`
    averaged over those."""
    ts, stats = jax.lax.scan(
        lambda s, _: iteration(s, config, step, update), ts, None, length=length
    )
    steps = jnp.float32(length * config.samples_per_iter)
    sums = {k: jnp.sum(v) for k, v in stats.items() if not k.startswith("learn/")}
    episodes = jnp.maximum(sums["episodes"], 1.0)
    out = {}
    for name, total in sums.items():
        if name.endswith("_per_step"):
            total = total / steps
        elif name.endswith("_mean"):
            total = total / episodes
        out[f"train/{name}"] = total
    if getattr(ts, "states_seen", None) is not None:
        out["train/unique_states"] = ts.states_seen.unique().astype(jnp.float32)
    active = stats["learn/active"]
    n_active = out["learn/iterations"] = jnp.sum(active)
    for k, v in stats.items():
        if k.startswith("learn/") and k != "learn/active":
            out[k] = jnp.sum(v * active) / jnp.maximum(n_active, 1.0)
    return ts, out


def episode_stats(
    nxt: envs_lib.State, reward: Array, episode_return: Array
) -> tuple[Array, dict[str, Array]]:
    """The running returns after a step of the environments (restarted where an episode ended)
    and the step's stats every method logs; `reward` is the step's task reward (N,)."""
    done = nxt.done > 0
    episode_return = episode_return + reward
    stats = {
        "reward_per_step": jnp.sum(reward),
        "episodes": jnp.sum(done),
        "episode_return_mean": jnp.sum(jnp.where(done, episode_return, 0.0)),
        "episode_score_mean": jnp.sum(jnp.where(done, nxt.info["episode_score"], 0.0)),
        "falls": jnp.sum(nxt.info["fallen"]),
        "terminals": jnp.sum(nxt.terminal),
    }
    return jnp.where(done, 0.0, episode_return), stats


# ------------------------------------------------------------------------------------------------
# The trainer around a method's step


def task_env(config: OffPolicyConfig) -> envs_lib.RobotEnv:
    """The run's task environment, after validating `config`."""
    config.validate()
    return envs_lib.make(config.robot, config.task, **dict(config.env_overrides))


def obs_size(env: envs_lib.RobotEnv) -> int:
    """Size of the agents' observation, concat[task S^+, S^p]
    (`agents.hierarchy.high_level_observation`)."""
    return env.spec.extra_size + env.spec.proprio_size


def compiler_options_tuple(options: dict | None) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted((options or {}).items()))


# What every method's transitions carry for tests and diagnosis (the updates do not read them):
# the global environment step index of the transition's obs and the environment's index.
DIAGNOSTICS = {"t": jax.ShapeDtypeStruct((), jnp.int32), "env": jax.ShapeDtypeStruct((), jnp.int32)}


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class OffPolicyTrainer(SingleRunTrainer):
    """A method's pure functions around its `step(ts, key, t, warm)` and its agent's `update`
    (all jittable, vmappable over runs): `init`, `chunk`, and `SingleRunTrainer`'s evaluation.
    A method adds `init_from_envs(key, env_states, ...)`, `step` and `greedy_policy`."""

    config: OffPolicyConfig
    env: envs_lib.RobotEnv
    agent: Any  # has update(agent_state, batch, key) -> (agent_state, metrics)
    compiler_options: tuple[tuple[str, Any], ...] = ()  # XLA options for every compilation
    # The vmap axis over independent runs when `chunk` is vmapped (`downstream.MultiRun`), so
    # that the cached-reset refresh stays a real branch (`envs.maybe_refresh_initial_states`).
    run_axis: str | None = None

    @property
    def obs_size(self) -> int:
        return obs_size(self.env)

    @property
    def episode_length(self) -> int:
        return int(self.env.config.episode_length)

    def reset_envs(self, keys: Array) -> envs_lib.State:
        """vmapped env.reset over keys (E, 2)."""
        return jax.vmap(self.env.reset)(keys)

    def env_keys(self, key: Array) -> Array:
        return jax.random.split(jax.random.fold_in(key, 1), self.config.num_envs)

    def init(self, key: Array, *per_run) -> State:
        """Pure init: reset the training environments, fresh agent, empty replay; `per_run` as
        the method's `init_from_envs` takes it."""
        return self.init_from_envs(key, self.reset_envs(self.env_keys(key)), *per_run)

    def init_fields(
        self, key: Array, agent_state: Any, example: dict, env_states: envs_lib.State, **replay_kw
    ) -> dict[str, Any]:
        """The fields every method's initial state has: the agent's state, an empty replay of
        `example` transitions (and `DIAGNOSTICS`), the environments, zero returns and counters,
        the unique-state counter (None without one) and `key`."""
        cfg = self.config
        storage = jnp.float32 if cfg.storage_dtype == "float32" else jnp.bfloat16
        example = {**example, **DIAGNOSTICS}
        return dict(
            agent=agent_state,
            replay=replay.init(example, cfg.buffer_size, storage, **replay_kw),
            envs=env_states,
            episode_return=jnp.zeros((cfg.num_envs,), jnp.float32),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            samples=jnp.zeros((), jnp.int32),
            states_seen=None if not cfg.simhash_bits else simhash.make(
                cfg.robot, cfg.task, self.obs_size, cfg.simhash_bits
            ),
        )  # fmt: skip

    def refresh(self, states: envs_lib.State, key: Array, t: Array) -> envs_lib.State:
        """The cached-reset refresh after step `t` (every `refresh_period` steps, if any)."""
        cfg = self.config
        if not cfg.refresh_period:
            return states
        return envs_lib.maybe_refresh_initial_states(
            self.env, states, key, t, cfg.refresh_period, envs_lib.refresh_count(cfg.num_envs),
            axis_name=self.run_axis,
        )  # fmt: skip

    def step(self, ts: State, key: Array, t: Array, warm: Array):
        """The method's environment step (the contract: the module docstring)."""
        raise NotImplementedError

    def chunk(self, ts: State, length: int | None = None) -> tuple[State, dict]:
        """`length` (default `chunk_iterations`, static) iterations: `offpolicy.chunk`."""
        length = self.config.chunk_iterations if length is None else length
        return chunk(ts, length, self.config, self.step, self.agent.update)
