"""What the downstream trainers (HSD-3's, flat SAC's) share around their pure functions: the
fixed evaluation episodes of appendix E, and compiled helpers for using one run directly.

A subclass provides `config` (with `eval_episodes`, `chunk_iterations`), `reset_envs(keys)`,
`env_keys(key)`, `init_from_envs(key, env_states)`, `chunk(state, length)` and
`evaluate_from(state, eval_states, key)`; `hsdjax.train.downstream` vmaps the same functions over
many runs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from hsdjax.train.compiled import CompiledCalls

# Evaluation episode e of every evaluation, run and method starts from
# env.reset(jax.random.fold_in(PRNGKey(EVAL_SEED), e)).
EVAL_SEED = 20211206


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
