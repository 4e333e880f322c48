"""The whole study in one call: skill pre-training, then every method on every task, then the
report (`hsdjax pipeline`).

    out/skills/            the pre-training run (metrics, checkpoints, skill/)
    out/<task>-<method>/   one downstream run directory per task and method (all seeds; SD*
                           may be split into <task>-sd_star-<i>of<n>, a share of its goal spaces)
    out/report/            curves.png, table.md, summary.json (`hsdjax.train.report`; with a
                           time budget, each task at the samples all its methods reached)

Presets (`PIPELINE_PRESETS`): "tiny" (the default: 10-20 minutes on 2 CPU cores, every stage
real and nothing learned), "gpu" (one GPU, about 65 minutes: the `fast` skill preset for 5
minutes, then HSD-3 and SAC with the `parallel` preset on Hurdles, Stairs and PoleBalance, 3
seeds, 10 minutes each) and "paper" (Table 3 skills, all six methods on all seven tasks, Table 5
/ appendix E settings, the paper's 9 seeds for the Walker and 3 for the Humanoid, SD* in stages
of a few goal spaces each: `sd_star_spaces_per_stage`). A stage whose outputs exist is skipped
(its skill.json / final_evaluation.json, unless that run was stopped by
`train_time_budget_min`) and one with a checkpoint resumes, so a stopped pipeline continues
where it was; one stopped before its first checkpoint starts over. A stage to skip or continue
must have been made with the settings asked for now (a finished one may differ only in its time
budget and checkpoint interval, one to continue also in its length): otherwise the pipeline
stops and names the fields, instead of reporting runs made with other settings.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path

from hsdjax import envs as envs_lib
from hsdjax.train import downstream
from hsdjax.train.checkpoint import config_changes, has_checkpoint, remove_run_outputs
from hsdjax.train.config_checks import check_choice, check_ints, check_time_budget
from hsdjax.train.logging import compilation_notice
from hsdjax.train.pretrain import RESUME_MAY_CHANGE as PRETRAIN_RESUME_MAY_CHANGE
from hsdjax.train.pretrain import SkillPretrainConfig, pretrain
from hsdjax.train.pretrain import preset as pretrain_preset
from hsdjax.train.report import report


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    robot: str = "walker"
    preset: str = "tiny"
    pretrain_preset: str = "smoke"
    pretrain_overrides: tuple[tuple[str, object], ...] = ()
    train_preset: str = "smoke"
    train_overrides: tuple[tuple[str, object], ...] = ()
    tasks: tuple[str, ...] = ("hurdles", "pole_balance")
    methods: tuple[str, ...] = ("hsd3", "sac")
    seeds: int = 2
    checkpoint_every: int = 0  # high-level iterations between checkpoints (0: only at the end)
    # Wall-clock minutes per task and method (`DownstreamConfig.time_budget_min`; 0: no limit).
    train_time_budget_min: float = 0.0
    # Goal spaces per SD* program (0: all 31 in one). Every run owns its replay, so SD* over all
    # 31 goal spaces is 31 x seeds runs; a share of them per stage keeps one stage on one card.
    sd_star_spaces_per_stage: int = 0

    def validate(self) -> None:
        check_choice("robot", self.robot, envs_lib.ROBOTS)
        for kind, given, valid in (("task", self.tasks, envs_lib.BENCHMARK_TASKS),
                                   ("method", self.methods, downstream.METHODS)):  # fmt: skip
            bad = [x for x in given if x not in valid]
            if bad or not given:
                what = f"unknown {kind}(s) {bad}" if bad else f"no {kind}s given"
                raise ValueError(f"{what}; valid {kind}s: {list(valid)}")
        # Named here: the runs' own check would name their field, time_budget_min.
        check_time_budget(self, "train_time_budget_min", "--train-time-budget-min")
        check_ints(self, ("sd_star_spaces_per_stage",), 0)
        for name, given, own in (("pretrain_overrides", self.pretrain_overrides, PRETRAIN_SET),
                                 ("train_overrides", self.train_overrides, TRAIN_SET)):  # fmt: skip
            try:
                names = set(dict(given))
            except (TypeError, ValueError):
                raise ValueError(f"{name}={given!r} must be (name, value) pairs") from None
            if clash := sorted(names & set(own)):
                use = ", ".join(f"{n}: {own[n]}" for n in clash)
                raise ValueError(f"{name} {clash}: the pipeline sets these itself ({use})")
        self.pretrain_config()
        self.train_configs(Path("<out>"))

    def sd_star_groups(self) -> list[tuple[str, ...]]:
        """The goal spaces of each SD* stage, in `goal_spaces.subset_names` order."""
        names = downstream.goal_space_names(self.robot)
        k = self.sd_star_spaces_per_stage or len(names)
        return [tuple(names[i : i + k]) for i in range(0, len(names), k)]

    def train_configs(self, out: Path) -> dict[Path, downstream.DownstreamConfig]:
        """Every training stage by its run directory: out/<task>-<method>, SD* split into
        out/<task>-sd_star-<i>of<n> when `sd_star_spaces_per_stage` splits it."""
        skill = str(out / "skills" / "skill")
        stages = {}
        for task in self.tasks:
            for method in self.methods:
                if method != "sd_star" or len(groups := self.sd_star_groups()) == 1:
                    stages[out / f"{task}-{method}"] = self.train_config(task, method, skill)
                    continue
                for i, group in enumerate(groups, 1):
                    stages[out / f"{task}-sd_star-{i}of{len(groups)}"] = self.train_config(
                        task, method, skill, goal_spaces=group
                    )
        return stages

    def pretrain_config(self) -> SkillPretrainConfig:
        return pretrain_preset(self.robot, self.pretrain_preset, **dict(self.pretrain_overrides))

    def train_config(
        self, task: str, method: str, skill: str | None, goal_spaces: tuple[str, ...] = ()
    ) -> downstream.DownstreamConfig:
        overrides = dict(self.train_overrides)
        if method in downstream.FLAT_METHODS:  # HSD-3's fields that SAC, SE lack: dropped
            valid = {f.name for f in dataclasses.fields(downstream.FLAT_CONFIGS[method])}
            overrides = {k: v for k, v in overrides.items() if k in valid}
        return downstream.make_config(
            method, robot=self.robot, task=task, preset=self.train_preset, seeds=self.seeds,
            skill=None if method in downstream.FLAT_METHODS else skill, goal_spaces=goal_spaces,
            checkpoint_every=self.checkpoint_every,
            time_budget_min=self.train_time_budget_min, **overrides,
        )  # fmt: skip


# Fields of the stages' configs that the pipeline sets from its own (an override of one would
# collide with them), with what sets them instead.
PRETRAIN_SET = {"robot": "--robot", "preset": "the pipeline preset's pretrain_preset"}
TRAIN_SET = {
    "robot": "--robot", "task": "--tasks", "method": "--methods", "seeds": "--seeds",
    "preset": "the pipeline preset's train_preset", "skill": "the pipeline's own skills",
    "goal_spaces": "--sd-star-spaces-per-stage",
    "checkpoint_every": "the pipeline preset's checkpoint_every",
    "time_budget_min": "--train-time-budget-min",
}  # fmt: skip


def _tiny(robot: str) -> PipelineConfig:
    # Compilation is most of a CPU's 10-20 minutes (minutes per program family): two tasks,
    # two methods, each run a few hundred steps.
    return PipelineConfig(
        robot=robot, preset="tiny",
        pretrain_preset="smoke", pretrain_overrides=(("iterations", 30), ("eval_every", 15)),
        train_preset="smoke", train_overrides=(("iterations", 12),),
        tasks=("hurdles", "pole_balance"), methods=("hsd3", "sac"), seeds=2,
    )  # fmt: skip


PIPELINE_PRESETS = {
    "tiny": _tiny,
    "gpu": lambda robot: PipelineConfig(
        robot=robot,
        preset="gpu",
        pretrain_preset="fast",
        pretrain_overrides=(("time_budget_min", 5.0),),
        train_preset="parallel",
        tasks=("hurdles", "stairs", "pole_balance"),
        methods=("hsd3", "sac"),
        seeds=3,
        train_time_budget_min=10.0,
    ),
    # The paper's seeds: 9 for the Walker (Table 6), 3 for the Humanoid (appendix F's text).
    # SD* in stages of 8 goal spaces (Walker: 72 runs, ~40 GB of replay at 0.56 GB per run) or
    # 4 (Humanoid: 12 runs of 2M transitions, ~31 GB), so that one stage fits an 80 GB card.
    "paper": lambda robot: PipelineConfig(
        robot=robot,
        preset="paper",
        pretrain_preset="paper",
        train_preset="paper",
        tasks=envs_lib.BENCHMARK_TASKS,
        methods=downstream.METHODS,
        seeds=9 if robot == "walker" else 3,
        checkpoint_every=10_000,
        sd_star_spaces_per_stage=8 if robot == "walker" else 4,
    ),
}


def preset(name: str, robot: str = "walker", **overrides) -> PipelineConfig:
    check_choice("pipeline preset", name, PIPELINE_PRESETS)
    config = dataclasses.replace(PIPELINE_PRESETS[name](robot), **overrides)
    config.validate()
    return config


def _notice(progress: bool):
    """A stage's "compiling ..." line and its time (`logging.compilation_notice`)."""
    return compilation_notice() if progress else contextlib.nullcontext()


