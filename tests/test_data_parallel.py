"""Data-parallel pre-training on two (forced) CPU devices, in a subprocess.

XLA_FLAGS=--xla_force_host_platform_device_count must be set before JAX starts, hence the
subprocess. The run splits environments, replay and mini-batches over the devices; gradients are
averaged, so the replicated networks must stay identical on both devices. (The one-device case of
the same code is the default on a CPU, run by tests/test_train_pretrain.py; compiling it again
here would cost a third of this test.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np
    from hsdjax.train.pretrain import make_pretrain, preset

    assert jax.device_count() == 2, jax.devices()
    config = preset("walker", "smoke", num_envs=4, batch_size=32, buffer_size=2048,
                    warmup_samples=16, updates_per_iter=2)
    trainer = make_pretrain(config, devices=jax.devices())
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))  # one program, not op by op
    ts = jax.device_put(ts, trainer.shardings(ts))
    ts, stats = jax.jit(trainer.chunk, static_argnums=1)(ts, 3)
    # A replicated output keeps one buffer per device: compare every device's copy.
    same = all(
        all(np.array_equal(np.asarray(sh.data), np.asarray(x.addressable_shards[0].data))
            for sh in x.addressable_shards)
        for x in jax.tree.leaves(ts.sac.actor_params)
    )
    out = {
        "copies": len(jax.tree.leaves(ts.sac.actor_params)[0].addressable_shards),
        "copies_identical": bool(same),
        "samples": int(ts.samples),
        "replay_sizes": np.asarray(ts.replay.size).tolist(),
        "env_rows": int(ts.envs.reward.shape[0]),
        "finite": bool(all(np.isfinite(np.asarray(v)).all() for v in stats.values())),
        "critic_loss": float(stats["learn/critic_loss"]),
        "goals_ended": float(stats["train/goals_ended"]),
        "sharding": str(ts.envs.reward.sharding.spec),
    }
    print("RESULT" + json.dumps(out))
    """
)


def test_two_devices_split_data_and_keep_networks_identical(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=900
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT")]
    assert proc.returncode == 0 and lines, proc.stderr[-4000:]
    r = json.loads(lines[-1][len("RESULT") :])
    assert r["copies"] == 2 and r["copies_identical"]
    assert r["finite"]
    assert r["samples"] == 3 * 4 * 4  # 3 iterations x 4 envs x 4 steps, counted globally
    assert r["env_rows"] == 4
    # Each device fills its own block of the buffer with its half of the environments.
    assert r["replay_sizes"] == [24, 24]
    assert "data" in r["sharding"]
    # Both halves step and learn: goals end, and the averaged critic loss is a positive number.
    assert r["goals_ended"] > 0 and r["critic_loss"] > 0
