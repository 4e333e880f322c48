"""The `hsdjax` command line.

    hsdjax rollout --robot walker --envs 64 --steps 200      # random actions, prints steps/s
    hsdjax pretrain --robot walker --preset paper --out runs/walker [--resume]
    hsdjax pretrain --robot walker --batch-size 64 --env ctrl_cost=0.001 --out runs/small
    hsdjax plot runs/walker                                  # learning curves to PNG
    hsdjax train --robot walker --task hurdles --method hsd3 --skills runs/walker --seeds 9
        --preset paper --out runs/hurdles-hsd3     # methods: hsd3 sd sd_star hsd_bandit sac se
    hsdjax report runs/ --out runs/report                    # curves + Table-1 markdown
    hsdjax pipeline --robot walker --out runs/pipeline       # pre-train, train, report
    hsdjax render --robot walker --task hurdles --out walker_hurdles.mp4   # or .gif, .png (strip)
    hsdjax render --overview --robot walker --out docs/tasks_walker.png    # every task, one grid
    hsdjax render --run runs/hurdles-hsd3 --episode 3 --out ep3.mp4  # a trained run's evaluation

Every field of the pre-training and the high-level configurations is an option (`--batch-size`,
`--num-envs`, ...); environment hyper-parameters go through `--env NAME=VALUE`. `pretrain` and
`train` default to the `smoke` preset (tiny, for a CPU); `--preset paper` is the paper's.
Bad input ends in one line naming the value (`HSDJAX_TRACEBACK=1` shows the traceback instead).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import json
import os
import sys
import time
import warnings
from pathlib import Path

EXIT_STATUS = """exit status: 0 done (also a --resume of a run that is already complete); 2 a usage
error (an unknown command or option, an option missing or malformed, a value not among its
choices, options that do not go together), in one line with the command's --help; 1 any other
error (a bad value, a missing or damaged file, a run directory in the wrong state), in one line
naming it (HSDJAX_TRACEBACK=1 shows the traceback); 130 interrupted (Ctrl-C), saying where the
run's last checkpoint is."""

RENDER_STEPS = 200  # `hsdjax render`'s control steps unless --steps (or a task run's episode)


class UsageError(ValueError):
    """A command line that is malformed or contradicts itself: exit status 2, as argparse's."""


def _parse_value(text: str):
    """A Python literal (`0.1`, `(1, 2)`, `None`), true / false in any case, else the text."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _integral(value):
    """1e6 -> 1000000 for an int field; anything else unchanged (the config's check names it)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def _config_options(parser: argparse.ArgumentParser, *owners) -> list[str]:
    """One option per field of the (config class, {preset: robot -> config}, label) owners; a
    field of several owners is documented by the first, with each owner's preset values."""
    from hsdjax.train.config_docs import help_text

    fields = {}
    for owner in owners:
        for f in dataclasses.fields(owner[0]):
            if f.name not in ("robot", "task", "preset", "method", "env_overrides"):
                fields.setdefault(f.name, (f, []))[1].append(owner)
    names = []
    for f, field_owners in fields.values():
        is_int = str(f.type) in ("int", "int | None")
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            type=(lambda text: _integral(_parse_value(text))) if is_int else _parse_value,
            default=None,
            metavar="INT" if is_int else str(f.type).split(" ")[0].upper(),
            help=help_text(f.name, field_owners),
        )
        names.append(f.name)
    return names


