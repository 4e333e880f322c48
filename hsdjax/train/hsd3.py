"""HSD-3 high-level training on a benchmark task (Algorithm 2, appendix D), and SD and
HSD-Bandit on the same machinery (`HSD3TrainConfig.method`); the functions of one run on the
off-policy core (`hsdjax.train.offpolicy`): this module is HSD-3's config, its environment step
(the hierarchy over a frozen skill) and its state. `hsdjax.train.downstream` vmaps them over
seeds (and SD*'s goal spaces) and is the driver (logging, evaluation, checkpoints).

One environment step: an environment whose option ended (every c steps, c = 5, or 1 on
PoleBalance; an episode end also ends it) first picks a new high-level action (F, g) from the
high-level observation concat[task S^+, S^p]: uniformly at random (`HSD3.random_action`) during
the warm-up, else sampled from pi_f, pi_g (`HSD3.act`). The action is back-projected to a fixed
absolute target (`agents.hierarchy`), and the frozen skill acts deterministically (tanh of its
mean) on concat[S^p, target - s^g, mask of F] for the option's steps.

High-level transitions (on-device replay, `hsdjax.replay`):
  dense_updates=True (default; the published "DynE-style dense updates"): every environment step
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
(argmax pi_f, tanh of pi_g's mean) and the deterministic skill, on the fixed seeds of every
method (`single_run.EVAL_SEED`). Per episode: `return`, the sum of rewards (fall penalty -1
included), `score`, `info["episode_score"]` at the episode's end (the published metric: task
reward without the fall penalty; a fall step scores 0), and `length`. The reported numbers are
their means.

Not implemented here: data parallelism over several devices, and the published code's
absolute-x input of the high level. SD and HSD-Bandit use HSD-3's presets (appendix E: identical
hyper-parameters); the published configs' own learning rates, environments and HSD-Bandit's
31,000 warm-up samples are not (the README's deviations list them). Presets:
`offpolicy.schedule`'s, with the published config's learning rates (the dataclass defaults;
Table 5's are 10x those).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hsdjax import envs as envs_lib
from hsdjax import replay, simhash
from hsdjax.agents import hierarchy as hier
from hsdjax.agents import hsd3 as hsd3_lib
from hsdjax.agents.skill import Skill
from hsdjax.train import offpolicy
from hsdjax.train.compiled import FAST_COMPILE
from hsdjax.train.config_checks import check_choice, with_overrides
from hsdjax.train.offpolicy import PRESET_NAMES
from hsdjax.train.single_run import EVAL_SEED, nan_to_zero

Array = jax.Array


DEFAULT_ACTION_INTERVAL = 5
TASK_ACTION_INTERVAL = {"pole_balance": 1}

# The high-level methods this trainer runs (SD* is a sweep of SD runs: `hsdjax.train.downstream`).
METHODS = ("hsd3", "sd", "hsd_bandit")

# HSD-Bandit's sliding window of finished episodes (published: window 500).
BANDIT_WINDOW = 500


def action_interval(task: str, override: int | None = None) -> int:
    """c, the control steps per high-level action on `task`: `override`, else the task's
    (PoleBalance 1) or the default 5."""
    if override is not None:
        return override
    return TASK_ACTION_INTERVAL.get(task, DEFAULT_ACTION_INTERVAL)


@dataclasses.dataclass(frozen=True)
class HSD3TrainConfig(offpolicy.OffPolicyConfig):
    """Everything that defines a high-level training run; `preset` gives the named ones."""

    method: str = "hsd3"
    """hsd3; sd (one goal space: pi_g and a critic, no pi_f); hsd_bandit (goal space uniform in
    training, the best arm of a sliding-window bandit over episode returns at evaluation). The
    goal spaces each run may use are given per run (`init(key, allowed)`)."""
    critic_input: str = "channels"
    """The critic's goal input: one channel per goal space (appendix E) or plain (the published
    HSD-Bandit's critic)."""
    action_interval: int | None = None
    """c, control steps per high-level action; None: 5, PoleBalance 1."""
    dense_updates: bool = True
    """Store every step of an option as a high-level transition (DynE-style), not only its start."""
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

    @property
    def interval(self) -> int:
        """c: control steps per high-level action."""
        return action_interval(self.task, self.action_interval)

    @property
    def transitions_per_step(self) -> int:
        """One step may end every environment's option of up to c stored steps."""
        return self.num_envs * self.interval

    def agent_config(self) -> hsd3_lib.HSD3Config:
        return hsd3_lib.HSD3Config(
            hidden=self.hidden, depth=self.depth, discount=self.discount, tau=self.tau,
            task_lr=self.task_lr, subgoal_lr=self.subgoal_lr, critic_lr=self.critic_lr,
            alpha_lr=self.alpha_lr, init_alpha_d=self.init_alpha_d,
            init_alpha_c=self.init_alpha_c,
            target_entropy_factor_d=self.target_entropy_factor_d,
            target_entropy_factor_c=self.target_entropy_factor_c,
            matmul_dtype=self.agent_matmul_dtype,
            task_choice="uniform" if self.method == "hsd_bandit" else "learned",
            critic_input=self.critic_input,
        )  # fmt: skip

    def validate(self) -> None:
        check_choice("method", self.method, METHODS)
        c = self.interval
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ValueError(
                f"action_interval={self.action_interval!r} must be None or an int >= 1"
            )
        if not isinstance(self.dense_updates, bool):
            raise ValueError(f"dense_updates={self.dense_updates!r} must be a bool")
        super().validate()  # HSD3Config checks critic_input, the learning rates, temperatures

    def to_json(self) -> dict:
        return {**super().to_json(), "interval": self.interval}


