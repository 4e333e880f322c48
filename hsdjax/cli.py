"""The `hsdjax` command line.

    hsdjax rollout --robot walker --envs 64 --steps 200      # random actions, prints steps/s
    hsdjax pretrain --robot walker --preset paper --out runs/walker [--resume]
    hsdjax pretrain --robot walker --batch-size 64 --env ctrl_cost=0.001 --out runs/small
    hsdjax plot runs/walker                                  # learning curves to PNG
    hsdjax train --robot walker --task hurdles --method hsd3 --skills runs/walker --seeds 9
        --preset paper --out runs/hurdles-hsd3     # methods: hsd3 sd sd_star hsd_bandit sac
    hsdjax report runs/ --out runs/report                    # curves + Table-1 markdown
    hsdjax pipeline --robot walker --out runs/pipeline       # pre-train, train, report
    hsdjax render --robot walker --task hurdles --out walker_hurdles.mp4   # or .gif, .png (strip)
    hsdjax render --overview --robot walker --out docs/tasks_walker.png    # every task, one grid

Every field of the pre-training and the high-level configurations is an option (`--batch-size`,
`--num-envs`, ...); environment hyper-parameters go through `--env NAME=VALUE`. `pretrain` and
`train` default to the `smoke` preset (tiny, for a CPU); `--preset paper` is the paper's.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import sys
import time
from pathlib import Path


def _parse_value(text: str):
    """A Python literal (`0.1`, `(1, 2)`, `None`), true / false in any case, else the text."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _config_options(parser: argparse.ArgumentParser, *classes) -> list[str]:
    names = []
    fields = {f.name: f for cls in classes for f in dataclasses.fields(cls)}
    for f in fields.values():
        if f.name in ("robot", "task", "preset", "method", "env_overrides"):
            continue
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            type=_parse_value,
            default=None,
            help=f"override {f.name} (preset value by default)",
        )
        names.append(f.name)
    return names


def _env_overrides(args) -> dict:
    env_overrides = {}
    for item in args.env or []:
        if "=" not in item:
            raise SystemExit(f"--env expects NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        env_overrides[name] = _parse_value(value)
    return env_overrides


def cmd_pretrain(args, field_names) -> int:
    from hsdjax.train.pretrain import preset, pretrain

    overrides = {n: getattr(args, n) for n in field_names if getattr(args, n) is not None}
    env_overrides = _env_overrides(args)
    if env_overrides:
        base = dict(preset(args.robot, args.preset).env_overrides)
        overrides["env_overrides"] = tuple(sorted({**base, **env_overrides}.items()))
    try:
        config = preset(args.robot, args.preset, **overrides)
    except ValueError as e:
        raise SystemExit(f"hsdjax pretrain: {e}") from None
    print(f"pre-training {config.robot} ({config.preset}): {config.total_samples:,} samples, "
          f"{config.iterations * config.updates_per_iter:,} updates of batch {config.batch_size}, "
          f"{config.num_envs} environments", flush=True)  # fmt: skip
    try:
        result = pretrain(config, out_dir=args.out, resume=args.resume)
    except ValueError as e:  # the run directory, --resume, the checkpoint: named in the message
        raise SystemExit(f"hsdjax pretrain: {e}") from None
    if result.evaluation is not None:
        success = result.evaluation["success"]
        print(f"done in {result.wall_clock_s:.0f} s: mean success {float(success.mean()):.2f} "
              f"over 31 goal spaces; outputs in {args.out}")  # fmt: skip
    return 0


def _skill_dir(path: str) -> str:
    """A pre-training run directory (with skill/ inside) or the skill directory itself."""
    p = Path(path)
    if (p / "skill" / "skill.json").exists():
        return str(p / "skill")
    if (p / "skill.json").exists():
        return str(p)
    raise SystemExit(f"hsdjax train: no exported skill at {path} (expected {p}/skill/skill.json "
                     f"from `hsdjax pretrain --out {path}`, or a skill directory)")  # fmt: skip


def cmd_train(args, field_names) -> int:
    from hsdjax.train import downstream

    overrides = {n: getattr(args, n) for n in field_names if getattr(args, n) is not None}
    env_overrides = _env_overrides(args)
    if env_overrides:
        overrides["env_overrides"] = tuple(sorted(env_overrides.items()))
    skill = None
    if args.method != "sac":
        if args.skills is None:
            raise SystemExit(f"hsdjax train: --method {args.method} needs --skills DIR")
        skill = _skill_dir(args.skills)
    spaces = tuple(g for g in (args.goal_spaces or "").split(",") if g)
    try:
        config = downstream.make_config(
            args.method, robot=args.robot, task=args.task, preset=args.preset, seeds=args.seeds,
            goal_spaces=spaces, skill=skill, checkpoint_every=args.checkpoint_every,
            time_budget_min=args.time_budget_min, **overrides,
        )  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"hsdjax train: {e}") from None
    runs, run = config.runs(), config.run
    print(
        f"{args.method} on {config.robot}/{config.task} ({run.preset}): {len(runs)} runs x "
        f"{run.total_samples:,} samples, {run.num_envs} environments each",
        flush=True,
    )
    try:
        result = downstream.train(config, out_dir=args.out, resume=args.resume)
    except ValueError as e:  # the run directory, --resume, the skill: named in the message
        raise SystemExit(f"hsdjax train: {e}") from None
    if result.evaluations:
        means = result.evaluations[-1]["return_mean"]
        print(f"done in {result.wall_clock_s:.0f} s: final mean return per run "
              f"{[round(m, 3) for m in means]}; outputs in {args.out}")  # fmt: skip
    return 0