def _name_values(args, option: str, items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise UsageError(f"{option} expects NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        out[name] = _parse_value(value)
    return out


def _env_overrides(args) -> dict:
    return _name_values(args, "--env", args.env)


def cmd_pretrain(args, field_names: list[str]) -> int:
    from hsdjax.train.pretrain import preset, pretrain

    overrides = {n: getattr(args, n) for n in field_names if getattr(args, n) is not None}
    env_overrides = _env_overrides(args)
    if env_overrides:
        base = dict(preset(args.robot, args.preset).env_overrides)
        overrides["env_overrides"] = tuple(sorted({**base, **env_overrides}.items()))
    config = preset(args.robot, args.preset, **overrides)
    print(f"pre-training {config.robot} ({config.preset}): {config.total_samples:,} samples, "
          f"{config.iterations * config.updates_per_iter:,} updates of batch {config.batch_size}, "
          f"{config.num_envs} environments", flush=True)  # fmt: skip

    def said(result) -> str | None:
        if result.evaluation is not None:
            return f"mean success {result.evaluation['success'].mean():.2f} over 31 goal spaces"

    run = lambda: pretrain(config, args.out, args.resume)  # noqa: E731
    return _run(args, f"[{config.robot}/{config.preset}] ", run, said)


def _run(args, label: str, run, said) -> int:
    """`run()` with a compilation notice (`hsdjax.train.logging`), then "done in 161 s (48 s of
    it compiling): `said(result)`" (counted from the command's start, as the user waited; no
    line where `said` returns None). A resumed run that is already complete says so and succeeds."""
    from hsdjax.train.checkpoint import RunComplete
    from hsdjax.train.logging import compilation_notice, compile_seconds

    compiled = compile_seconds()
    try:
        with compilation_notice(label):
            result = run()
    except RunComplete as e:
        print(f"hsdjax {args.command}: {e}")
        return 0
    wall, compiled = time.perf_counter() - args.started_s, compile_seconds() - compiled
    if (line := said(result)) is not None:
        print(f"done in {wall:.0f} s ({compiled:.0f} s of it compiling): {line}; outputs in "
              f"{args.out}")  # fmt: skip
    return 0


def _skill_dir(path: str) -> str:
    """A pre-training run directory (with skill/ inside) or the skill directory itself."""
    from hsdjax.agents.skill import SKILL_FILE, skill_directory

    p = Path(path)
    if (skill_directory(p) / SKILL_FILE).exists():
        return str(skill_directory(p))
    raise SystemExit(f"hsdjax train: no exported skill at {path} (expected {p}/skill/skill.json "
                     f"from `hsdjax pretrain --out {path}`, or a skill directory)")  # fmt: skip


def _shipped_skill(robot: str) -> str:
    """The package's skill for `robot` (`hsdjax.skills`), said in the command's first line."""
    from hsdjax import skills

    directory = skills.path(robot)  # a ValueError: main() says it in one line
    mean = skills.evaluation(robot).get("success_mean")
    reach = f", mean success {mean:.2f} over its goal spaces" if mean is not None else ""
    print(f"using the shipped {robot} skill ({directory.resolve()}{reach}); --skills DIR "
          f"chooses another", flush=True)  # fmt: skip
    return str(directory)


def cmd_train(args, field_names: list[str]) -> int:
    from hsdjax.train import downstream
    from hsdjax.train.logging import run_label

    overrides = {n: getattr(args, n) for n in field_names if getattr(args, n) is not None}
    env_overrides = _env_overrides(args)
    skill = None
    if args.method not in downstream.SKILL_METHODS and args.skills is not None:
        raise UsageError(f"--method {args.method} trains without skills; drop --skills")
    if args.method in downstream.SKILL_METHODS:
        skill = _skill_dir(args.skills) if args.skills is not None else _shipped_skill(args.robot)
    spaces = tuple(g for g in (args.goal_spaces or "").split(",") if g)
    if args.goal_spaces is not None and not spaces:  # as `pipeline --tasks ,`: not the default
        raise UsageError(f"no goal spaces given (--goal-spaces {args.goal_spaces!r})")

    def make(**extra):
        return downstream.make_config(
            args.method, robot=args.robot, task=args.task, preset=args.preset, seeds=args.seeds,
            goal_spaces=spaces, skill=skill, checkpoint_every=args.checkpoint_every,
            time_budget_min=args.time_budget_min, **overrides, **extra,
        )  # fmt: skip

    config = make()
    if env_overrides:  # on top of the preset's own (smoke: short episodes), as pretrain does
        merged = {**dict(config.run.env_overrides), **env_overrides}
        config = make(env_overrides=tuple(sorted(merged.items())))
    runs, run = config.runs(), config.run
    print(
        f"{args.method} on {config.robot}/{config.task} ({run.preset}): {len(runs)} runs x "
        f"{run.total_samples:,} samples, {run.num_envs} environments each",
        flush=True,
    )

    def said(result) -> str | None:
        if result.evaluations:
            means = [round(m, 3) for m in result.evaluations[-1]["return_mean"]]
            return f"final mean return per run {means}"

    run = lambda: downstream.train(config, out_dir=args.out, resume=args.resume)  # noqa: E731
    return _run(args, f"[{run_label(config.to_json())}] ", run, said)


def cmd_report(args) -> int:
    from hsdjax.train.report import report

    result = report(args.runs, args.out, metric=args.metric, at_samples=args.at_samples,
                    equal_samples=args.equal_samples, by_skill=args.by_skill)  # fmt: skip
    print(Path(result["table"]).read_text())
    extra = f", {result['choices']}" if result["choices"] else ""
    print(f"wrote {result['table']}, {result['curves']}, {result['summary']}{extra}")
    return 0


def cmd_pipeline(args) -> int:
    from hsdjax.train import pipeline

    overrides = {}
    # `--tasks ""` is passed on (and refused by the config), not taken for the default
    if args.tasks is not None:
        overrides["tasks"] = tuple(t for t in args.tasks.split(",") if t)
    if args.methods is not None:
        overrides["methods"] = tuple(m for m in args.methods.split(",") if m)
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    if args.train_time_budget_min is not None:
        overrides["train_time_budget_min"] = args.train_time_budget_min
    if args.sd_star_spaces_per_stage is not None:
        overrides["sd_star_spaces_per_stage"] = args.sd_star_spaces_per_stage
    if train := _name_values(args, "--train-override", args.train_override):
        base = dict(pipeline.preset(args.preset, robot=args.robot).train_overrides)
        overrides["train_overrides"] = tuple({**base, **train}.items())
    config = pipeline.preset(args.preset, robot=args.robot, **overrides)
    print(f"pipeline {config.preset} for the {config.robot}: skills ({config.pretrain_preset}), "
          f"then {list(config.methods)} on {list(config.tasks)} with {config.seeds} seeds",
          flush=True)  # fmt: skip
    pipeline.run_pipeline(config, args.out)
    return 0


def cmd_plot(args) -> int:
    from hsdjax.train.plots import plot_run

    png = plot_run(args.run, args.out)
    print(f"{png} (the plotted series in {png.with_suffix('.json')})")
    return 0


def cmd_rollout(args) -> int:
    import jax

    from hsdjax import envs
    from hsdjax.seeds import check_seed

    for name in ("envs", "steps"):
        if getattr(args, name) < 1:
            raise SystemExit(f"hsdjax rollout: --{name} {getattr(args, name)} must be >= 1")
    check_seed(args.seed, "--seed")  # main() turns its ValueError into 'hsdjax rollout: ...'
    env = envs.make(args.robot, "pretrain")
    n, nu = args.envs, env.spec.action_size

    @jax.jit
    def run(states, key):
        def body(carry, k):
            s = jax.vmap(env.step)(carry, jax.random.uniform(k, (n, nu), minval=-1, maxval=1))
            return s, (s.reward.mean(), s.done.sum(), s.terminal.sum())

        return jax.lax.scan(body, states, jax.random.split(key, args.steps))

    t0 = time.perf_counter()
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(args.seed), n))
    compiled = run.lower(states, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    states, (reward, goals, falls) = jax.block_until_ready(compiled(states, jax.random.PRNGKey(1)))
    run_s = time.perf_counter() - t0
    summary = {
        "robot": args.robot,
        "envs": n,
        "steps": args.steps,
        "device": jax.devices()[0].device_kind,
        "compile_s": round(compile_s, 1),
        "control_steps_per_s": round(n * args.steps / run_s),
        "mean_reward_per_step": float(reward.mean()),
        "goals_ended": int(goals.sum()),
        "falls": int(falls.sum()),
    }
    print(json.dumps(summary, indent=1))
    return 0


def cmd_render(args) -> int:
    from hsdjax import render

    try:
        if args.run is not None:
            return _render_run(args)
        for name in ("run_index", "episode", "skills"):
            if getattr(args, name) not in (None, 0):
                raise UsageError(f"--{name.replace('_', '-')} goes with --run DIR")
        robot = args.robot or "walker"
        if args.overview:
            if args.task is not None:
                raise UsageError("--overview draws every task; drop --task")
            if Path(args.out).suffix and Path(args.out).suffix.lower() != ".png":
                raise ValueError(f"--overview writes a .png or a directory, not {args.out!r}")
            result = render.overview(robot, args.out, width=args.width, height=args.height,
                                     seed=args.seed)  # fmt: skip
            for task, error in result["failed"].items():
                print(f"skipped {task}: {error}", file=sys.stderr)
            print(result["grid"])
            return 0
        render.check_output(args.out)
        steps = RENDER_STEPS if args.steps is None else args.steps
        path = render.render_video(robot, args.task or "hurdles", args.out, steps=steps,
                                   seed=args.seed, width=args.width, height=args.height,
                                   camera=args.camera)  # fmt: skip
    except render.RenderError as e:  # no OpenGL backend or video writer here
        raise SystemExit(f"hsdjax render: {e}") from None
    print(path)
    return 0


def _render_run(args) -> int:
    """`hsdjax render --run DIR`: a task run's evaluation episode or a skill's pre-training."""
    import jax

    from hsdjax import render
    from hsdjax.agents.skill import SKILL_FILE, load_skill
    from hsdjax.train import playback
    from hsdjax.train.checkpoint import has_checkpoint
    from hsdjax.train.compiled import FAST_COMPILE

    if args.overview:
        raise UsageError("--overview draws the tasks after reset; drop it with --run")
    for name in ("robot", "task"):
        if getattr(args, name) is not None:
            raise UsageError(f"--{name} comes from the run in {args.run}; drop it")
    render.check_output(args.out)
    render.check_size(width=args.width, height=args.height)
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps {args.steps} must be >= 1")
    run_dir = Path(args.run)
    if not run_dir.is_dir():
        raise ValueError(f"--run {run_dir}: no such directory")
    skill_dir = run_dir if (run_dir / SKILL_FILE).is_file() else run_dir / "skill"
    # One short program compiled once: on a CPU, XLA's cheap optimization halves the compile.
    options = FAST_COMPILE if jax.default_backend() == "cpu" else None
    if has_checkpoint(run_dir) and not (skill_dir / SKILL_FILE).is_file():
        run = playback.load_run(run_dir, skill=args.skills, compiler_options=options)
        episode = playback.record_episode(run, args.run_index, args.episode)
        env = run.env
    elif (skill_dir / SKILL_FILE).is_file():
        if args.run_index or args.episode or args.skills:
            raise ValueError(f"{run_dir} holds a skill: --run-index, --episode and --skills "
                             "are for task runs")  # fmt: skip
        render.check_seed(args.seed)
        steps = RENDER_STEPS if args.steps is None else args.steps
        env, episode = playback.record_skill(load_skill(skill_dir), steps, args.seed)
    else:
        raise ValueError(f"{run_dir} holds neither a task run's checkpoint nor a skill "
                         f"({SKILL_FILE} in it or in its skill/)")  # fmt: skip
    shown = episode.length if args.steps is None else min(args.steps, episode.length)
    traj = jax.tree.map(lambda x: x[: shown + 1], episode.trajectory)
    frames = render.render_frames(env, traj, args.width, args.height, camera=args.camera)
    if args.caption:
        frames = render.caption(frames, playback.captions(episode)[: shown + 1])
    path = render.save(frames, args.out, fps=episode.fps)
    print(f"{episode.description}: return {episode.episode_return:g}, score "
          f"{episode.score:g}, {episode.length} steps"
          f"{'' if episode.ended else ' (not ended)'}; rendered {shown} -> {path}")  # fmt: skip
    return 0


def _robot_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="walker", choices=["walker", "humanoid"], help="robot")


