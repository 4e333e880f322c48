"""The exported skill: what pre-training writes and high-level training loads.

`export_skill` writes, and `load_skill` reads back, a directory with:

    policy.msgpack   flax.serialization.to_bytes of the actor's params (float32, or bfloat16 for
                     a shipped skill: `write_skill`)
    skill.json       robot, training config, network shape, goal space (with its 31 subsets),
                     environment spec sizes and S^+ layout, environment config

Plain files and flax msgpack: using a skill needs no orbax and no training code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict

from hsdjax import goal_spaces as gs
from hsdjax.nets import LOG_STD_MAX, LOG_STD_MIN, TanhGaussianPolicy

SKILL_FORMAT = "hsdjax-skill"
SKILL_VERSION = 1
POLICY_FILE = "policy.msgpack"
SKILL_FILE = "skill.json"


def _dtype_name(dtype: Any) -> str:
    return "float32" if dtype is None else jnp.dtype(dtype).name


def goal_space_json(space: gs.GoalSpace) -> dict:
    names = list(space.names)
    delta = np.asarray(space.delta, bool)
    twist = np.asarray(space.twist, bool)
    return {
        "names": names,
        "low": np.asarray(space.low, np.float64).tolist(),
        "high": np.asarray(space.high, np.float64).tolist(),
        "delta": [n for n, d in zip(names, delta, strict=True) if d],
        "twist": [n for n, t in zip(names, twist, strict=True) if t],
        "primitives": [list(p) for p in space.primitives],
        "primitive_names": list(space.primitive_names),
        "subsets": [
            {"name": name, "features": list(features), "primitives": list(prims)}
            for name, features, prims in zip(
                gs.subset_names(space),
                gs.subset_features(space),
                gs.subset_primitives(space),
                strict=True,
            )
        ],
    }


def _goal_space_from_json(d: dict) -> gs.GoalSpace:
    return gs.make_goal_space(
        names=d["names"],
        low=d["low"],
        high=d["high"],
        primitives=d["primitives"],
        primitive_names=d["primitive_names"],
        delta=d["delta"],
        twist=d["twist"],
    )


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def export_skill(directory: str | Path, trainer: Any, actor_params: Any) -> Path:
    """Writes `policy.msgpack` and `skill.json` for the skill policy of `trainer` (a Pretrainer).

    Files are written to temporary names and renamed, so a reader never sees half a file;
    `skill.json` is written last.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    sac, env = trainer.sac, trainer.env
    spec = env.spec
    actor = sac.actor
    network = {
        "type": "TanhGaussianPolicy",
        "input": "concat(proprio, extra)",
        "output": "pre-tanh (mean, log_std); deterministic action tanh(mean)",
        "obs_size": int(sac.obs_dim),
        "action_size": int(sac.action_dim),
        "hidden": int(getattr(actor, "hidden", sac.config.hidden)),
        "depth": int(getattr(actor, "depth", sac.config.depth)),
        "matmul_dtype": _dtype_name(getattr(actor, "matmul_dtype", sac.config.matmul_dtype)),
        "log_std_min": float(getattr(actor, "log_std_min", LOG_STD_MIN)),
        "log_std_max": float(getattr(actor, "log_std_max", LOG_STD_MAX)),
    }
    if network["obs_size"] != spec.observation_size or network["action_size"] != spec.action_size:
        raise ValueError(f"network sizes {network} do not match the environment spec {spec}")
    skill = {
        "format": SKILL_FORMAT,
        "version": SKILL_VERSION,
        "robot": spec.robot,
        "train_config": trainer.config.to_json(),
        "network": network,
        "goal_space": goal_space_json(env.goal_space),
        "env_spec": {
            "robot": spec.robot,
            "task": spec.task,
            "proprio_size": int(spec.proprio_size),
            "extra_size": int(spec.extra_size),
            "goal_feature_size": int(spec.goal_feature_size),
            "action_size": int(spec.action_size),
            "observation_size": int(spec.observation_size),
            "action_low": float(spec.action_low),
            "action_high": float(spec.action_high),
            "episode_length": int(spec.episode_length),
            "control_dt": float(spec.control_dt),
            "extra_layout": [[name, int(size)] for name, size in spec.extra_layout],
        },
        "env_config": dataclasses.asdict(env.config),
        "files": {"params": POLICY_FILE},
    }
    _write_atomic(out / POLICY_FILE, flax.serialization.to_bytes(jax.device_get(actor_params)))
    _write_atomic(out / SKILL_FILE, json.dumps(skill, indent=1).encode())
    return out


def write_skill(directory: str | Path, skill: Skill, param_dtype: str = "float32") -> Path:
    """Writes a loaded `skill` to `directory` as `export_skill` does, its weights stored in
    `param_dtype` (float32, or bfloat16: half the bytes; they load as float32)."""
    if param_dtype not in ("float32", "bfloat16"):
        raise ValueError(f"param_dtype={param_dtype!r}; valid: float32, bfloat16")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    meta = {**skill.config, "network": {**skill.config["network"], "param_dtype": param_dtype}}
    store = jnp.dtype(param_dtype)
    weights = jax.tree.map(lambda x: np.asarray(jnp.asarray(x, store)), skill.params)
    _write_atomic(out / POLICY_FILE, flax.serialization.to_bytes(weights))
    _write_atomic(out / SKILL_FILE, json.dumps(meta, indent=1).encode())
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Skill:
    """A pre-trained skill policy: pi(a | concat(S^p, relative goal, goal-space mask))."""

    config: dict  # the whole skill.json
    params: Any
    goal_space: gs.GoalSpace
    policy: TanhGaussianPolicy

    @property
    def obs_size(self) -> int:
        return int(self.config["network"]["obs_size"])

    @property
    def action_size(self) -> int:
        return int(self.config["network"]["action_size"])

    def act(self, obs: jax.Array) -> jax.Array:
        """Deterministic action tanh(mean) in [-1, 1]; obs (..., obs_size). Jittable."""
        mean, _ = self.policy.apply(self.params, jnp.asarray(obs, jnp.float32))
        return jnp.tanh(mean)