def cmd_report(args) -> int:
    from hsdjax.train.report import report

    try:
        result = report(args.runs, args.out, metric=args.metric, at_samples=args.at_samples)
    except (ValueError, OSError) as e:
        raise SystemExit(f"hsdjax report: {e}") from None
    print(Path(result["table"]).read_text())
    print(f"wrote {result['table']}, {result['curves']}, {result['summary']}")
    return 0


def cmd_pipeline(args) -> int:
    from hsdjax.train import pipeline

    overrides = {}
    if args.tasks:
        overrides["tasks"] = tuple(args.tasks.split(","))
    if args.methods:
        overrides["methods"] = tuple(args.methods.split(","))
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    if args.train_time_budget_min is not None:
        overrides["train_time_budget_min"] = args.train_time_budget_min
    try:
        config = pipeline.preset(args.preset, robot=args.robot, **overrides)
    except ValueError as e:
        raise SystemExit(f"hsdjax pipeline: {e}") from None
    print(f"pipeline {config.preset} for the {config.robot}: skills ({config.pretrain_preset}), "
          f"then {list(config.methods)} on {list(config.tasks)} with {config.seeds} seeds",
          flush=True)  # fmt: skip
    try:
        pipeline.run_pipeline(config, args.out)
    except ValueError as e:
        raise SystemExit(f"hsdjax pipeline: {e}") from None
    return 0


def cmd_plot(args) -> int:
    from hsdjax.train.plots import plot_run

    try:
        print(plot_run(args.run, args.out))
    except (ValueError, OSError) as e:
        raise SystemExit(f"hsdjax plot: {e}") from None
    return 0


def cmd_rollout(args) -> int:
    import jax

    from hsdjax import envs

    for name in ("envs", "steps"):
        if getattr(args, name) < 1:
            raise SystemExit(f"hsdjax rollout: --{name} {getattr(args, name)} must be >= 1")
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
        if args.overview:
            if args.task is not None:
                raise SystemExit("hsdjax render: --overview draws every task; drop --task")
            if Path(args.out).suffix and Path(args.out).suffix.lower() != ".png":
                raise ValueError(f"--overview writes a .png or a directory, not {args.out!r}")
            result = render.overview(args.robot, args.out, width=args.width, height=args.height,
                                     seed=args.seed)  # fmt: skip
            for task, error in result["failed"].items():
                print(f"skipped {task}: {error}", file=sys.stderr)
            print(result["grid"])
            return 0
        render.check_output(args.out)
        path = render.render_video(args.robot, args.task or "hurdles", args.out, steps=args.steps,
                                   seed=args.seed, width=args.width, height=args.height,
                                   camera=args.camera)  # fmt: skip
    except (ValueError, render.RenderError) as e:
        raise SystemExit(f"hsdjax render: {e}") from None
    print(path)
    return 0


