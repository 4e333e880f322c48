"""What the downstream trainers (HSD-3's, flat SAC's) share around their pure functions: the
fixed evaluation episodes of appendix E, the deterministic evaluation loop, and compiled helpers
for using one run directly.

A subclass (`offpolicy.OffPolicyTrainer`, which gives the rest) provides `config` (with
`eval_episodes`, `chunk_iterations`), `env`, `episode_length`, `reset_envs(keys)`,
`env_keys(key)`, `init_from_envs(key, env_states)`, `chunk(state, length)` and
`greedy_policy(state)` (its deterministic policy as a pure step function);
`hsdjax.train.downstream` vmaps the same functions over many runs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hsdjax.train.compiled import CompiledCalls

# Evaluation episode e of every evaluation, run and method starts from
# env.reset(jax.random.fold_in(PRNGKey(EVAL_SEED), e)).
EVAL_SEED = 20211206


def nan_to_zero(x: jax.Array) -> jax.Array:
    """A non-finite reward (a physics error) counts 0; the episode ends by its fall flag."""
    return jnp.where(jnp.isfinite(x), x, 0.0)


class SingleRunTrainer(CompiledCalls):
    # -- the fixed evaluation episodes -----------------------------------------------------------

    def eval_keys(self, num: int | None = None) -> jax.Array:
        """Reset keys of the evaluation episodes: episode e uses fold_in(PRNGKey(EVAL_SEED), e)."""
        num = self.config.eval_episodes if num is None else num
        base = jax.random.PRNGKey(EVAL_SEED)
        return jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.arange(num))

    def eval_initial_states(self):
        return self.reset_envs(self.eval_keys())

    def evaluate(self, state, key: jax.Array) -> dict:
        """Pure evaluation on the fixed seeds (resets included)."""
        return self.evaluate_from(state, self.eval_initial_states(), key)

    # -- the deterministic policy, evaluated and recorded ----------------------------------------

    def greedy_policy(self, state) -> tuple[Callable, Callable]:
        """(init(states) -> carry, step(states, carry, key) -> (next states, carry)): one
        deterministic control step of every environment of `states` by the run `state`, with
        whatever the policy carries between steps (HSD-3: the current option)."""
        raise NotImplementedError

    def evaluate_from(self, state, states, key: jax.Array) -> dict:
        """Deterministic episodes of the run `state` from `states` (one per environment), until
        each is done or `episode_length` steps: per-episode `return` (the sum of task rewards,
        a non-finite one counted 0), `score` (info["episode_score"] at the episode's end) and
        `length` (control steps). The loop stops as soon as every episode has ended."""
        init, step = self.greedy_policy(state)
        e = states.reset.shape[0]
        zeros = jnp.zeros((e,), jnp.float32)

        def cond(carry):
            t, _, _, active, *_ = carry
            return (t < self.episode_length) & jnp.any(active)

        def body(carry):
            t, states, policy, active, ret, score, length, key = carry
            key, k = jax.random.split(key)
            nxt, policy = step(states, policy, k)
            ret = ret + jnp.where(active, nan_to_zero(nxt.reward), 0.0)
            ended = active & (nxt.done > 0)
            score = jnp.where(ended, nxt.info["episode_score"], score)
            length = length + active.astype(jnp.int32)
            return t + 1, nxt, policy, active & ~ended, ret, score, length, key

        init = (
            jnp.zeros((), jnp.int32), states, init(states), jnp.ones((e,), bool), zeros, zeros,
            jnp.zeros((e,), jnp.int32), key,
        )  # fmt: skip
        _, _, _, _, ret, score, length, _ = jax.lax.while_loop(cond, body, init)
        return {"return": ret, "score": score, "length": length}

    def record_evaluation(
        self, state, states, key: jax.Array, episode: jax.Array, steps: int, record: Callable
    ) -> dict[str, Any]:
        """The evaluation of `evaluate_from`, step for step (the same batch, keys and policy
        steps; compiled on its own, so XLA may round differently in the last bits), for `steps`
        control steps without stopping. Of environment `episode` it keeps `record(its State)`
        at the start and after every step (`record`, leading axis steps + 1), and per step its
        `reward` (a non-finite one counted 0, as in `evaluate_from`), `done`, `score` and
        `carry` (the policy's carry after the step; HSD-3: the option that step executed). Its
        episode is the steps up to the first done; later steps belong to the next one (the
        environment resets itself)."""
        init, step = self.greedy_policy(state)
        pick = lambda s: jax.tree.map(lambda x: x[episode], s)  # noqa: E731

        def body(carry, _):
            states, policy, key = carry
            key, k = jax.random.split(key)
            nxt, policy = step(states, policy, k)
            one = pick(nxt)
            reward = nan_to_zero(one.reward)
            out = (record(one), reward, one.done, one.info["episode_score"], pick(policy))
            return (nxt, policy, key), out

        carry = (states, init(states), key)
        _, (recorded, reward, done, score, kept) = jax.lax.scan(body, carry, None, length=steps)
        first = jax.tree.map(lambda x: x[None], record(pick(states)))
        recorded = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, recorded)
        return {"record": recorded, "reward": reward, "done": done, "score": score, "carry": kept}

    # -- compiled, cached (one compilation per trainer and argument shapes) ----------------------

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

    def reset_call(self, keys: jax.Array):
        return self._call("reset", self.reset_jit, (keys,))

    @functools.cached_property
    def eval_states(self):
        """The evaluation episodes' initial states, computed once (with `reset_call`, so a run
        whose num_envs equals eval_episodes compiles the reset once)."""
        return self.reset_call(self.eval_keys())

    def init_state(self, key: jax.Array):
        """`init` through the compiled pieces; every leaf its own buffer (donation)."""
        states = self.reset_call(self.env_keys(key))
        ts = self._call("init", self.init_from_envs_jit, (key, states))
        ts = jax.tree.map(jnp.copy, ts)
        return jax.device_put(ts, jax.devices()[0])

    def chunk_call(self, state, length: int | None = None):
        """`chunk(state, length)` compiled (the state is donated)."""
        length = self.config.chunk_iterations if length is None else length
        return self._call("chunk", self.chunk_jit, (state,), (length,))

    def run_evaluation(self, state, key: jax.Array | None = None) -> dict[str, np.ndarray]:
        """Evaluation on the fixed seeds (compiled once per trainer and argument structure), as
        host numpy arrays; `state` as `evaluate_from` takes it."""
        key = jax.random.PRNGKey(EVAL_SEED) if key is None else key
        args = (state, self.eval_states, key)
        return jax.device_get(self._call("eval", self.evaluate_from_jit, args))
