"""The learning signal on the CPU: a short pre-training of one Walker skill on the pitch goal space
reaches its evaluation goals clearly more often than the zero-action policy and than the
untrained policy it started from, so that a change that stops skills from learning fails.

Pitch, not height: the zero-action Walker collapses through most height goals (half of them
count as reached at horizon 16, four fifths at 72), while it reaches few pitch goals. Horizon 16
(0.4 s) keeps the zero-action rate low, the value horizon short (discount 1 - 1/16) and the
evaluation cheap. The untrained policy is a reference of its own: its random actions tip the
Walker through three to four times as many pitch goals as zero actions do, so beating zero
actions alone would let a skill that learns nothing pass.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp

from hsdjax import goal_spaces as gs
from hsdjax.train import make_pretrain, preset
from hsdjax.train.pretrain import Pretrainer, policy_input
from hsdjax.train.single_run import EVAL_SEED

SEED = 0
LEARNING_RATE = 1e-3  # Table 3's; the published 1e-4 defaults learn too slowly for this budget
ITERATIONS = 100  # one step of 64 environments and 16 updates each: 1360 after the warm-up


def _config(actor_lr: float = LEARNING_RATE, seed: int = SEED):
    pitch = gs.subset_names(gs.walker_goal_space()).index("pitch")
    return preset(
        "walker", "smoke",
        num_envs=64, steps_per_iter=1, updates_per_iter=16, batch_size=128,
        iterations=ITERATIONS, warmup_samples=1024, buffer_size=64 * ITERATIONS, hidden=32,
        actor_lr=actor_lr, critic_lr=LEARNING_RATE, alpha_lr=LEARNING_RATE,
        reach_lr=LEARNING_RATE, env_overrides=(("subsets", (pitch,)), ("horizon", 16)),
        chunk_iterations=ITERATIONS, eval_every=0, seed=seed,
    )  # fmt: skip


def _success(trainer: Pretrainer):
    """The episodes of `Pretrainer.evaluate`, on the one goal space trained (it runs all 31, at
    31 times the cost): the deterministic skill pursues each start state's goal until the goal
    ends (reached, the horizon or a fall); returns the fraction of goals reached."""
    env = trainer.eval_env

    def success(actor_params, states):
        def step(carry, _):
            states, active, reached = carry
            mean, _ = trainer.sac.actor.apply(actor_params, policy_input(states.obs))
            nxt = jax.vmap(env.step)(states, jnp.tanh(mean))
            reached = reached | (active & (nxt.info["reached"] > 0))
            return (nxt, active & (nxt.done == 0), reached), None

        n = states.done.shape[0]
        init = (states, jnp.ones(n, bool), jnp.zeros(n, bool))
        (_, _, reached), _ = jax.lax.scan(step, init, None, env.config.horizon)
        return jnp.mean(reached)

    return jax.jit(success)


def _zero_action(actor_params):
    # A mean head of zeros gives tanh(mean) = 0 exactly: the zero-action policy, run on the same
    # start states and goals through the same steps, so that only the actions differ.
    params = dict(actor_params["params"])
    params["mean"] = jax.tree.map(jnp.zeros_like, params["mean"])
    return {**actor_params, "params": params}


def _compile(trainer: Pretrainer):
    """The three programs, each compiled while the next one is traced: XLA compiles without
    the GIL, so a second core takes the compiles off the tracing's critical path."""
    key = jax.random.PRNGKey(0)
    with ThreadPoolExecutor(2) as pool:
        init = trainer.init_jit.lower(key)
        state = init.out_info
        futures = [pool.submit(init.compile)]
        state = jax.tree.map(
            lambda x, sharding: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
            state, trainer.shardings(state),
        )  # fmt: skip
        chunk = trainer.chunk_jit.lower(state, trainer.config.iterations)
        futures.append(pool.submit(chunk.compile))
        evaluate = _success(trainer).lower(state.sac.actor_params, state.envs)
        futures.append(pool.submit(evaluate.compile))
        return [f.result() for f in futures]


def train_and_evaluate(config, trainer: Pretrainer | None = None, programs=None):
    """Success rates on the 64 evaluation goals: trained, zero actions, untrained policy."""
    trainer = trainer or make_pretrain(config, devices=jax.devices()[:1])
    init, chunk, success = programs or _compile(trainer)
    # The evaluation's start states and goals: the seeded reset of a fresh state, so that no
    # reset of its own compiles.
    goals = init(jax.random.PRNGKey(EVAL_SEED)).envs
    state = init(jax.random.PRNGKey(config.seed))
    state = jax.device_put(state, trainer.shardings(state))  # as `pretrain`: chunk's layout
    initial = float(success(state.sac.actor_params, goals))
    state, _ = chunk(state)
    actor = state.sac.actor_params
    trained, zero = (float(success(p, goals)) for p in (actor, _zero_action(actor)))
    return (trained, zero, initial), (trainer, (init, chunk, success))


def test_pitch_skill_learns():
    (trained, zero, initial), _ = train_and_evaluate(_config())
    assert zero < 0.3, f"zero actions reach {zero:.2f} of the goals: no test of learning"
    assert trained > zero + 0.4, f"trained {trained:.2f} vs zero actions {zero:.2f}"
    assert trained > initial + 0.1, f"trained {trained:.2f} vs untrained {initial:.2f}"
