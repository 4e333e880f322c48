"""The Switching Ensemble baseline (SE, appendix E.1.3) on a benchmark task, one seed.

`members` (5) SAC agents in the flat SAC baseline's configuration (`hsdjax.train.flat_sac`: the
same observation, action space, reward, networks and learning rates) gather experience into one
shared replay, on the off-policy core (`hsdjax.train.offpolicy`). The agents are
`hsdjax.agents.switching_ensemble`: separate networks vmapped over a leading member axis (the
published agent feeds a one-hot member index to bilinear networks instead), each updated on its
own batch of `batch_size` transitions (the core draws `members * batch_size` per update).

Switching. Every environment acts with one member, its index in the state (`member`, (N,)). After
control step t the member of environment i is redrawn uniformly from the `members` where
`(t + 1) % interval == 0` or i's episode ended (`switch`): each member acts for `interval` steps
of the global step count (c: 5, PoleBalance 1, the high-level action frequency of the
hierarchical methods, as `hsd3`'s `interval`), and a new episode starts with a fresh draw. The
initial members are drawn uniformly too (step 0 is a switch). The published agent switches where
the episode's own step count is a multiple of c; with the global count a switch also comes at an
episode's start, and the c-step blocks of later episodes are those of the global count.

Every transition is flat SAC's (`flat_sac` module docstring) plus the diagnostic `member` (who
acted). Warm-up actions are uniform, as flat SAC's.

Evaluation (appendix E: "a single policy throughout the entire episode"): member `eval_member`
(0, as published) acts deterministically in every evaluation episode; the greedy policy's carry
is that member's index per environment.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from hsdjax import envs as envs_lib
from hsdjax.agents import hierarchy as hier
from hsdjax.agents import sac as sac_lib
from hsdjax.agents import switching_ensemble as se_lib
from hsdjax.train import flat_sac, offpolicy
from hsdjax.train.config_checks import with_overrides
from hsdjax.train.hsd3 import action_interval
from hsdjax.train.offpolicy import PRESET_NAMES
from hsdjax.train.single_run import EVAL_SEED

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SwitchingEnsembleConfig(flat_sac.FlatSACConfig):
    """Flat SAC's configuration (per member) and the ensemble's; `preset` gives the named ones."""

    members: int = 5
    """SAC agents in the ensemble (appendix E.1.3: 5)."""
    action_interval: int | None = None
    """Control steps between member switches; None: 5, PoleBalance 1 (as HSD-3's c)."""
    eval_member: int = 0
    """The member that acts in every evaluation episode (published: 0)."""

    @property
    def interval(self) -> int:
        """Control steps between member switches."""
        return action_interval(self.task, self.action_interval)

    def validate(self) -> None:
        m, c, e = self.members, self.interval, self.eval_member
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"members={m!r} must be an int >= 1")
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ValueError(
                f"action_interval={self.action_interval!r} must be None or an int >= 1"
            )
        if isinstance(e, bool) or not isinstance(e, int) or not 0 <= e < m:
            raise ValueError(f"eval_member={e!r} must be an int in [0, members={m})")
        super().validate()

    def to_json(self) -> dict:
        return {**super().to_json(), "interval": self.interval}


def preset(
    name: str, robot: str = "walker", task: str = "hurdles", **overrides
) -> SwitchingEnsembleConfig:
    """A named preset for `robot` on `task` (flat SAC's: `flat_sac.preset`), with field
    overrides; validated."""
    base = flat_sac.preset(name, robot, task)
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    return with_overrides(SwitchingEnsembleConfig(**fields), overrides)


@struct.dataclass(kw_only=True)
class SwitchingEnsembleTrainState(flat_sac.FlatSACTrainState):
    """Flat SAC's train state (`agent` batched over the members) and who acts next."""

    member: Array  # (N,) int32: the member that acts at each environment's next step


