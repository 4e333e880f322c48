"""Training on the benchmark tasks, every method, many seeds in one compiled program.

    from hsdjax.train import downstream
    config = downstream.make_config("hsd3", robot="walker", task="hurdles", preset="paper",
                                    seeds=9, skill="runs/walker/skill")
    result = downstream.train(config, out_dir="runs/walker-hurdles-hsd3")

Methods (`METHODS`): "hsd3", "sd" (one goal space, the full one by default), "sd_star" (SD on
every goal space of `goal_spaces`, default all 31; `hsdjax report` picks the best per task and
lists the sweep), "hsd_bandit" (all run by `hsdjax.train.hsd3`'s trainer with the pre-trained
skill), "sac" (`hsdjax.train.flat_sac`, no skill) and "se" (the Switching Ensemble,
`hsdjax.train.switching_ensemble`, no skill).

R independent runs (`seeds`, times the swept goal spaces for "sd_star"), each with its own
parameters, replay, environments and keys, are one state with a leading axis R: `jax.vmap` of the
method's pure `init_from_envs`, `chunk` and `evaluate_from`, so a chunk of iterations of all runs
is one compiled call (the skill's parameters are shared, not copied per run). Run r of goal space
F uses seed `run.seed + r` (the same seeds for every F of a sweep).

Outputs in `out_dir`:
    config.json         the configuration and the R runs ({"seed", "goal_space"}), for `report`
    metrics.jsonl       one record per chunk: training metrics averaged over the runs
    evaluations.jsonl   per evaluation, per run: mean and per-episode return and score
                        (appendix E: 50 deterministic episodes on the same fixed seeds every time)
    checkpoints/        orbax checkpoints of the whole state (`--resume` continues from the last)
    final_evaluation.json   the last evaluation; `stopped_by_time_budget` if `time_budget_min` ended
                        the run before `run.iterations` (`--resume` continues it); `machine`:
                        the card, library versions and code commit it ran on
Non-finite parameters are never checkpointed or evaluated: after every chunk the driver checks
each run's parameters, and a run that diverged stops the job with an error naming its seed.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hsdjax import goal_spaces as gs
from hsdjax.agents.skill import Skill, load_skill, skill_digest, skill_directory
from hsdjax.robots import get_robot
from hsdjax.train import driver, flat_sac
from hsdjax.train import hsd3 as hsd3_train
from hsdjax.train import switching_ensemble as se_train
from hsdjax.train.compiled import CompiledCalls
from hsdjax.train.config_checks import (
    check_choice,
    check_ints,
    check_known_fields,
    check_seed,
    check_time_budget,
    overrides_from_json,
)

METHODS = ("hsd3", "sd", "sd_star", "hsd_bandit", "sac", "se")
SKILL_METHODS = ("hsd3", "sd", "sd_star", "hsd_bandit")
# The methods without a skill, by their trainer's module (`preset`, `make_trainer`) and config.
FLAT_METHODS = {"sac": flat_sac, "se": se_train}
FLAT_CONFIGS = {"sac": flat_sac.FlatSACConfig, "se": se_train.SwitchingEnsembleConfig}
EVAL_SEED = hsd3_train.EVAL_SEED
RUN_AXIS = "runs"  # the vmap axis of independent runs in `MultiRun.chunk`

RunConfig = hsd3_train.HSD3TrainConfig | flat_sac.FlatSACConfig  # SE's subclasses FlatSACConfig


def goal_space_names(robot: str) -> tuple[str, ...]:
    """The robot's goal-space names (`gs.subset_names`), in the order of masks and labels."""
    return gs.subset_names(get_robot(robot).goal_space)