def preset(name: str, robot: str = "walker", task: str = "hurdles", **overrides) -> HSD3TrainConfig:
    """A named preset for `robot` on `task`, with field overrides (`method=` included);
    validated. SD and HSD-Bandit: the same (appendix E)."""
    fields = offpolicy.schedule(name, robot)
    if name == "smoke":
        fields["warmup_samples"] = 8  # the first iteration
    if robot != "walker":
        fields["task_lr"] = 1e-4  # the published Humanoid config
    config = HSD3TrainConfig(robot=robot, task=task, preset=name, **fields)
    return with_overrides(config, overrides)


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
    states_seen: simhash.StateCounter | None  # unique visited states (appendix F.3)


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


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class HSD3Trainer(offpolicy.OffPolicyTrainer):
    """The pure functions of a high-level training run (all jittable); built by `make_trainer`.

    Jitted versions (compiled once per trainer, shared by the driver and tests) are the
    `*_jit` cached properties.
    """

    config: HSD3TrainConfig
    skill: Skill
    agent: hsd3_lib.HSD3

    @property
    def goal_space(self):
        return self.env.spec.goal_space

    @property
    def interval(self) -> int:
        return self.config.interval

    # -- init ----------------------------------------------------------------------------------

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
        """One stored transition, less `offpolicy.DIAGNOSTICS` (added by `init_fields`);
        `step_reward` is a diagnostic too (the updates do not read it)."""
        f = jax.ShapeDtypeStruct
        obs, scalar, index = f((self.obs_size,), jnp.float32), f((), jnp.float32), f((), jnp.int32)
        goal = f((self.goal_space.dim,), jnp.float32)
        return {
            "obs": obs, "action_subset": index, "action_goal": goal, "reward": scalar,
            "discount": scalar, "terminal": scalar, "next_obs": obs, "time": index,
            "step_reward": scalar,
        }  # fmt: skip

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
        n, c = self.config.num_envs, self.interval
        k_agent, key = jax.random.split(key)
        allowed = self.default_allowed() if allowed is None else allowed
        agent = self.agent.init(k_agent, allowed, uniform)
        return HSD3TrainState(
            **self.init_fields(
                key, agent, self.transition_example(), env_states, keep_float32=("discount",)
            ),
            skill_params=jax.tree.map(jnp.asarray, self.skill.params),
            option=self.empty_option(env_states),
            buffer=OptionBuffer(
                obs=jnp.zeros((n, c, self.obs_size), jnp.float32),
                reward=jnp.zeros((n, c), jnp.float32),
                t=jnp.zeros((n, c), jnp.int32),
            ),
            bandit=BanditWindow.empty(),
        )

    def run_axes(self, state: HSD3TrainState) -> HSD3TrainState:
        """vmap axes of a state over independent runs: all batched but the skill's parameters."""
        axes = jax.tree.map(lambda _: 0, state)
        return axes.replace(skill_params=None)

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

    def step(self, ts: HSD3TrainState, key: Array, t: Array, warm: Array):
        """One control step of all training environments; stores finished options' transitions."""
        cfg, c = self.config, self.interval
        gamma = cfg.discount
        n, agent, buf = cfg.num_envs, ts.agent, ts.buffer
        key, k_act, k_rand, k_ref = jax.random.split(key, 4)
        hl = hier.high_level_observation(ts.envs.obs)
        r_subset, r_goal = self.agent.random_action(k_rand, (n,), agent.allowed)
        p_subset, p_goal = self.agent.act(
            agent.policy_params, hl, k_act, allowed=agent.allowed, uniform=agent.uniform
        )
        subset = jnp.where(warm, r_subset, p_subset)
        goal = jnp.where(warm, r_goal, p_goal)
        states = ts.envs
        nxt, option, new, end = self._control_step(ts.skill_params, states, ts.option, subset, goal)
        reward = nan_to_zero(nxt.reward).astype(jnp.float32)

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
        option = option.replace(step=jnp.where(end, 0, i + 1))

        # Every finished episode, time limits included (the published description; the released
        # code skips timeouts, see the README's deviations).
        bandit = ts.bandit.add(nxt.done > 0, option.subset, ts.episode_return + reward)
        episode_return, stats = offpolicy.episode_stats(nxt, reward, ts.episode_return)
        stats["options"] = jnp.sum(new)
        stats["transitions"] = jnp.sum(valid)
        ts = ts.replace(
            envs=self.refresh(nxt, k_ref, t), option=option, buffer=buf,
            episode_return=episode_return, bandit=bandit,
        )  # fmt: skip
        return ts, key, flat, valid.reshape(-1), stats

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
    env = offpolicy.task_env(config)
    check_skill(skill, env, config.robot)
    agent = hsd3_lib.make_hsd3(offpolicy.obs_size(env), env.spec.goal_space, config.agent_config())
    options = offpolicy.compiler_options_tuple(compiler_options)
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
