"""A Switching Ensemble of SAC agents (appendix E.1.3, after Nachum et al. 2019): `members`
independent SAC agents (`hsdjax.agents.sac`), one state with a leading member axis.

The published agent (hsd3 `hucc/agents/sacse.py`) is one pair of bilinear D2RL networks fed a
one-hot member index; here every member has its own networks, optimizers and temperature, and
`jax.vmap` runs them side by side: the same function of (member, input), without the shared
bilinear weights.

Each member learns on its own batch: `update` takes `members * B` transitions (one uniform
replay draw) and gives member m the m-th block of B, as the published agent does ("we'll equally
feed samples to all models": one draw of batch_size * n_models, sliced per member). The same
batch for all would correlate the members' gradient noise and make them learn more alike; own
batches keep their updates as independent as separate agents on one replay.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from hsdjax.agents import sac as sac_lib

Array = jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class SwitchingEnsemble:
    """`members` copies of `sac`'s networks and optimizers; the state is a `sac.SACState` whose
    every leaf has a leading axis of `members`."""

    sac: sac_lib.SAC
    members: int

    def __post_init__(self) -> None:
        m = self.members
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"members must be a positive int, got {m!r}")

    def init(self, key: Array) -> sac_lib.SACState:
        """Member m: `sac.init(jax.random.split(key, members)[m])`."""
        return jax.vmap(self.sac.init)(jax.random.split(key, self.members))

    def member(self, tree: Any, m: int | Array) -> Any:
        """Member m's slice of a member-batched tree (its `SACState`, its actor parameters)."""
        return jax.tree.map(lambda x: x[m], tree)

    def act(
        self, actor_params: Any, obs: Array, member: Array, key: Array,
        deterministic: bool | Array = False,
    ) -> Array:  # fmt: skip
        """Actions (N, A) for observations (N, D): environment i acts with member `member[i]`'s
        policy (`sac.act`, a sample drawn with member m's key `split(key, members)[m]`, or tanh
        of its mean when `deterministic`). Every member evaluates every observation (the
        members' networks are small; gathering parameters per environment would copy them)."""
        keys = jax.random.split(key, self.members)
        all_actions = jax.vmap(lambda p, k: self.sac.act(p, obs, k, deterministic))(
            actor_params, keys
        )  # (M, N, A)
        return jnp.take_along_axis(all_actions, member[None, :, None], axis=0)[0]

    def update(
        self, state: sac_lib.SACState, batch: Any, key: Array
    ) -> tuple[sac_lib.SACState, dict[str, Array]]:
        """One SAC update of every member on its own block of `batch` (leading size
        `members * B`; member m: rows m*B .. (m+1)*B - 1) with key `split(key, members)[m]`.
        Metrics: averaged over the members."""
        m = self.members
        rows = jax.tree.leaves(batch)[0].shape[0]
        if rows % m:
            raise ValueError(f"a batch of {rows} rows does not split into {m} members' blocks")
        blocks = jax.tree.map(lambda x: x.reshape(m, rows // m, *x.shape[1:]), batch)
        state, metrics = jax.vmap(self.sac.update)(state, blocks, jax.random.split(key, m))
        return state, jax.tree.map(jnp.mean, metrics)


def make_switching_ensemble(
    obs_dim: int, action_dim: int, members: int, config: sac_lib.SACConfig | None = None
) -> SwitchingEnsemble:
    """`members` SAC agents with `sac.make_sac`'s default networks for `config`."""
    return SwitchingEnsemble(sac_lib.make_sac(obs_dim, action_dim, config), members)