def _add_pretrain(p: argparse.ArgumentParser) -> dict:
    from hsdjax.train.pretrain import PRESET_NAMES, SkillPretrainConfig

    _robot_option(p)
    p.add_argument(
        "--preset",
        default="smoke",
        choices=PRESET_NAMES,
        help="smoke: tiny, for a CPU; paper: Table 3; paper_parallel: Table 3's schedule on "
        "1000/5000 environments; fast: 4,096 environments, for a GPU",
    )
    p.add_argument("--out", required=True, help="run directory (metrics, checkpoints, skill)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    p.add_argument("--env", action="append", metavar="NAME=VALUE",
                   help="environment override, e.g. ctrl_cost=0.001 (repeatable)")  # fmt: skip
    from hsdjax.train.pretrain import preset

    presets = {name: functools.partial(preset, name=name) for name in PRESET_NAMES}
    return {"field_names": _config_options(p, (SkillPretrainConfig, presets, "pretrain"))}


def _add_train(p: argparse.ArgumentParser) -> dict:
    from hsdjax.envs import BENCHMARK_TASKS
    from hsdjax.train.downstream import METHODS
    from hsdjax.train.flat_sac import FlatSACConfig
    from hsdjax.train.hsd3 import PRESET_NAMES, HSD3TrainConfig

    _robot_option(p)
    p.add_argument("--task", default="hurdles", choices=list(BENCHMARK_TASKS), help="task")
    p.add_argument("--method", default="hsd3", choices=list(METHODS), help="method")
    p.add_argument(
        "--preset",
        default="smoke",
        choices=PRESET_NAMES,  # SAC's presets have the same names (flat_sac.PRESET_NAMES)
        help="smoke: tiny, for a CPU; paper: Table 5 and appendix E; parallel: 64 environments "
        "per run, the same updates per sample, for a GPU",
    )
    p.add_argument(
        "--skills",
        default=None,
        help="pre-training run directory (or its skill/); default: the robot's shipped skill "
        "(hsdjax.skills); not for sac or se",
    )
    p.add_argument("--seeds", type=int, default=1, help="independent runs in one program")
    p.add_argument(
        "--goal-spaces",
        default=None,
        help="comma-separated goal-space names: SD's one, SD*'s sweep, or "
        "those HSD-3 / HSD-Bandit choose from (default: the method's)",
    )
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    p.add_argument("--checkpoint-every", type=int, default=0,
                   help="iterations between checkpoints, taken at the end of the chunk "
                   "(--chunk-iterations) where a period ends (0: only at the end)")  # fmt: skip
    p.add_argument("--time-budget-min", type=float, default=0.0,
                   help="stop (evaluated, checkpointed) after this many wall-clock minutes, "
                   "compilation included; --resume continues (0: no limit)")  # fmt: skip
    p.add_argument(
        "--env",
        action="append",
        metavar="NAME=VALUE",
        help="environment override, e.g. episode_length=500 (repeatable)",
    )
    from hsdjax.train import flat_sac, hsd3
    from hsdjax.train import switching_ensemble as se

    def presets(module):  # the Walker's Hurdles: the tasks share every preset value but c
        return {name: functools.partial(module.preset, name, task="hurdles")
                for name in module.PRESET_NAMES}  # fmt: skip

    return {"field_names": _config_options(
        p, (HSD3TrainConfig, presets(hsd3), "HSD-3/SD/HSD-Bandit"),
        (FlatSACConfig, presets(flat_sac), "SAC"),
        (se.SwitchingEnsembleConfig, presets(se), "SE"))}  # fmt: skip