@dataclasses.dataclass(frozen=True)
class DownstreamConfig:
    """A method, its per-run configuration (`run`), and how many runs of it to vmap."""

    method: str
    run: RunConfig
    seeds: int = 1
    # Goal-space names (`gs.subset_names`): SD's one space, SD*'s sweep, or the spaces HSD-3 /
    # HSD-Bandit may choose from. (): the method's default.
    goal_spaces: tuple[str, ...] = ()
    skill: str | None = None  # the exported skill's directory (skill methods only)
    checkpoint_every: int = 0  # iterations between checkpoints (0: only at the end)
    # Wall-clock minutes after which training stops at the end of a chunk, evaluated and
    # checkpointed as if it had reached `run.iterations` (0: no limit). Compilation counts.
    time_budget_min: float = 0.0

    @property
    def robot(self) -> str:
        return self.run.robot

    @property
    def task(self) -> str:
        return self.run.task

    def validate(self) -> None:
        check_choice("method", self.method, METHODS)
        check_ints(self, ("seeds",), 1)
        check_ints(self, ("checkpoint_every",), 0)
        check_time_budget(self)
        want = FLAT_CONFIGS.get(self.method, hsd3_train.HSD3TrainConfig)
        if type(self.run) is not want:
            raise ValueError(f"method {self.method!r} needs a {want.__name__}")
        self.run.validate()
        check_seed(self.run.seed, count=self.seeds)  # run r has seed + r
        if self.method in FLAT_METHODS:
            if self.goal_spaces:
                raise ValueError(f"method {self.method!r} has no goal spaces; drop goal_spaces")
            if self.skill is not None:  # silently ignoring it would hide a mistyped --method
                raise ValueError(
                    f"method {self.method!r} trains without skills; drop skill (--skills)"
                )
            return
        if self.skill is None:
            raise ValueError(f"method {self.method!r} needs a pre-trained skill (skill=DIR)")
        self.runs()  # checks the goal-space names

    def space_names(self) -> tuple[str, ...]:
        return goal_space_names(self.robot)

    def runs(self) -> list[dict]:
        """[{"seed", "goal_space"}] per run; goal_space None where the method's default."""
        seeds = [self.run.seed + i for i in range(self.seeds)]
        if self.method in FLAT_METHODS:
            return [{"seed": s, "goal_space": None} for s in seeds]
        names = self.space_names()
        unknown = [g for g in self.goal_spaces if g not in names]
        if unknown:
            raise ValueError(
                f"unknown goal space(s) {unknown} for the {self.robot}; valid: {list(names)}"
            )
        if len(set(self.goal_spaces)) != len(self.goal_spaces):
            raise ValueError(f"goal_spaces {list(self.goal_spaces)} has duplicates")
        if self.method == "sd":
            if len(self.goal_spaces) > 1:
                raise ValueError(f"SD trains one goal space, got {list(self.goal_spaces)}")
            space = self.goal_spaces[0] if self.goal_spaces else names[-1]
            return [{"seed": s, "goal_space": space} for s in seeds]
        if self.method == "sd_star":
            sweep = self.goal_spaces or names
            return [{"seed": s, "goal_space": g} for g in sweep for s in seeds]
        # In the goal spaces' own order, and None for all of them (the default), so that `report`
        # puts runs on the same goal spaces, however listed, in one row.
        chosen = [g for g in names if g in self.goal_spaces]
        label = "|".join(chosen) if 0 < len(chosen) < len(names) else None
        return [{"seed": s, "goal_space": label} for s in seeds]

    def allowed(self) -> np.ndarray:
        """(R, N) goal-space masks of the runs (skill methods)."""
        names = self.space_names()
        rows = []
        for spec in self.runs():
            chosen = names if spec["goal_space"] is None else spec["goal_space"].split("|")
            rows.append([float(n in chosen) for n in names])
        return np.asarray(rows, np.float32)

    @staticmethod
    def from_json(d: dict) -> DownstreamConfig:
        """The configuration `to_json` wrote (a run's config.json or checkpoint config)."""
        method = d.get("method")
        check_choice("method", method, METHODS)
        cls = FLAT_CONFIGS.get(method, hsd3_train.HSD3TrainConfig)
        run = dict(d["run"])
        run.pop("interval", None)  # HSD3TrainConfig.to_json adds c, derived from the fields
        run["env_overrides"] = overrides_from_json(run.get("env_overrides", {}))
        check_known_fields(cls, run, "run config")
        return DownstreamConfig(
            method=method, run=cls(**run), seeds=int(d["seeds"]),
            goal_spaces=tuple(d.get("goal_spaces", ())), skill=d.get("skill"),
            checkpoint_every=int(d.get("checkpoint_every", 0)),
            time_budget_min=float(d.get("time_budget_min", 0.0)),
        )  # fmt: skip

    def to_json(self) -> dict:
        return {
            "robot": self.robot, "task": self.task, "method": self.method,
            "seeds": self.seeds, "goal_spaces": list(self.goal_spaces), "skill": self.skill,
            "checkpoint_every": self.checkpoint_every, "time_budget_min": self.time_budget_min,
            "runs": self.runs(),
            "run": self.run.to_json(),
        }  # fmt: skip