def _resume(run_dir: Path) -> bool:
    """Whether a stage continues from its checkpoint; a stage stopped before its first one
    starts over, its leftovers (metrics of the lost iterations) removed, but not files the run
    did not write (the run then refuses the directory, naming them)."""
    if has_checkpoint(run_dir):
        return True
    remove_run_outputs(run_dir)
    return False


def _finished(run_dir: Path) -> bool:
    """A final evaluation exists and the run was not cut short by its time budget."""
    final = run_dir / "final_evaluation.json"
    return final.exists() and not json.loads(final.read_text()).get("stopped_by_time_budget")


def _check_stage(run_dir: Path, config_json: dict, finished: bool, resume_may_change) -> None:
    """A stage the pipeline skips (`finished`) or continues (from a checkpoint) was made with
    the settings asked for now; one that starts over is not compared."""
    saved = run_dir / "config.json"
    if not saved.exists() or not (finished or has_checkpoint(run_dir)):
        return
    may_change = FINISHED_MAY_CHANGE if finished else resume_may_change + SAME_SKILL
    diff = config_changes(json.loads(saved.read_text()), config_json, may_change)
    if diff:
        raise ValueError(
            f"{run_dir} was made with other settings (fields {diff}): run the pipeline with the "
            "arguments it was started with, or choose another --out"
        )


