"""Playing back trained runs from their directories: a task run's deterministic policy on its
fixed evaluation episodes, and a pre-trained skill reaching the pre-training environment's goals,
recorded for rendering (`hsdjax render --run DIR`).

    from hsdjax import render
    from hsdjax.train import playback

    run = playback.load_run("runs/hurdles-hsd3")     # config and state of the last checkpoint
    ep = playback.record_episode(run, run_index=0, episode=3)
    ep.episode_return, ep.score, ep.length           # as evaluations.jsonl has them
    render.save(render.render_frames(run.env, ep.trajectory), "hurdles.mp4", fps=ep.fps)

An evaluation episode is replayed as the evaluation ran it: all `eval_episodes` environments
from the fixed initial states (appendix E), the evaluation key of the checkpoint's iteration and
the same policy step (`SingleRunTrainer.record_evaluation`), so the recorded episode is the one
the run's evaluation at that iteration scored. (It is compiled as a program of its own, which XLA
may round differently in the last bits; a long, chaotic episode could drift from the evaluated
one. In the tests every recorded episode has the evaluation's return, score and length.) Loading
reads the checkpoint without its replay buffer, which playback does not use (the loaded state
holds an empty buffer of the smallest valid size instead).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hsdjax import envs as envs_lib
from hsdjax import goal_spaces as gs
from hsdjax.agents.skill import Skill, skill_directory
from hsdjax.train import downstream
from hsdjax.train.checkpoint import Checkpointer, has_checkpoint, supports_partial_restore
from hsdjax.train.config_checks import overrides_from_json
from hsdjax.train.pretrain import policy_input
from hsdjax.train.single_run import EVAL_SEED


@dataclasses.dataclass
class LoadedRun:
    """A task run (`hsdjax train`) restored from its latest checkpoint."""

    run_dir: Path
    config: downstream.DownstreamConfig
    multirun: downstream.MultiRun
    state: Any  # batched over the runs, as `downstream.train` keeps it
    iteration: int  # the checkpoint's

    @property
    def env(self) -> envs_lib.RobotEnv:
        return self.multirun.trainer.env

    @property
    def runs(self) -> list[dict]:
        """[{"seed", "goal_space"}] of the runs (`--seeds`, SD*'s sweep)."""
        return self.config.runs()


@dataclasses.dataclass
class Episode:
    """One recorded episode: `trajectory` holds length + 1 states, the initial one first. An
    episode that ended shows its last state twice: the state its last step reached (a fall, the
    time limit) is not kept, as the environment resets within that step."""

    trajectory: Any  # render.Trajectory
    rewards: np.ndarray  # (length,) task rewards
    episode_return: float
    score: float  # info["episode_score"] at the end (obstacles cleared, goals reached, ...)
    length: int  # control steps
    ended: bool  # False: still running after the steps recorded
    fps: float  # frames per second of real time (1 / control_dt)
    # Per step, what the policy pursued: HSD-3's goal-space name (pi_f's choice), "" for SAC.
    goal_spaces: list[str]
    description: str


def load_run(
    run_dir: str | Path, skill: str | Path | None = None, compiler_options: dict | None = None
) -> LoadedRun:
    """The task run in `run_dir` as its latest complete checkpoint saved it (configuration
    included). `skill`: the skill directory where the one named in the run's config moved (the
    checkpoint holds the skill's parameters; the directory gives its network)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"no run directory {run_dir}")
    if not has_checkpoint(run_dir):
        raise ValueError(
            f"no checkpoint in {run_dir / 'checkpoints'}: a task run saves one at its end (or "
            "every --checkpoint-every iterations); a pre-training run is played back by "
            "`record_skill` (hsdjax render --run finds out which)"
        )
    with Checkpointer(run_dir / "checkpoints") as ckpt:
        saved = ckpt.saved_config()
        if "method" not in saved:
            raise ValueError(
                f"{run_dir} holds a pre-training run, not a task run: its skill (skill/, "
                "exported at the end of the run) is played by `record_skill`"
            )
        config = downstream.DownstreamConfig.from_json(saved)
        if skill is not None:
            config = dataclasses.replace(config, skill=str(skill_directory(skill)))
        if config.skill is not None and not Path(config.skill).is_dir():
            raise ValueError(
                f"the run's skill directory {config.skill} does not exist (moved?): pass the "
                "skill's directory (--skills)"
            )
        config.validate()
        play_config, skip = config, None
        if supports_partial_restore():
            # Playback never reads the replay (the run's largest part, 0.56 GB per Walker run
            # of the paper preset): its programs run with the smallest valid buffer instead,
            # and the checkpoint's buffer is not read.
            run = config.run
            small = max(run.batch_size, run.num_envs * getattr(run, "interval", 1))
            play_run = dataclasses.replace(run, buffer_size=small)
            play_config, skip = dataclasses.replace(config, run=play_run), _is_replay
        mr = downstream.make_multirun(play_config, compiler_options=compiler_options)
        template = jax.eval_shape(lambda: mr.init(mr.keys(), mr._per_run())[0])
        state = ckpt.restore(template, skip=skip)
        iteration = int(ckpt.restored_step)
    return LoadedRun(run_dir, config, mr, state, iteration)


def _is_replay(leaf_name: str) -> bool:
    return leaf_name.split("__")[0] == "replay"


def _check_index(name: str, value: int, count: int, what: str) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | np.integer)
        or not (0 <= value < count)
    ):
        raise ValueError(f"{name}={value!r} must be one of 0..{count - 1} ({count} {what})")


def record_episode(run: LoadedRun, run_index: int = 0, episode: int = 0) -> Episode:
    """Evaluation episode `episode` of run `run_index` (`run.runs` lists them), replayed with the
    run's deterministic policy until it ends (at most the episode length), with the key of an
    evaluation at the checkpoint's iteration (the run's last evaluation when it checkpointed
    at its end, the default)."""
    from hsdjax import render

    mr, trainer = run.multirun, run.multirun.trainer
    _check_index("run_index", run_index, mr.num_runs, f"runs in {run.run_dir}")
    _check_index("episode", episode, trainer.config.eval_episodes, "evaluation episodes")
    state = mr.run_state(run.state, run_index)
    key = jax.random.fold_in(jax.random.PRNGKey(EVAL_SEED), run.iteration)
    steps = trainer.episode_length
    record = functools.partial(render.record, trainer.env)
    jitted = jax.jit(functools.partial(trainer.record_evaluation, steps=steps, record=record))
    args = (state, mr._eval_states, key, jnp.int32(episode))
    out = jax.device_get(trainer._call(f"record_evaluation_{steps}", jitted, args))
    done = np.asarray(out["done"]) > 0
    ended = bool(done.any())
    length = int(np.argmax(done)) + 1 if ended else steps
    trajectory = out["record"]
    if ended:  # the last step's State holds the reset it led to: show the one before again
        trajectory = jax.tree.map(
            lambda x: np.concatenate([x[:length], x[length - 1 : length]]), trajectory
        )
    rewards = np.asarray(out["reward"][:length], np.float64)
    names = gs.subset_names(trainer.env.spec.goal_space)
    carry = out["carry"]  # HSD-3's options; flat SAC carries nothing
    subsets = np.asarray(carry.subset[:length]) if hasattr(carry, "subset") else None
    chosen = [""] * length if subsets is None else [names[int(i)] for i in subsets]
    spec = run.runs[run_index]
    who = f"seed {spec['seed']}" + (f", goal space {spec['goal_space']}"
                                    if spec["goal_space"] else "")  # fmt: skip
    return Episode(
        trajectory=jax.tree.map(lambda x: x[: length + 1], trajectory),
        rewards=rewards,
        episode_return=float(rewards.sum()),
        score=float(out["score"][length - 1]),
        length=length,
        ended=ended,
        fps=1.0 / trainer.env.spec.control_dt,
        goal_spaces=chosen,
        description=(f"{run.config.method} {run.config.robot} {run.config.task}, run {run_index} "
                     f"({who}), evaluation episode {episode}, iteration {run.iteration}"),
    )  # fmt: skip


def record_skill(skill: Skill, steps: int, seed: int = 0) -> tuple[envs_lib.RobotEnv, Episode]:
    """The skill's deterministic policy for `steps` control steps in the pre-training
    environment it was trained in (its robot and environment config), pursuing the goals that
    environment draws (seed `seed`): a new goal space and goal whenever a goal is reached, its
    horizon passes or the robot falls (which also resets it). Returns the environment and the
    steps as an Episode: `rewards` are the pre-training rewards, `score` the goals reached, and
    `goal_spaces` the goal space pursued at each step."""
    from hsdjax import render

    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"steps={steps!r} must be a positive integer")
    robot = skill.config["robot"]
    env_config = dict(overrides_from_json(skill.config.get("env_config", {})))
    env = envs_lib.make(robot, "pretrain", **env_config)
    traj, (reward, reached, space) = render.rollout(
        env, jax.random.PRNGKey(seed), steps, lambda obs, _: skill.act(policy_input(obs)),
        keep=lambda s: (s.reward, s.info["reached"], s.info["goal_space"]),
    )  # fmt: skip
    names = gs.subset_names(env.spec.goal_space)
    rewards = np.asarray(reward, np.float64)
    return env, Episode(
        trajectory=traj, rewards=rewards, episode_return=float(rewards.sum()),
        score=float(np.sum(reached)), length=int(steps), ended=False,
        fps=1.0 / env.spec.control_dt, goal_spaces=[names[int(i)] for i in space],
        description=f"{robot} skill in pre-training (seed {seed}): {int(np.sum(reached))} goals "
                    f"reached in {steps} steps",
    )  # fmt: skip


def captions(episode: Episode) -> list[str]:
    """One line per frame of `episode.trajectory`: the step, the return so far and, where the
    policy pursues one, the goal space of the step that led to the frame."""
    ret = np.concatenate([[0.0], np.cumsum(episode.rewards)])
    lines = []
    for t in range(len(ret)):
        space = episode.goal_spaces[max(t - 1, 0)] if episode.goal_spaces else ""
        lines.append(f"step {t}  return {ret[t]:.3g}" + (f"  goal space {space}" if space else ""))
    if episode.ended:
        lines[-1] += "  (episode over)"
    return lines