def _add_report(p: argparse.ArgumentParser) -> dict:
    p.add_argument("runs", nargs="+", help="run directories or folders holding them")
    p.add_argument("--out", required=True, help="directory for table.md, curves.png")
    p.add_argument(
        "--metric", default="return", choices=["return", "score"], help="what the table reports"
    )
    p.add_argument(
        "--at-samples",
        type=float,
        default=None,
        help="report the evaluation nearest this many samples per run",
    )
    p.add_argument(
        "--equal-samples",
        action="store_true",
        help="report each task at the most samples all its methods reached (runs stopped by "
        "time budgets end at different samples)",
    )
    p.add_argument(
        "--by-skill",
        action="store_true",
        help="a row per skill for runs of one method with different skills, named by the "
        "skill's directory (e.g. a single- against a multi-task skill, appendix F.2)",
    )
    return {}


def _add_pipeline(p: argparse.ArgumentParser) -> dict:
    from hsdjax.train.pipeline import PIPELINE_PRESETS

    _robot_option(p)
    p.add_argument(
        "--preset", default="tiny", choices=list(PIPELINE_PRESETS), help="pipeline preset"
    )
    p.add_argument(
        "--out", default="runs/pipeline", help="directory for every stage and the report"
    )
    p.add_argument("--tasks", default=None, help="comma-separated (default: the preset's)")
    p.add_argument("--methods", default=None, help="comma-separated (default: the preset's)")
    p.add_argument(
        "--seeds", type=int, default=None, help="runs per task and method (default: the preset's)"
    )
    p.add_argument(
        "--train-time-budget-min",
        type=float,
        default=None,
        help="wall-clock minutes per task and method (default: the preset's)",
    )
    p.add_argument("--sd-star-spaces-per-stage", type=int, default=None,
                   help="goal spaces per SD* program (0: all 31 in one; default: the "
                   "preset's)")  # fmt: skip
    p.add_argument("--train-override", action="append", metavar="NAME=VALUE",
                   help="a field of every training run's config on top of the preset's, e.g. "
                   "buffer_size=300000 or storage_dtype=bfloat16 to hold more runs per card "
                   "(repeatable; `hsdjax train --help` lists the fields)")  # fmt: skip
    return {}