def make_config(
    method: str,
    robot: str = "walker",
    task: str = "hurdles",
    preset: str = "paper",
    seeds: int = 1,
    goal_spaces: tuple[str, ...] | list[str] = (),
    skill: str | Path | None = None,
    checkpoint_every: int = 0,
    time_budget_min: float = 0.0,
    **overrides: Any,
) -> DownstreamConfig:
    """The method's named preset with per-run field overrides; validated. `skill`: the skill
    directory, or the pre-training run directory holding it in `skill/`."""
    check_choice("method", method, METHODS)
    if isinstance(goal_spaces, str):  # tuple() would take its letters for names
        raise ValueError(
            f"goal_spaces={goal_spaces!r} must be a tuple of goal-space names, e.g. "
            f"{tuple(g for g in goal_spaces.split(',') if g)!r}"
        )
    if method in FLAT_METHODS:
        run = FLAT_METHODS[method].preset(preset, robot, task, **overrides)
    else:
        inner = "sd" if method == "sd_star" else method
        run = hsd3_train.preset(preset, robot, task, method=inner, **overrides)
    config = DownstreamConfig(
        method=method, run=run, seeds=seeds, goal_spaces=tuple(goal_spaces),
        skill=None if skill is None else str(skill_directory(skill)),
        checkpoint_every=checkpoint_every,
        time_budget_min=time_budget_min,
    )  # fmt: skip
    config.validate()
    return config


# ------------------------------------------------------------------------------------------------
# R runs as one program


@dataclasses.dataclass(frozen=True, eq=False)
class MultiRun(CompiledCalls):
    """vmapped init / chunk / evaluation of a method's trainer over R runs (see module doc)."""

    config: DownstreamConfig
    trainer: Any  # hsd3_train.HSD3Trainer or flat_sac.FlatSACTrainer
    compiler_options: tuple[tuple[str, Any], ...] = ()

    @property
    def num_runs(self) -> int:
        return len(self.config.runs())

    def _init_one(self, key, env_states, per_run):
        if self.config.method in FLAT_METHODS:
            return self.trainer.init_from_envs(key, env_states)
        return self.trainer.init_from_envs(key, env_states, per_run["allowed"], per_run["uniform"])

    def _per_run(self) -> dict[str, jax.Array]:
        """Per run, as data (so HSD-3, SD and HSD-Bandit share one program): the goal-space mask
        and whether F is uniform in training (HSD-Bandit)."""
        r = self.num_runs
        if self.config.method in FLAT_METHODS:
            return {"allowed": jnp.zeros((r, 1)), "uniform": jnp.zeros((r,))}  # unused
        uniform = float(self.config.method == "hsd_bandit")
        return {"allowed": jnp.asarray(self.config.allowed()), "uniform": jnp.full((r,), uniform)}

    def keys(self) -> jax.Array:
        return jnp.stack([jax.random.PRNGKey(r["seed"]) for r in self.config.runs()])

    @functools.cached_property
    def axes(self) -> Any:
        """vmap axes of the batched state (the trainer's `run_axes` if it has one, else 0);
        computed once (it traces the environments' reset)."""
        one = jax.eval_shape(
            self._init_one, jax.random.PRNGKey(0),
            jax.eval_shape(self.trainer.reset_envs, self.trainer.env_keys(jax.random.PRNGKey(0))),
            jax.tree.map(lambda x: x[0], self._per_run()),
        )  # fmt: skip
        if hasattr(self.trainer, "run_axes"):
            return self.trainer.run_axes(one)
        return jax.tree.map(lambda _: 0, one)

    def init(self, keys: jax.Array, per_run: dict[str, jax.Array]) -> tuple[Any, Any]:
        """The R runs' initial state and the evaluation episodes' initial states (`eval_states`).
        Every environment of both is reset by one flat vmapped call: the program holds one copy
        of the reset physics, where a separate evaluation reset compiled another program."""
        runs, evals = self.reset_all(keys)
        return jax.vmap(self._init_one, out_axes=self.axes)(keys, runs, per_run), evals

    def reset_all(self, keys: jax.Array) -> tuple[Any, Any]:
        """(the R runs' training environments, the evaluation episodes' initial states), reset
        as `init` resets them (one flat batch: XLA may round a reset of another batch size
        differently in the last bits)."""
        trainer = self.trainer
        env_keys = jax.vmap(trainer.env_keys)(keys)  # (R, E, 2)
        r, e = env_keys.shape[:2]
        both = trainer.reset_envs(
            jnp.concatenate([env_keys.reshape(r * e, -1), trainer.eval_keys()])
        )
        runs = jax.tree.map(lambda x: x[: r * e].reshape(r, e, *x.shape[1:]), both)
        return runs, jax.tree.map(lambda x: x[r * e :], both)

    @functools.cached_property
    def _vmapped_trainer(self) -> Any:
        """The trainer as `chunk` vmaps it: told the runs' axis name (see its `run_axis`)."""
        return dataclasses.replace(self.trainer, run_axis=RUN_AXIS)

    def chunk(self, state: Any, length: int) -> tuple[Any, dict]:
        axes, trainer = self.axes, self._vmapped_trainer
        run = jax.vmap(lambda s: trainer.chunk(s, length), in_axes=(axes,), out_axes=(axes, 0),
                       axis_name=RUN_AXIS)  # fmt: skip
        return run(state)

    def evaluate(self, state: Any, eval_states: Any, key: jax.Array) -> dict:
        run = jax.vmap(self.trainer.evaluate_from, in_axes=(self.axes, None, None))
        return run(state, eval_states, key)

    def run_state(self, state: Any, r: int) -> Any:
        """Run r's state alone (unbatched), e.g. for the single-run trainer's functions."""
        return jax.tree.map(
            lambda axis, x: x if axis is None else x[r], self.axes, state,
            is_leaf=lambda x: x is None,
        )  # fmt: skip

    # -- compiled once per MultiRun (AOT, with the compiler options) ----------------------------

    def init_call(self) -> Any:
        """The R runs' initial state; every leaf its own buffer (the chunk donates it)."""
        state, evals = self._call("init", jax.jit(self.init), (self.keys(), self._per_run()))
        vars(self).setdefault("_eval_states", evals)  # `_eval_states` without a program of its own
        return self._call("copy", jax.jit(lambda s: jax.tree.map(jnp.copy, s)), (state,))

    @functools.cached_property
    def _chunk_jit(self):
        return jax.jit(self.chunk, static_argnums=1, donate_argnums=0)

    def chunk_call(self, state: Any, length: int) -> tuple[Any, dict]:
        return self._call("chunk", self._chunk_jit, (state,), (length,))

    @functools.cached_property
    def _eval_states(self) -> Any:
        """The evaluation episodes' initial states: those `init_call` reset, else reset as it
        does (a run restored without `init_call`, e.g. for playback)."""
        reset = jax.jit(lambda keys: self.reset_all(keys)[1])
        return self._call("reset_eval", reset, (self.keys(),))

    def eval_call(self, state: Any, key: jax.Array) -> dict[str, np.ndarray]:
        """Evaluation of every run on the fixed episodes, as host arrays (R, episodes)."""
        args = (state, self._eval_states, key)
        return jax.device_get(self._call("eval", jax.jit(self.evaluate), args))


