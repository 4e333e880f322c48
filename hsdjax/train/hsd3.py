"""HSD-3 high-level training on a benchmark task (Algorithm 2, appendix D), and SD and
HSD-Bandit on the same machinery (`HSD3TrainConfig.method`); the functions of one run.

PureJaxRL / Brax style: `make_train(config, skill)` returns pure, jittable
`(init_fn, chunk_fn, evaluate_fn)`. `hsdjax.train.downstream` vmaps them over seeds (and SD*'s
goal spaces) and is the driver (logging, evaluation, checkpoints). No host round-trips happen
inside a chunk.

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

Not implemented here: data parallelism over several devices, and the published code's
absolute-x input of the high level. SD and HSD-Bandit use HSD-3's presets (appendix E: identical
hyper-parameters); the published configs' own learning rates, environments and HSD-Bandit's
31,000 warm-up samples are not (the README's deviations list them).
The `paper` preset is Table 5 per robot with the published config's learning rates (the
dataclass defaults; Table 5's are 10x those).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hsdjax import envs as envs_lib
from hsdjax import replay
from hsdjax.agents import hierarchy as hier
from hsdjax.agents import hsd3 as hsd3_lib
from hsdjax.train.checkpoint import Skill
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


DEFAULT_ACTION_INTERVAL = 5
TASK_ACTION_INTERVAL = {"pole_balance": 1}

# The high-level methods this trainer runs (SD* is a sweep of SD runs: `hsdjax.train.downstream`).
METHODS = ("hsd3", "sd", "hsd_bandit")

# HSD-Bandit's sliding window of finished episodes (reference 5.2: window 500).
BANDIT_WINDOW = 500


@dataclasses.dataclass(frozen=True)
class HSD3TrainConfig:
    """Everything that defines a high-level training run; `preset` gives the named ones.

    An iteration is `steps_per_iter` control steps of `num_envs` environments followed by
    `updates_per_iter` HSD-3 updates on batches of `batch_size`; `iterations` of them make the run.
    """

    robot: str = "walker"
    """The robot: walker or humanoid."""
    task: str = "hurdles"
    """The benchmark task."""
    preset: str = "custom"
    """The preset this configuration came from (a label in config.json)."""
    method: str = "hsd3"
    """hsd3; sd (one goal space: pi_g and a critic, no pi_f); hsd_bandit (goal space uniform in
    training, the best arm of a sliding-window bandit over episode returns at evaluation). The
    goal spaces each run may use are given per run (`init(key, allowed)`)."""
    critic_input: str = "channels"
    """The critic's goal input: one channel per goal space (appendix E) or plain (the published
    HSD-Bandit's critic)."""
    num_envs: int = 1
    """Task environments per run, stepped in parallel."""
    steps_per_iter: int = 50
    """Control steps of every environment per iteration."""
    updates_per_iter: int = 50
    """High-level gradient steps per iteration, after the warm-up."""
    batch_size: int = 256
    """Transitions per gradient step."""
    iterations: int = 100_000
    """Iterations of the run (its length; may grow on --resume)."""
    warmup_samples: int = 10_000
    """Samples of uniform random high-level actions before learning starts."""
    buffer_size: int = 1_000_000
    """Replay capacity per run, in transitions."""
    storage_dtype: str = "float32"
    """How replay stores observations: float32 or bfloat16 (half the memory)."""
    action_interval: int | None = None
    """c, control steps per high-level action; None: 5, PoleBalance 1."""
    dense_updates: bool = True
    """Store every step of an option as a high-level transition (DynE-style), not only its start."""
    hidden: int = 256
    """Units per hidden layer of the high-level networks."""
    depth: int = 4
    """Hidden layers of the high-level networks (D2RL)."""
    discount: float = 0.99
    """Discount per control step."""
    tau: float = 0.005
    """Polyak rate of the target critic per update."""
    task_lr: float = 3e-4
    """Adam learning rate of pi_f, the goal-space policy (published Walker 3e-4, Humanoid 1e-4;
    Table 5: 3e-3 / 1e-3)."""
    subgoal_lr: float = 3e-4
    """Adam learning rate of pi_g, the subgoal policy (published 3e-4; Table 5: 3e-3)."""
    critic_lr: float = 1e-4
    """Adam learning rate of the twin critic (published 1e-4; Table 5: 1e-3)."""
    alpha_lr: float = 1e-4
    """Adam learning rate of both temperatures (published 1e-4; Table 5: 1e-3)."""
    init_alpha_d: float = 1.0
    """Initial temperature of the goal-space choice."""
    init_alpha_c: float = 1.0
    """Initial temperature of the subgoals, one per goal space."""
    target_entropy_factor_d: float = 0.5
    """pi_f's target entropy as a fraction of log(goal spaces)."""
    target_entropy_factor_c: float = 1.0
    """pi_g's target entropy: minus this per active goal dimension."""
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
            task_choice="uniform" if self.method == "hsd_bandit" else "learned",
            critic_input=self.critic_input,
        )  # fmt: skip

    def validate(self) -> None:
        check_choice("robot", self.robot, envs_lib.ROBOTS)
        check_choice("method", self.method, METHODS)
        check_choice("task", self.task, envs_lib.BENCHMARK_TASKS)
        positive = [
            "num_envs", "steps_per_iter", "updates_per_iter", "batch_size", "iterations",
            "buffer_size", "hidden", "depth", "chunk_iterations", "eval_episodes",
        ]  # fmt: skip
        check_ints(self, positive, 1)
        check_ints(self, ("warmup_samples", "eval_every", "refresh_period"), 0)
        check_seed(self.seed)
        check_eval_grid(self)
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
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size={self.batch_size} exceeds buffer_size={self.buffer_size}")
        check_env_overrides(self)
        check_dtypes(self)
        # HSD3Config checks critic_input, the learning rates, temperatures, discount and tau.
        self.agent_config()

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["env_overrides"] = dict(self.env_overrides)
        d["interval"] = self.interval
        return d