def _check_goal_space(robot: str, space: gs.GoalSpace) -> None:
    make = getattr(gs, f"{robot}_goal_space", None)
    if make is None:
        return
    ref = make()
    same = (
        ref.names == space.names
        and ref.primitives == space.primitives
        and ref.primitive_names == space.primitive_names
        and np.allclose(ref.low, space.low)
        and np.allclose(ref.high, space.high)
        and np.array_equal(ref.delta, space.delta)
        and np.array_equal(ref.twist, space.twist)
    )
    if not same:
        raise ValueError(
            f"the skill's goal space differs from hsdjax.goal_spaces.{robot}_goal_space(): it was "
            f"trained with another definition ({goal_space_json(space)['names']} "
            f"low={np.asarray(space.low).tolist()} high={np.asarray(space.high).tolist()})"
        )


def skill_directory(path: str | Path) -> Path:
    """The skill directory of `path`: its `skill/` when `path` is a pre-training run directory
    (as `hsdjax pretrain --out` writes it), else `path` itself."""
    p = Path(path)
    return p / "skill" if (p / "skill" / SKILL_FILE).is_file() else p


def skill_digest(directory: str | Path) -> str:
    """A digest of the exported skill's files (sha256, 16 hex digits): what identifies a skill
    across copies and moves, e.g. for `report` to refuse pooling runs of different skills."""
    d = Path(directory)
    h = hashlib.sha256()
    for name in (SKILL_FILE, POLICY_FILE):
        h.update((d / name).read_bytes())
    return h.hexdigest()[:16]


def _read_skill_json(path: Path) -> dict:
    try:
        config = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(
            f"{path} is not valid JSON ({e}): expected the skill description that "
            "export_skill writes (a copy cut short? copy or export it again)"
        ) from None
    if not isinstance(config, dict):
        raise ValueError(f"{path} holds a {type(config).__name__}, not a skill description")
    return config


def load_skill(directory: str | Path) -> Skill:
    """Loads a skill written by `export_skill` from its directory or from the pre-training run
    directory holding it in `skill/`; ValueError naming the file if there is none or it is bad."""
    d = skill_directory(directory)
    skill_file, policy_file = d / SKILL_FILE, d / POLICY_FILE
    if not skill_file.is_file() or not policy_file.is_file():
        raise ValueError(
            f"no exported skill in {d}: expected {SKILL_FILE} and {POLICY_FILE} in it or in its "
            "skill/ (written by hsdjax.agents.skill.export_skill at the end of pre-training)"
        )
    config = _read_skill_json(skill_file)
    if config.get("format") != SKILL_FORMAT:
        raise ValueError(f"{skill_file} is not an hsdjax skill (format={config.get('format')!r})")
    if config.get("version") != SKILL_VERSION:
        raise ValueError(f"{skill_file}: unsupported skill version {config.get('version')!r}")
    try:
        return _skill_from_files(config, skill_file, policy_file)
    except (KeyError, TypeError, AttributeError) as e:  # a field missing or of the wrong type
        what = f"no field {e}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{skill_file} is not a complete skill description ({what})") from None


def _skill_from_files(config: dict, skill_file: Path, policy_file: Path) -> Skill:
    net = config["network"]
    goal_space = _goal_space_from_json(config["goal_space"])
    _check_goal_space(config["robot"], goal_space)
    if len(gs.subset_names(goal_space)) != len(config["goal_space"]["subsets"]) or any(
        s["name"] != name or tuple(s["features"]) != features
        for s, name, features in zip(
            config["goal_space"]["subsets"], gs.subset_names(goal_space),
            gs.subset_features(goal_space), strict=True,
        )
    ):  # fmt: skip
        raise ValueError(f"{skill_file}: the saved goal-space subsets do not match the definition")
    matmul = None if net["matmul_dtype"] == "float32" else jnp.dtype(net["matmul_dtype"])
    policy = TanhGaussianPolicy(
        action_dim=int(net["action_size"]),
        hidden=int(net["hidden"]),
        depth=int(net["depth"]),
        log_std_min=float(net["log_std_min"]),
        log_std_max=float(net["log_std_max"]),
        matmul_dtype=matmul,
    )
    shapes = jax.eval_shape(
        policy.init, jax.random.PRNGKey(0), jnp.zeros((1, int(net["obs_size"])), jnp.float32)
    )
    try:
        raw = flax.serialization.msgpack_restore(policy_file.read_bytes())
    except ValueError as e:  # msgpack's "Unpack failed: incomplete input" names no file
        raise ValueError(
            f"{policy_file} is not readable msgpack ({e}): expected the skill "
            "policy's parameters (a copy cut short? copy or export it again)"
        ) from None
    # A shipped skill may store its weights in bfloat16 (half the bytes); they compute in float32.
    stored = net.get("param_dtype", "float32")
    if stored not in ("float32", "bfloat16"):
        raise ValueError(f"{skill_file}: param_dtype={stored!r}; valid: float32, bfloat16")
    expected = {k: (tuple(v.shape), stored) for k, v in flatten_dict(shapes).items()}
    got = {
        k: (tuple(np.shape(v)), str(np.asarray(v).dtype))
        for k, v in (flatten_dict(raw) if isinstance(raw, dict) else {}).items()
    }
    if got != expected:
        raise ValueError(f"{policy_file} does not hold the parameters of the network {net}")
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), raw)
    return Skill(config=config, params=params, goal_space=goal_space, policy=policy)
