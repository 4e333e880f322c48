"""The off-policy core (hsdjax.train.offpolicy) on toy steps and updates, no physics:
`scan_updates` against a Python loop of the same updates with the same keys, and one chunk of
iterations against the warm-up schedule and the metric rules by hand."""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from hsdjax import replay
from hsdjax.train import offpolicy

CAPACITY = 32


def _buffer() -> replay.ReplayState:
    """CAPACITY transitions whose `row` field says which slot a sampled one came from."""
    data = {
        "row": jnp.arange(CAPACITY, dtype=jnp.int32),
        "x": jnp.linspace(-1.0, 1.0, CAPACITY, dtype=jnp.float32),
    }
    return replay.add(replay.init(jax.tree.map(lambda a: a[0], data), CAPACITY), data)


def _update(state, batch, key):
    """A stand-in for an agent's update: its state moves by the batch and the key."""
    noise = jax.random.normal(key, state["w"].shape)
    w = 0.9 * state["w"] + jnp.mean(batch["x"]) + 0.01 * noise
    return {"w": w}, {"loss": jnp.sum(w**2), "rows": jnp.sum(batch["row"])}


def test_scan_updates_is_the_loop_of_updates():
    buffer, state, key = _buffer(), {"w": jnp.ones(3)}, jax.random.PRNGKey(4)
    run = jax.jit(offpolicy.scan_updates, static_argnums=(0, 4, 5))
    out, metrics = run(_update, state, buffer, key, 5, 8)
    s, steps = state, []
    for k in jax.random.split(key, 5):
        k_sample, k_update = jax.random.split(k)
        s, m = _update(s, replay.sample(buffer, k_sample, 8), k_update)
        steps.append(m)
    # The same batches (row sums are exact), the same chain of states, the metrics' means.
    rows = np.mean([int(m["rows"]) for m in steps])
    assert float(metrics["rows"]) == rows and rows != np.mean(np.arange(CAPACITY)) * 8
    np.testing.assert_allclose(out["w"], s["w"], rtol=1e-6)
    np.testing.assert_allclose(metrics["loss"], np.mean([m["loss"] for m in steps]), rtol=1e-6)


def test_scan_updates_hands_out_several_keys():
    # update_keys=2: the sampling key and two update keys, split from each update's key at once.
    buffer, key = _buffer(), jax.random.PRNGKey(5)

    def update(state, batch, k1, k2):
        return (k1, k2), {"rows": jnp.sum(batch["row"])}

    zero = jnp.zeros((2,), jnp.uint32)
    keys, metrics = offpolicy.scan_updates(update, (zero, zero), buffer, key, 1, 4, update_keys=2)
    k_sample, k1, k2 = jax.random.split(jax.random.split(key, 1)[0], 3)
    np.testing.assert_array_equal(keys[0], k1)
    np.testing.assert_array_equal(keys[1], k2)
    assert int(metrics["rows"]) == int(jnp.sum(replay.sample(buffer, k_sample, 4)["row"]))
    with pytest.raises(ValueError, match="num_updates must be a positive int, got 0"):
        offpolicy.scan_updates(update, (zero, zero), buffer, key, 0, 4)


@struct.dataclass
class _Toy:
    agent: Any
    replay: replay.ReplayState
    key: jax.Array
    iteration: jax.Array
    samples: jax.Array
    warm_steps: jax.Array  # steps taken with random actions


N, STEPS, WARMUP = 2, 3, 9  # the learning starts after the second iteration's collection


def _step(ts, key, t, warm):
    key, k = jax.random.split(key)
    x = jax.random.uniform(k, (N,))
    transitions = {"row": jnp.full((N,), t, jnp.int32), "x": x}
    stats = {
        "reward_per_step": jnp.sum(x),
        "episodes": jnp.int32(1),
        "episode_return_mean": 2 * jnp.sum(x),
        "falls": jnp.int32(3),
    }
    return ts.replace(warm_steps=ts.warm_steps + warm), key, transitions, None, stats


def test_chunk_learns_after_the_warm_up_and_reduces_the_stats():
    config = offpolicy.OffPolicyConfig(
        num_envs=N, steps_per_iter=STEPS, updates_per_iter=2, batch_size=4,
        warmup_samples=WARMUP, buffer_size=CAPACITY,
    )  # fmt: skip
    example = {"row": jnp.int32(0), "x": jnp.float32(0)}
    ts = _Toy(
        agent={"w": jnp.zeros(3)}, replay=replay.init(example, CAPACITY),
        key=jax.random.PRNGKey(0), iteration=jnp.int32(0), samples=jnp.int32(0),
        warm_steps=jnp.int32(0),
    )  # fmt: skip
    length = 4
    out, metrics = jax.jit(offpolicy.chunk, static_argnums=(1, 2, 3, 4))(
        ts, length, config, _step, _update
    )
    assert int(out.iteration) == length and int(out.samples) == length * N * STEPS
    # Random actions while fewer than WARMUP samples were taken at an iteration's start (0, 6);
    # learning once WARMUP were collected (after iterations 2, 3, 4).
    assert int(out.warm_steps) == 2 * STEPS
    assert float(metrics["learn/iterations"]) == 3 and int(out.replay.size) == 24
    rows = np.asarray(out.replay.data["row"][:24])
    np.testing.assert_array_equal(rows, np.repeat(np.arange(length * STEPS), N))
    x = np.asarray(out.replay.data["x"][:24])
    np.testing.assert_allclose(metrics["train/reward_per_step"], x.mean(), rtol=1e-6)
    episodes = length * STEPS
    assert float(metrics["train/episodes"]) == episodes
    np.testing.assert_allclose(
        metrics["train/episode_return_mean"], 2 * x.sum() / episodes, rtol=1e-6
    )
    assert float(metrics["train/falls"]) == 3 * episodes
    # learn/* averages the iterations that learned (the skipped one's zeros left out).
    assert float(metrics["learn/loss"]) > 0
    assert set(metrics) == {
        "train/reward_per_step", "train/episodes", "train/episode_return_mean", "train/falls",
        "learn/iterations", "learn/loss", "learn/rows",
    }  # fmt: skip