def _preset(name: str, robot: str, task: str) -> HSD3TrainConfig:
    walker = robot == "walker"
    base = dict(robot=robot, task=task, preset=name)  # SD and HSD-Bandit: the same (appendix E)
    if not walker:
        base["task_lr"] = 1e-4  # the published Humanoid config
    if name == "paper":
        # Table 5 per robot: Walker 1 environment, 50 samples and 50 updates of batch 256 per
        # iteration, replay 10^6, 10^3 warm-up samples, evaluation every 1000 iterations;
        # Humanoid 5 environments x 100 steps (500 samples), batch 512, replay 2 * 10^6, 10^4
        # warm-up, evaluation every 400 iterations. Walker's 5 * 10^6 samples are the budget the
        # appendix reports (Humanoid 5 * 10^7). Learning rates: the published config's (the
        # defaults); Table 5's are 10x those.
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
        # GPU: 64 environments per iteration with Table 5's updates-per-sample ratio (Walker 1,
        # Humanoid 0.1), batch size, replay and warm-up (Walker 10^3, Humanoid 10^4), about the
        # paper preset's samples (as flat SAC's `parallel`); the published learning rates (the
        # defaults).
        if walker:
            return HSD3TrainConfig(
                **base, num_envs=64, steps_per_iter=1, updates_per_iter=64, batch_size=256,
                iterations=78_125, warmup_samples=1_000, buffer_size=1_000_000,
                chunk_iterations=250, eval_every=1500,
            )  # fmt: skip
        return HSD3TrainConfig(
            **base, num_envs=64, steps_per_iter=8, updates_per_iter=50, batch_size=512,
            iterations=97_656, warmup_samples=10_000, buffer_size=2_000_000,
            chunk_iterations=25, eval_every=400,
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
    """A named preset for `robot` on `task`, with field overrides (`method=` included);
    validated."""
    return with_overrides(_preset(name, robot, task), overrides)


# ------------------------------------------------------------------------------------------------
# State


@struct.dataclass
class OptionBuffer:
    """Per environment, the current option's steps so far (slots 0..step-1 are filled)."""

    obs: Array  # (N, c, obs_size) high-level observations
    reward: Array  # (N, c) task rewards (0 in unfilled slots)
    t: Array  # (N, c) int32 global environment step index of each slot


@struct.dataclass
class BanditWindow:
    """The last `BANDIT_WINDOW` finished training episodes: the goal space active at the
    episode's end (the arm credited, as released) and the episode's return."""

    arm: Array  # (W,) int32
    value: Array  # (W,) float32
    filled: Array  # (W,) bool
    pos: Array  # () int32 next slot

    @staticmethod
    def empty(size: int = BANDIT_WINDOW) -> BanditWindow:
        return BanditWindow(
            arm=jnp.zeros((size,), jnp.int32), value=jnp.zeros((size,), jnp.float32),
            filled=jnp.zeros((size,), bool), pos=jnp.zeros((), jnp.int32),
        )  # fmt: skip

    def add(self, ended: Array, arm: Array, value: Array) -> BanditWindow:
        """Appends the entries where `ended` (N,) holds, in environment order."""
        size = self.arm.shape[0]
        order = jnp.cumsum(ended.astype(jnp.int32)) - 1
        slot = jnp.where(ended, (self.pos + order) % size, size)  # size: out of range, dropped
        return BanditWindow(
            arm=self.arm.at[slot].set(arm.astype(jnp.int32), mode="drop"),
            value=self.value.at[slot].set(value.astype(jnp.float32), mode="drop"),
            filled=self.filled.at[slot].set(True, mode="drop"),
            pos=(self.pos + jnp.sum(ended.astype(jnp.int32))) % size,
        )

    def means(self, num_arms: int) -> tuple[Array, Array]:
        """Per arm: (mean value in the window, count)."""
        onehot = jax.nn.one_hot(self.arm, num_arms) * self.filled[:, None]
        count = jnp.sum(onehot, axis=0)
        return jnp.sum(onehot * self.value[:, None], axis=0) / jnp.maximum(count, 1.0), count

    def best_arm(self, allowed: Array) -> Array:
        """The allowed arm with the highest sum / (count + 1) of its windowed returns, as the
        published sliding-window bandit's `best_action()`: means shrunk towards 0 by one phantom
        zero return, so an arm never seen scores 0; ties (an empty window) go to the first."""
        mean, count = self.means(allowed.shape[0])
        score = jnp.where(allowed > 0, mean * count / (count + 1.0), -jnp.inf)
        return jnp.argmax(score)


@struct.dataclass
class HSD3TrainState:
    agent: hsd3_lib.HSD3State  # agent.allowed: the goal spaces of this run
    # The frozen skill's parameters: an argument, not a compiled constant, and shared (not
    # batched) when runs are vmapped (see `run_axes`).
    skill_params: Any
    replay: replay.ReplayState
    envs: envs_lib.State  # batched over num_envs
    option: hier.Option  # batched over num_envs
    buffer: OptionBuffer
    episode_return: Array  # (N,) running sum of rewards of the current episodes
    bandit: BanditWindow  # finished episodes' returns per goal space (HSD-Bandit's choice)
    key: Array
    iteration: Array  # int32
    samples: Array  # int32 environment steps taken so far (all environments)


def _where(cond: Array, on_true: Any, on_false: Any) -> Any:
    """tree_where with a (N,) condition broadcast over each leaf's trailing axes."""

    def pick(a, b):
        c = jnp.reshape(cond, cond.shape + (1,) * (jnp.ndim(a) - cond.ndim))
        return jnp.where(c, a, b)

    return jax.tree.map(pick, on_true, on_false)


def _reward_to_go_weights(gamma: float, c: int) -> np.ndarray:
    """W (c, c) with W[i, m] = gamma^(m - i) for m >= i, else 0: rewards-to-go = r @ W.T."""
    i, m = np.meshgrid(np.arange(c), np.arange(c), indexing="ij")
    return np.where(m >= i, np.power(gamma, np.maximum(m - i, 0)), 0.0).astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class HSD3Trainer(SingleRunTrainer):
    """The pure functions of a high-level training run (all jittable); built by `make_trainer`.

    Jitted versions (compiled once per trainer, shared by the driver and tests) are the
    `*_jit` cached properties.
    """

    config: HSD3TrainConfig
    env: envs_lib.RobotEnv
    skill: Skill
    agent: hsd3_lib.HSD3
    compiler_options: tuple[tuple[str, Any], ...] = ()  # XLA options for every compilation
    # The vmap axis over independent runs when `chunk` is vmapped (`downstream.MultiRun`), so
    # that the cached-reset refresh stays a real branch (`envs.maybe_refresh_initial_states`).
    run_axis: str | None = None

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

    def default_allowed(self) -> Array:
        """All goal spaces for HSD-3 and HSD-Bandit; the full one (the last) for SD."""
        n = self.agent.num_subsets
        if self.config.method == "sd":
            return jax.nn.one_hot(n - 1, n, dtype=jnp.float32)
        return jnp.ones((n,), jnp.float32)

    def init_from_envs(
        self,
        key: Array,
        env_states: envs_lib.State,
        allowed: Array | None = None,
        uniform: Array | None = None,
    ) -> HSD3TrainState:
        """The initial state around already reset environments (jittable, no physics).
        `allowed` (N,): the run's goal spaces (default `default_allowed`); `uniform`: F uniform
        in training (default: for HSD-Bandit). Both are data: one program serves every method."""
        cfg = self.config
        n, c = cfg.num_envs, self.interval
        storage = jnp.float32 if cfg.storage_dtype == "float32" else jnp.bfloat16
        k_agent, key = jax.random.split(key)
        allowed = self.default_allowed() if allowed is None else allowed
        return HSD3TrainState(
            agent=self.agent.init(k_agent, allowed, uniform),
            skill_params=jax.tree.map(jnp.asarray, self.skill.params),
            replay=replay.init(
                self.transition_example(), cfg.buffer_size, storage, keep_float32=("discount",)
            ),
            envs=env_states,
            option=self.empty_option(env_states),
            buffer=OptionBuffer(
                obs=jnp.zeros((n, c, self.obs_size), jnp.float32),
                reward=jnp.zeros((n, c), jnp.float32),
                t=jnp.zeros((n, c), jnp.int32),
            ),
            episode_return=jnp.zeros((n,), jnp.float32),
            bandit=BanditWindow.empty(),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            samples=jnp.zeros((), jnp.int32),
        )

    def run_axes(self, state: HSD3TrainState) -> HSD3TrainState:
        """vmap axes of a state over independent runs: all batched but the skill's parameters."""
        axes = jax.tree.map(lambda _: 0, state)
        return axes.replace(skill_params=None)

    def env_keys(self, key: Array) -> Array:
        return jax.random.split(jax.random.fold_in(key, 1), self.config.num_envs)

    def init(self, key: Array, allowed: Array | None = None) -> HSD3TrainState:
        """Pure init: reset the training environments, fresh agent, empty replay."""
        return self.init_from_envs(key, self.reset_envs(self.env_keys(key)), allowed)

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
        states, option, buf, rb, ep_ret, bandit, key, (policy_params, skill_params), warm = carry
        allowed, uniform = policy_params["allowed"], policy_params["uniform"]
        n = cfg.num_envs
        key, k_act, k_rand, k_ref = jax.random.split(key, 4)
        hl = hier.high_level_observation(states.obs)
        r_subset, r_goal = self.agent.random_action(k_rand, (n,), allowed)
        p_subset, p_goal = self.agent.act(
            policy_params["net"], hl, k_act, allowed=allowed, uniform=uniform
        )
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
        # Every finished episode, time limits included (reference 5.2's wording; the released
        # code skips timeouts, see the README's deviations).
        bandit = bandit.add(done, option.subset, ep_ret)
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
            nxt = envs_lib.maybe_refresh_initial_states(
                self.env, nxt, k_ref, t, cfg.refresh_period,
                envs_lib.refresh_count(cfg.num_envs), axis_name=self.run_axis,
            )  # fmt: skip
        params = (policy_params, skill_params)
        return (nxt, option, buf, rb, ep_ret, bandit, key, params, warm), stats

    # -- one iteration -------------------------------------------------------------------------

    def collect(self, ts: HSD3TrainState) -> tuple[HSD3TrainState, dict]:
        cfg = self.config
        warm = ts.samples < cfg.warmup_samples
        key, k_collect = jax.random.split(ts.key)
        policy = {
            "net": ts.agent.policy_params, "allowed": ts.agent.allowed,
            "uniform": ts.agent.uniform,
        }  # fmt: skip
        carry = (
            ts.envs, ts.option, ts.buffer, ts.replay, ts.episode_return, ts.bandit, k_collect,
            (policy, ts.skill_params), warm,
        )  # fmt: skip
        t0 = ts.iteration * cfg.steps_per_iter
        carry, stats = jax.lax.scan(self._env_step, carry, t0 + jnp.arange(cfg.steps_per_iter))
        envs, option, buf, rb, ep_ret, bandit, _, _, _ = carry
        ts = ts.replace(
            envs=envs, option=option, buffer=buf, replay=rb, episode_return=ep_ret,
            bandit=bandit, key=key, samples=ts.samples + cfg.samples_per_iter,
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

    def eval_allowed(self, ts: HSD3TrainState) -> Array:
        """The goal spaces the deterministic policy may pick: the run's, or where F was uniform
        in training (HSD-Bandit) the bandit's best arm alone."""
        best = ts.bandit.best_arm(ts.agent.allowed)
        best = jax.nn.one_hot(best, self.agent.num_subsets, dtype=jnp.float32)
        return jnp.where(ts.agent.uniform > 0, best, ts.agent.allowed)

    def greedy_policy(self, ts: HSD3TrainState):
        """The deterministic hierarchy: where an option ended, pi_f's most likely goal space
        among `eval_allowed` and pi_g's mean goal; then one deterministic skill step. It carries
        the current option."""
        policy_params, skill_params = ts.agent.policy_params, ts.skill_params
        allowed = self.eval_allowed(ts)

        def step(states, option, key):
            hl = hier.high_level_observation(states.obs)
            subset, goal = self.agent.act(policy_params, hl, key, True, allowed, uniform=0.0)
            nxt, option, _, end = self._control_step(skill_params, states, option, subset, goal)
            return nxt, option.replace(step=jnp.where(end, 0, option.step + 1))

        return self.empty_option, step

    def evaluate_from(self, ts: HSD3TrainState, states: envs_lib.State, key: Array) -> dict:
        """`SingleRunTrainer.evaluate_from` (per-episode `return`, `score`, `length`) and the
        goal space `subset` chosen first."""
        out = super().evaluate_from(ts, states, key)
        first, _ = self.agent.act(
            ts.agent.policy_params, hier.high_level_observation(states.obs), key, True,
            self.eval_allowed(ts), 0.0,
        )  # fmt: skip
        return {**out, "subset": first}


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
    evaluate_fn(state, key) -> {"return", "score", "length", "subset"}: (eval_episodes,) each,
        deterministic policies on the fixed evaluation seeds
    """
    trainer = make_trainer(config, skill)
    return trainer.init, trainer.chunk, trainer.evaluate


__all__ = [
    "EVAL_SEED",
    "FAST_COMPILE",
    "HSD3TrainConfig",
    "HSD3TrainState",
    "HSD3Trainer",
    "PRESET_NAMES",
    "OptionBuffer",
    "make_train",
    "make_trainer",
    "preset",
]