def _add_plot(p: argparse.ArgumentParser) -> dict:
    p.add_argument("run", help="run directory with metrics.jsonl")
    p.add_argument("--out", default=None,
                   help="PNG path (default RUN/curves.png); the series go to the .json of "
                   "the same name beside it")  # fmt: skip
    return {}


def _add_rollout(p: argparse.ArgumentParser) -> dict:
    _robot_option(p)
    p.add_argument("--envs", "--num-envs", type=int, default=64, help="parallel environments")
    p.add_argument("--steps", type=int, default=200, help="control steps per environment")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the resets")
    return {}


def _add_render(p: argparse.ArgumentParser) -> dict:
    from hsdjax.envs import TASKS

    p.add_argument("--robot", default=None, choices=["walker", "humanoid"],
                   help="robot (default walker; a --run's own)")  # fmt: skip
    p.add_argument("--task", default=None, choices=list(TASKS),
                   help="the task to roll out (default hurdles; a --run's own)")  # fmt: skip
    p.add_argument("--out", required=True,
                   help=".mp4 / .gif (video) or .png (a strip of frames); with "
                   "--overview a .png grid or a directory")  # fmt: skip
    p.add_argument("--overview", action="store_true",
                   help="each benchmark task after reset, wide shot, one grid")  # fmt: skip
    p.add_argument("--run", default=None, metavar="DIR",
                   help="a trained run instead of random actions: a task run (hsdjax train) "
                   "plays evaluation episode --episode of its run --run-index from its last "
                   "checkpoint, as its evaluation played it; a pre-training run (or a skill "
                   "directory) plays its skill pursuing the pre-training goals")  # fmt: skip
    p.add_argument("--run-index", type=int, default=0,
                   help="which of the run's vmapped runs (--seeds, SD*'s goal spaces; in "
                   "config.json's order)")  # fmt: skip
    p.add_argument("--episode", type=int, default=0,
                   help="which evaluation episode (0 .. eval_episodes - 1)")  # fmt: skip
    p.add_argument("--skills", default=None,
                   help="with --run: the skill directory, where the run's has moved")  # fmt: skip
    p.add_argument("--caption", action=argparse.BooleanOptionalAction, default=True,
                   help="with --run: label frames with step, return and goal space")  # fmt: skip
    p.add_argument("--steps", type=int, default=None,
                   help=f"control steps to render (default {RENDER_STEPS}; a task run's "
                   "episode: all of it)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0,
                   help="PRNG seed of the course and actions (with --run: of a skill's goals; "
                   "a task run's evaluation episodes are fixed)")  # fmt: skip
    p.add_argument("--width", type=int, default=480, help="frame width in pixels")
    p.add_argument("--height", type=int, default=320, help="frame height in pixels")
    p.add_argument(
        "--camera",
        default="track",
        choices=["track", "wide"],
        help="track follows the robot; wide shows the course",
    )
    return {}