def main(argv=None) -> int:
    from hsdjax.envs import BENCHMARK_TASKS, TASKS
    from hsdjax.train.downstream import METHODS
    from hsdjax.train.flat_sac import FlatSACConfig
    from hsdjax.train.hsd3 import HSD3TrainConfig
    from hsdjax.train.pipeline import PIPELINE_PRESETS
    from hsdjax.train.pretrain import SkillPretrainConfig

    parser = argparse.ArgumentParser(
        prog="hsdjax", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("pretrain", help="unsupervised skill pre-training (Algorithm 1)")
    p.add_argument("--robot", default="walker", choices=["walker", "humanoid"])
    p.add_argument("--preset", default="smoke",
                   choices=["paper", "paper_parallel", "fast", "smoke"])  # fmt: skip
    p.add_argument("--out", required=True, help="run directory (metrics, checkpoints, skill)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    p.add_argument("--env", action="append", metavar="NAME=VALUE",
                   help="environment override, e.g. ctrl_cost=0.001 (repeatable)")  # fmt: skip
    fields = _config_options(p, SkillPretrainConfig)

    p_train = sub.add_parser(
        "train",
        help="a method on a benchmark task, many seeds at once",
        description="High-level training (Algorithm 2) and the baselines. "
        "Every config field is an option; unknown ones for the method fail.",
    )
    p_train.add_argument("--robot", default="walker", choices=["walker", "humanoid"])
    p_train.add_argument("--task", default="hurdles", choices=list(BENCHMARK_TASKS))
    p_train.add_argument("--method", default="hsd3", choices=list(METHODS))
    p_train.add_argument("--preset", default="smoke", choices=["paper", "parallel", "smoke"])
    p_train.add_argument(
        "--skills", default=None, help="pre-training run directory (or its skill/); not for sac"
    )
    p_train.add_argument("--seeds", type=int, default=1, help="independent runs in one program")
    p_train.add_argument(
        "--goal-spaces",
        default=None,
        help="comma-separated goal-space names: SD's one, SD*'s sweep, or "
        "those HSD-3 / HSD-Bandit choose from (default: the method's)",
    )
    p_train.add_argument("--out", required=True, help="run directory")
    p_train.add_argument("--resume", action="store_true")
    p_train.add_argument("--checkpoint-every", type=int, default=0,
                         help="iterations between checkpoints (0: only at the end)")  # fmt: skip
    p_train.add_argument("--time-budget-min", type=float, default=0.0,
                         help="stop (evaluated, checkpointed) after this many wall-clock minutes, "
                         "compilation included; --resume continues (0: no limit)")  # fmt: skip
    p_train.add_argument(
        "--env",
        action="append",
        metavar="NAME=VALUE",
        help="environment override, e.g. episode_length=500 (repeatable)",
    )
    train_fields = _config_options(p_train, HSD3TrainConfig, FlatSACConfig)

    p_report = sub.add_parser("report", help="learning curves and a Table-1 markdown table")
    p_report.add_argument("runs", nargs="+", help="run directories or folders holding them")
    p_report.add_argument("--out", required=True, help="directory for table.md, curves.png")
    p_report.add_argument("--metric", default="return", choices=["return", "score"])
    p_report.add_argument(
        "--at-samples",
        type=float,
        default=None,
        help="report the evaluation nearest this many samples per run",
    )

    p_pipe = sub.add_parser("pipeline", help="pre-train skills, train the methods, report")
    p_pipe.add_argument("--robot", default="walker", choices=["walker", "humanoid"])
    p_pipe.add_argument("--preset", default="tiny", choices=list(PIPELINE_PRESETS))
    p_pipe.add_argument("--out", default="runs/pipeline")
    p_pipe.add_argument("--tasks", default=None, help="comma-separated (default: the preset's)")
    p_pipe.add_argument("--methods", default=None, help="comma-separated (default: the preset's)")
    p_pipe.add_argument("--seeds", type=int, default=None)
    p_pipe.add_argument(
        "--train-time-budget-min",
        type=float,
        default=None,
        help="wall-clock minutes per task and method (default: the preset's)",
    )

    p_plot = sub.add_parser("plot", help="draw a run's learning curves to PNG")
    p_plot.add_argument("run", help="run directory with metrics.jsonl")
    p_plot.add_argument("--out", default=None, help="PNG path (default RUN/curves.png)")

    p_roll = sub.add_parser("rollout", help="random-action rollout of the pre-training env")
    p_roll.add_argument("--robot", default="walker", choices=["walker", "humanoid"])
    p_roll.add_argument("--envs", type=int, default=64)
    p_roll.add_argument("--steps", type=int, default=200)
    p_roll.add_argument("--seed", type=int, default=0)

    p_render = sub.add_parser("render", help="render a random-action rollout or a task overview",
                              description="Headless rendering (EGL, else OSMesa; or set "
                              "MUJOCO_GL). Random actions in [-1, 1].")  # fmt: skip
    p_render.add_argument("--robot", default="walker", choices=["walker", "humanoid"])
    p_render.add_argument("--task", default=None, choices=list(TASKS),
                          help="the task to roll out (default hurdles)")  # fmt: skip
    p_render.add_argument("--out", required=True,
                          help=".mp4 / .gif (video) or .png (a strip of frames); with "
                          "--overview a .png grid or a directory")  # fmt: skip
    p_render.add_argument("--overview", action="store_true",
                          help="each benchmark task after reset, wide shot, one grid")  # fmt: skip
    p_render.add_argument("--steps", type=int, default=200)
    p_render.add_argument("--seed", type=int, default=0)
    p_render.add_argument("--width", type=int, default=480)
    p_render.add_argument("--height", type=int, default=320)
    p_render.add_argument("--camera", default="track", choices=["track", "wide"])

    args = parser.parse_args(argv)
    if args.command == "pretrain":
        return cmd_pretrain(args, fields)
    if args.command == "train":
        return cmd_train(args, train_fields)
    if args.command == "report":
        return cmd_report(args)
    if args.command == "pipeline":
        return cmd_pipeline(args)
    if args.command == "plot":
        return cmd_plot(args)
    if args.command == "render":
        return cmd_render(args)
    return cmd_rollout(args)


if __name__ == "__main__":
    sys.exit(main())