def make_multirun(
    config: DownstreamConfig, skill: Skill | None = None, compiler_options: dict | None = None
) -> MultiRun:
    """The method's trainer (the skill loaded from `config.skill` unless given) and its R-run
    vmapped functions. `compiler_options`: XLA options (e.g. `hsd3.FAST_COMPILE`)."""
    config.validate()
    if config.method in FLAT_METHODS:
        trainer = FLAT_METHODS[config.method].make_trainer(config.run, compiler_options)
    else:
        skill = load_skill(config.skill) if skill is None else skill
        trainer = hsd3_train.make_trainer(config.run, skill, compiler_options)
    return MultiRun(config, trainer, tuple(sorted((compiler_options or {}).items())))


# ------------------------------------------------------------------------------------------------
# The driver


@dataclasses.dataclass
class RunView:
    """One run of a result, unbatched: its per-run config, state, trainer and last evaluation."""

    config: RunConfig
    state: Any
    trainer: Any
    evaluation: dict[str, np.ndarray] | None


@dataclasses.dataclass
class DownstreamResult:
    config: DownstreamConfig
    state: Any  # batched over the R runs
    evaluation: dict[str, np.ndarray] | None  # last evaluation, (R, episodes) per key
    # This call's evaluations and wall clock, compilation included (of a resumed run: since the
    # resume; evaluations.jsonl holds every evaluation of the run).
    evaluations: list[dict]
    out_dir: Path | None
    wall_clock_s: float
    multirun: MultiRun

    def run(self, r: int) -> RunView:
        """Run r alone (`config.runs()[r]`)."""
        ev = None if self.evaluation is None else {k: v[r] for k, v in self.evaluation.items()}
        mr = self.multirun
        return RunView(self.config.run, mr.run_state(self.state, r), mr.trainer, ev)


def evaluation_line(evaluation: dict, iteration: int, samples: int) -> dict:
    ret = np.asarray(evaluation["return"], np.float64)
    score = np.asarray(evaluation["score"], np.float64)
    line = {
        "iteration": iteration, "samples": samples,
        "return_mean": ret.mean(axis=1).tolist(), "score_mean": score.mean(axis=1).tolist(),
        "return": ret.tolist(), "score": score.tolist(),
        "length_mean": np.asarray(evaluation["length"], np.float64).mean(axis=1).tolist(),
    }  # fmt: skip
    if "subset" in evaluation:  # the goal space chosen first in each episode (skill methods)
        line["first_goal_space"] = np.asarray(evaluation["subset"]).tolist()
    return line