class _Parser(argparse.ArgumentParser):
    """A usage error in one line that names the bad value and the command's --help, instead of
    the whole usage block (about 20 lines for `train`) above it."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _HelpWithDefaults(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default where it has one (not for None / off: "the preset's")."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


# name: (one-line help, description or None, options builder, runner)
COMMANDS = {
    "pretrain": ("unsupervised skill pre-training (Algorithm 1)", None, _add_pretrain,
                 cmd_pretrain),
    "train": ("a method on a benchmark task, many seeds at once",
              "High-level training (Algorithm 2) and the baselines. Every config field is an "
              "option; unknown ones for the method fail.", _add_train, cmd_train),
    "report": ("learning curves and a Table-1 markdown table", None, _add_report, cmd_report),
    "pipeline": ("pre-train skills, train the methods, report", None, _add_pipeline,
                 cmd_pipeline),
    "plot": ("draw a run's learning curves to PNG", None, _add_plot, cmd_plot),
    "rollout": ("random-action rollout of the pre-training env", None, _add_rollout,
                cmd_rollout),
    "render": ("render a trained run, a random-action rollout or a task overview",
               "Headless rendering (EGL, else OSMesa; or set MUJOCO_GL). Random actions in "
               "[-1, 1] unless --run names a trained run.", _add_render, cmd_render),
}  # fmt: skip


def main(argv=None) -> int:
    started_s = time.perf_counter()  # before the command's imports, which the user waits for
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _Parser(
        prog="hsdjax", description=__doc__, epilog=EXIT_STATUS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    parser.add_argument("--version", action="version", version=f"hsdjax {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    # Only the command being run gets its options: they import JAX, MJX and the trainers (about
    # 4 s), which `hsdjax --help` and a mistyped command need not wait for. The top-level parser
    # has no options but -h and --version, so the first word that is not an option is the
    # command.
    command = next((a for a in argv if not a.startswith("-")), None)
    extra = {}
    for name, (help_text, description, add_options, _) in COMMANDS.items():
        p = sub.add_parser(
            name,
            help=help_text,
            description=description or help_text,
            epilog=EXIT_STATUS,
            formatter_class=_HelpWithDefaults,
        )
        if name == command:
            extra = add_options(p)
    args = parser.parse_args(argv)
    args.started_s = started_s
    show_warning = warnings.formatwarning
    warnings.formatwarning = _one_line_warnings(args.command, show_warning)
    traceback = os.environ.get("HSDJAX_TRACEBACK", "0") not in ("", "0")
    try:
        return COMMANDS[args.command][3](args, **extra)
    except UsageError as e:
        if traceback:
            raise
        sub.choices[args.command].error(str(e))
    except (ValueError, OSError, FloatingPointError) as e:  # the message names the value
        if traceback:
            raise
        raise SystemExit(f"hsdjax {args.command}: {e}") from None
    except KeyboardInterrupt:
        if traceback:
            raise
        print(f"hsdjax {args.command}: interrupted{_interrupted(args)}", file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        warnings.formatwarning = show_warning


def _version() -> str:
    """The installed distribution's version, else the package's own (a source checkout)."""
    from importlib import metadata

    import hsdjax

    try:
        return metadata.version("hsdjax")
    except metadata.PackageNotFoundError:
        return hsdjax.__version__


def _interrupted(args) -> str:
    """What an interrupted command leaves: for a run, its last checkpoint and how to go on."""
    if args.command in ("pretrain", "train"):
        from hsdjax.train.checkpoint import resume_advice

        return f"; {resume_advice(args.out)}"
    if args.command == "pipeline":
        return (f"; `hsdjax pipeline --out {args.out}` with the same options continues (finished "
                "stages are kept, the others resume from their last checkpoints)")  # fmt: skip
    return ""


def _one_line_warnings(command: str, default):
    """hsdjax's own warnings as one line each ("hsdjax pretrain: warning: ..."), without the
    file, line and source line (the message names what it is about); others as before."""
    package = Path(__file__).resolve().parent

    def format_warning(message, category, filename, lineno, line=None):
        if Path(filename).resolve().is_relative_to(package):
            return f"hsdjax {command}: warning: {message}\n"
        return default(message, category, filename, lineno, line)

    return format_warning


if __name__ == "__main__":
    sys.exit(main())