def switch(member: Array, key: Array, t: Array, done: Array, interval: int, members: int) -> Array:
    """The members after control step `t`: environment i's is redrawn uniformly
    (`jax.random.randint(key, (N,), 0, members)[i]`) where `(t + 1) % interval == 0` or
    `done[i]`, else kept."""
    fresh = jax.random.randint(key, member.shape, 0, members, dtype=jnp.int32)
    redraw = ((t + 1) % interval == 0) | (done > 0)
    return jnp.where(redraw, fresh, member)


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class SwitchingEnsembleTrainer(flat_sac.FlatSACTrainer):
    """The pure functions of an SE run (all jittable, vmappable over runs); built by
    `make_trainer`. Flat SAC's trainer with the ensemble's step, init and evaluation policy."""

    config: SwitchingEnsembleConfig
    agent: se_lib.SwitchingEnsemble

    @property
    def interval(self) -> int:
        return self.config.interval

    def transition_example(self) -> dict:
        """Flat SAC's transition and `member` (diagnostic: who acted)."""
        member = jax.ShapeDtypeStruct((), jnp.int32)
        return {**super().transition_example(), "member": member}

    def init_from_envs(self, key: Array, env_states: envs_lib.State) -> SwitchingEnsembleTrainState:
        """The initial state around already reset environments: fresh members, uniform
        initial member per environment (jittable, no physics)."""
        k_agent, k_member, key = jax.random.split(key, 3)
        agent = self.agent.init(k_agent)
        shape = (self.config.num_envs,)
        member = jax.random.randint(k_member, shape, 0, self.agent.members, dtype=jnp.int32)
        fields = self.init_fields(key, agent, self.transition_example(), env_states)
        return SwitchingEnsembleTrainState(**fields, member=member)

    def policy_action(self, ts: SwitchingEnsembleTrainState, obs: Array, key: Array) -> Array:
        """Each environment acts with its member's policy."""
        return self.agent.act(ts.agent.actor_params, obs, ts.member, key)

    def transition_extras(self, ts: SwitchingEnsembleTrainState) -> dict:
        return {"member": ts.member}

    def after_step(self, ts, nxt: envs_lib.State, t: Array, key: Array):
        """The members switch after the step (`switch`)."""
        member = switch(ts.member, key, t, nxt.done, self.interval, self.agent.members)
        return ts.replace(member=member)

    def chunk(self, ts: SwitchingEnsembleTrainState, length: int | None = None):
        """`offpolicy.chunk` drawing `members * batch_size` transitions per update (each
        member's own `batch_size`, `SwitchingEnsemble.update`)."""
        cfg = self.config
        length = cfg.chunk_iterations if length is None else length
        drawn = dataclasses.replace(cfg, batch_size=cfg.batch_size * self.agent.members)
        return offpolicy.chunk(ts, length, drawn, self.step, self.agent.update)

    def greedy_policy(self, state):
        """Member `eval_member`'s deterministic actions (tanh of its policy mean) in every
        environment; the carry is the acting member per environment (constant). `state` is a
        `SwitchingEnsembleTrainState` or the ensemble's actor parameters."""
        is_state = isinstance(state, SwitchingEnsembleTrainState)
        params = state.agent.actor_params if is_state else state
        eval_member = self.config.eval_member

        def init(states):
            return jnp.full(states.reset.shape[:1], eval_member, jnp.int32)

        def step(states, member, key):
            obs = hier.high_level_observation(states.obs)
            action = self.agent.act(params, obs, member, key, deterministic=True)
            return jax.vmap(self.env.step)(states, action), member

        return init, step


def make_trainer(
    config: SwitchingEnsembleConfig, compiler_options: dict | None = None
) -> SwitchingEnsembleTrainer:
    """The run's pure functions; `compiler_options` as `flat_sac.make_trainer` takes them."""
    env = offpolicy.task_env(config)
    sac = sac_lib.make_sac(offpolicy.obs_size(env), env.spec.action_size, config.agent_config())
    agent = se_lib.SwitchingEnsemble(sac, config.members)
    options = offpolicy.compiler_options_tuple(compiler_options)
    return SwitchingEnsembleTrainer(config=config, env=env, agent=agent, compiler_options=options)


__all__ = [
    "EVAL_SEED",
    "PRESET_NAMES",
    "SwitchingEnsembleConfig",
    "SwitchingEnsembleTrainState",
    "SwitchingEnsembleTrainer",
    "make_trainer",
    "preset",
    "switch",
]