# The skill may have moved (e.g. a pipeline's --out): a resumed run's skill parameters are the
# checkpoint's, not reloaded from it.
RESUME_MAY_CHANGE = (
    "run.iterations", "time_budget_min", "checkpoint_every", "skill", "skill_digest"
)  # fmt: skip


def _run_name(index: int, run: dict) -> str:
    """'run 1 (seed 0, goal space x)' for one of `DownstreamConfig.runs()`."""
    space = f", goal space {run['goal_space']}" if run["goal_space"] else ""
    return f"run {index} (seed {run['seed']}{space})"


def train(config: DownstreamConfig, out_dir: str | Path | None = None, resume: bool = False,
          progress: bool = True, compiler_options: dict | None = None, skill: Skill | None = None,
          multirun: MultiRun | None = None) -> DownstreamResult:  # fmt: skip
    """Trains the R runs of `config` (see the module doc for the outputs in `out_dir`).

    `multirun`: the `result.multirun` of an earlier call with the same config, to reuse its
    compiled programs (e.g. resuming in the same process) instead of tracing them again.
    """
    if multirun is not None:  # the driver's own fields do not enter the compiled programs
        driver.check_reuse("multirun", multirun.config.to_json(), config.to_json(),
                           ("checkpoint_every", "time_budget_min"))  # fmt: skip
    # Which skill, for `report` (a path alone may move).
    digest = skill_digest(config.skill) if config.skill is not None else None
    config_json = config.to_json() | ({"skill_digest": digest} if digest is not None else {})

    def same_skill(saved: dict) -> None:
        # The skill may move, not change: the run goes on with the checkpoint's skill parameters,
        # so another skill's digest in config.json would misname what it was trained with.
        if None not in (digest, theirs := saved.get("skill_digest")) and digest != theirs:
            raise ValueError(f"--resume with another skill: {config.skill} (digest {digest}) "
                             f"is not the skill the checkpoint was trained with (digest "
                             f"{theirs})")  # fmt: skip

    out = Path(out_dir) if out_dir is not None else None
    evaluations: list[dict] = []
    build = lambda: _job(multirun or make_multirun(config, skill, compiler_options),  # noqa: E731
                         config_json, out, evaluations)  # fmt: skip
    runs = tuple(_run_name(i, run) for i, run in enumerate(config.runs()))
    plan = driver.Plan.of(config.run, checkpoint_every=config.checkpoint_every,
                          time_budget_min=config.time_budget_min, runs=runs)  # fmt: skip
    done = driver.drive(build, plan, config_json, out, resume=resume, progress=progress,
                        may_change=RESUME_MAY_CHANGE, check_saved=same_skill)  # fmt: skip
    return DownstreamResult(config, done.state, done.evaluation, evaluations, out,
                            done.wall_clock_s, done.programs)  # fmt: skip


def _job(mr: MultiRun, config_json: dict, out: Path | None, evaluations: list) -> driver.Job:
    """Task training in the driver's loop: the R runs' programs and their evaluation, each
    appended to `evaluations` (and evaluations.jsonl)."""

    def evaluate(state: Any, record: dict):
        key = jax.random.fold_in(jax.random.PRNGKey(EVAL_SEED), record["iteration"])
        evaluation = mr.eval_call(state, key)
        line = evaluation_line(evaluation, record["iteration"], record["samples"])
        evaluations.append(line)
        if out is not None:
            with open(out / "evaluations.jsonl", "a") as f:
                f.write(json.dumps(line) + "\n")
        return evaluation, {"eval/return_mean": float(np.mean(line["return_mean"])),
                            "eval/return_std_over_runs": float(np.std(line["return_mean"])),
                            "eval/score_mean": float(np.mean(line["score_mean"]))}  # fmt: skip

    return driver.Job(
        init=mr.init_call, chunk=mr.chunk_call, evaluate=evaluate,
        final=lambda _, __: {**config_json, **evaluations[-1], "eval_seed": EVAL_SEED},
        params=lambda state: state.agent, logs=("evaluations.jsonl",), programs=mr,
    )  # fmt: skip


__all__ = [
    "METHODS",
    "DownstreamConfig",
    "DownstreamResult",
    "MultiRun",
    "RunView",
    "evaluation_line",
    "make_config",
    "make_multirun",
    "train",
]