# A downstream stage's skill path may differ: the same skill, moved with --out (pre-training
# has no such field); its digest is written by the stage itself, not part of the config asked for.
SAME_SKILL = ("skill", "skill_digest")
FINISHED_MAY_CHANGE = ("time_budget_min", "checkpoint_every") + SAME_SKILL


def run_pipeline(config: PipelineConfig, out_dir: str | Path, progress: bool = True) -> dict:
    """Runs every stage (skipping finished ones); returns the report's paths."""
    config.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "pipeline.json").write_text(json.dumps(dataclasses.asdict(config), indent=1))
    skills = out / "skills"
    pretrain_config = config.pretrain_config()
    skills_done = (skills / "skill" / "skill.json").exists()
    train_configs = config.train_configs(out)
    finished = {run_dir: _finished(run_dir) for run_dir in train_configs}
    # Every stage is compared before anything runs.
    _check_stage(skills, pretrain_config.to_json(), skills_done, PRETRAIN_RESUME_MAY_CHANGE)
    for run_dir, train_config in train_configs.items():
        _check_stage(run_dir, train_config.to_json(), finished[run_dir],
                     downstream.RESUME_MAY_CHANGE)  # fmt: skip
    if not skills_done:
        print(f"== pre-training {config.robot} skills ({config.pretrain_preset})", flush=True)
        with _notice(progress):
            pretrain(pretrain_config, out_dir=skills, resume=_resume(skills), progress=progress)
    for run_dir, train_config in train_configs.items():
        if finished[run_dir]:
            continue
        task, method = train_config.run.task, train_config.method
        print(f"== {method} on {task} ({config.seeds} seeds, {config.train_preset})", flush=True)
        with _notice(progress):
            downstream.train(train_config, out_dir=run_dir, resume=_resume(run_dir),
                             progress=progress)  # fmt: skip
    runs = list(train_configs)
    # Time budgets stop methods at different samples; the paper compares them at equal samples.
    result = report(runs, out / "report", equal_samples=config.train_time_budget_min > 0)
    print(f"== report: {result['table']}", flush=True)
    return result
