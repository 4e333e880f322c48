"""The paper's learning curves and a Table-1-style table from high-level training runs.

Reads run directories, found recursively under the given paths: `config.json` (robot, task,
method, and `runs`: one {"seed", "goal_space"} per vmapped run) and `evaluations.jsonl` (one
evaluation per line; `<metric>_mean` has one value per run, `samples` counts steps per run).
`report(paths, out_dir)` pools the seeds of each (robot, task, method), across directories
too (on the evaluation `samples` they all have; directories of one group must hold the same
experiment, `NOT_EXPERIMENT` aside, with the same skill, and each seed once), and writes to
out_dir (a method run on other goal spaces than its default, e.g. SD on `x`, is a row of its
own, "SD (x)"):
- `table.md`: final mean ± std (n seeds) per method and task, the best per task in bold, and
  per task the SD* sweep (every goal space; the best one is what SD* reports);
- `curves.png`: mean ± 1 std against samples, one panel per (robot, task);
- `summary.json`: the same numbers and curves;
- `goal_space_choices.json` (and `.png`): for HSD-3 and HSD-Bandit, the fraction of evaluation
  episodes starting in each goal space against samples (`goal_space_choices.py`);
- `unique_states.json` (and `.png`): unique visited states (SimHash) against samples per
  method, appendix F.3's Figure 8 (`exploration.py`).
Needs numpy, and matplotlib for curves.png only (its Agg canvas: the process-wide backend is
left alone).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hsdjax.train import exploration, goal_space_choices

# Table 1's column order (hsdjax.envs.BENCHMARK_TASKS; not imported, which would load JAX and
# MuJoCo into a report of JSON files).
TASK_ORDER = ("hurdles", "limbo", "hurdles_limbo", "stairs", "gaps", "goal_wall", "pole_balance")
METHODS = {
    "hsd3": "HSD-3",
    "sd": "SD",
    "sd_star": "SD*",
    "hsd_bandit": "HSD-Bandit",
    "sac": "SAC",
    "se": "SE",
}
# Per-run config fields (config.json's "run") that do not change what is learned: runs differing
# only in these pool; any other difference (a preset value, forward shaping, env overrides) is a
# different experiment and is an error to pool.
NOT_EXPERIMENT = ("iterations", "chunk_iterations", "eval_every", "seed")
# SD's default goal space, the full one (`gs.subset_names(...)[-1]`, checked by the tests; not
# imported, as for TASK_ORDER): SD runs on it are the paper's SD, others get rows of their own.
SD_DEFAULT_SPACE = {
    "walker": "height+x+pitch+left_foot+right_foot",
    "humanoid": "x+height+pitch+left_foot+right_foot",
}
METRICS = ("return", "score")
_LISTS = ("return_mean", "score_mean", "return", "score")


def find_runs(paths: Iterable[str | Path]) -> list[Path]:
    """Run directories (with config.json and evaluations.jsonl) at or below `paths`."""
    found: dict[Path, Path] = {}
    for p in map(Path, paths):
        for cfg in sorted(p.rglob("config.json")):
            if (cfg.parent / "evaluations.jsonl").is_file():
                found.setdefault(cfg.parent.resolve(), cfg.parent)
            elif _is_task_run(cfg):  # stopped before its first evaluation (pre-training: none)
                warnings.warn(f"{cfg.parent} has no evaluations.jsonl yet: skipping it",
                              stacklevel=2)  # fmt: skip
    return list(found.values())


def _is_task_run(cfg: Path) -> bool:
    try:
        return "method" in json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError, TypeError):
        return False


def _read_run(run_dir: Path, metric: str) -> dict | None:
    cfg_path, ev_path = run_dir / "config.json", run_dir / "evaluations.jsonl"
    try:
        cfg = json.loads(cfg_path.read_text())
        robot, task, method, runs = (cfg[k] for k in ("robot", "task", "method", "runs"))
        seeds, spaces = [r["seed"] for r in runs], [r.get("goal_space") for r in runs]
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{cfg_path}: needs robot, task, method and runs ({e!r})") from e
    if method not in METHODS:
        raise ValueError(f"{cfg_path}: method {method!r} is not one of {list(METHODS)}")
    if not runs or (method == "sd_star" and None in spaces):
        raise ValueError(f"{cfg_path}: no runs, or an sd_star run without a goal_space")
    by_iter: dict = {}
    lines = ev_path.read_text().splitlines()
    last = max((n for n, line in enumerate(lines, 1) if line.strip()), default=0)
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            if n == last:  # a run killed while writing its last evaluation
                warnings.warn(f"{ev_path}:{n}: skipping a half-written last line", stacklevel=2)
                continue
            raise ValueError(f"{ev_path}:{n}: malformed evaluation line ({e!r})") from e
        try:
            samples, vals = int(rec["samples"]), np.asarray(rec[f"{metric}_mean"], float)
            it = rec["iteration"]
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{ev_path}:{n}: malformed evaluation line ({e!r})") from e
        bad = [
            k
            for k in _LISTS
            if k in rec and not (isinstance(rec[k], list) and len(rec[k]) == len(runs))
        ]
        if bad or vals.shape != (len(runs),):
            raise ValueError(
                f"{ev_path}:{n}: {bad or [f'{metric}_mean']} should have one entry "
                f"per run: {cfg_path.name} lists {len(runs)} runs"
            )
        by_iter[it] = (samples, vals)  # a resumed run logs its iterations again: the last wins
    if not by_iter:
        warnings.warn(f"{ev_path} holds no evaluations yet: skipping {run_dir}", stacklevel=2)
        return None
    rows = sorted(by_iter.values(), key=lambda r: r[0])
    return {
        "dir": run_dir,
        "robot": robot,
        "task": task,
        "method": method,
        "seeds": seeds,
        "spaces": spaces,
        "skill_label": skill_label(cfg.get("skill")),
        # The skill by content (downstream writes its digest; older runs have none), not by path:
        # a skill moved or copied elsewhere is the same skill.
        "experiment": {
            **{k: v for k, v in (cfg.get("run") or {}).items() if k not in NOT_EXPERIMENT},
            **({"skill_digest": cfg["skill_digest"]} if "skill_digest" in cfg else {}),
        },
        "samples": np.array([r[0] for r in rows]),
        "values": np.stack([r[1] for r in rows]),
    }


def _row_key(method: str, robot: str, space: str | None) -> str:
    """The table row of a run: its method, or "method:goal spaces" where it was restricted to
    goal spaces other than the method's default (SD's full one; all for HSD-3, HSD-Bandit)."""
    if space is None or (method == "sd" and space == SD_DEFAULT_SPACE.get(robot)):
        return method
    return f"{method}:{space}"


def _row_label(key: str) -> str:
    key, _, skill = key.partition("@")  # "sd@single": SD with the skill named "single"
    method, _, space = key.partition(":")  # "x|pitch": HSD-3's restriction to x and pitch
    label = f"{METHODS[method]} ({space.replace('|', ', ')})" if space else METHODS[method]
    return f"{label} [{skill}]" if skill else label


def _row_order(keys: Iterable[str]) -> list[str]:
    """Rows in METHODS' order, a method's default row before its restricted ones."""
    rank = {m: i for i, m in enumerate(METHODS)}
    method = lambda k: k.partition("@")[0].partition(":")[0]  # noqa: E731
    return sorted(set(keys), key=lambda k: (rank[method(k)], ":" in k, k))


def _dir_row(run: dict, by_skill: bool) -> str:
    """The table row of a directory's runs as one (SD*'s sweep of goal spaces: "sd_star")."""
    if run["method"] == "sd_star":
        return "sd_star"
    label = f"@{run['skill_label']}" if by_skill and run["skill_label"] else ""
    return _row_key(run["method"], run["robot"], run["spaces"][0]) + label


def skill_label(skill: str | None) -> str | None:
    """A skill's name in a row label: its directory, or the run directory holding its skill/
    (".../walker_single/skill" -> "walker_single")."""
    if not skill:
        return None
    path = Path(skill)
    return path.parent.name if path.name == "skill" and path.parent.name else path.name


def _f(x) -> float | None:
    return float(x) if math.isfinite(x) else None


def _common_samples(key: tuple, segs: list[tuple]) -> np.ndarray:
    """The evaluation `samples` values all directories of one group have, sorted."""
    common = set.intersection(*(set(s.tolist()) for _, s, _, _ in segs))
    if not common:
        raise ValueError(
            f"{'/'.join(map(str, key[:3]))}: the directories "
            f"{[str(d) for d, *_ in segs]} share no evaluation `samples` value, "
            "so their seeds cannot be pooled"
        )
    return np.array(sorted(common))


def _pool(key: tuple, segs: list[tuple], at_samples: float | None) -> dict:
    """Seeds of one group, from one or more directories, on the samples all of them have."""
    xs = _common_samples(key, segs)
    vals = np.concatenate([v[np.searchsorted(s, xs)] for _, s, v, _ in segs], axis=1)
    mean, std = vals.mean(axis=1), vals.std(axis=1)  # ddof=0, as the table's footnote says
    i = len(xs) - 1 if at_samples is None else int(np.argmin(np.abs(xs - at_samples)))
    seeds = [seed for *_, ss in segs for seed in ss]
    # Directories that ended at different samples pool at the last samples they all have: the
    # later evaluations of the longer ones are left out, and the cell says where it is from.
    cut = at_samples is None and max(int(s[-1]) for _, s, _, _ in segs) > xs[-1]
    if cut:
        warnings.warn(
            f"{'/'.join(map(str, key[:3]))}: pooled at {int(xs[-1])} samples, the last "
            f"evaluation all of {[str(d) for d, *_ in segs]} have (some ran longer)",
            stacklevel=3,
        )
    return {
        "final_mean": _f(mean[i]),
        "final_std": _f(std[i]),
        "seeds": seeds,
        "n": len(seeds),
        "samples": int(xs[i]),
        "pooled_short": bool(cut),
        "dirs": sorted({str(d) for d, *_ in segs}),
        "curve": {
            "samples": xs.tolist(),
            "mean": [_f(m) for m in mean],
            "std": [_f(s) for s in std],
        },
    }


def _check_poolable(key: tuple, segs: list[tuple], experiment: dict[Path, dict]) -> None:
    """The directories of one (robot, task, method) group must hold one experiment, and each
    seed once: pooled otherwise, a shaped and an unshaped SAC, or a run and its copy, would
    make one row."""
    name = "/".join(map(str, key[:3]))
    first_dir, first = segs[0][0], experiment[segs[0][0]]
    for d, *_ in segs[1:]:
        if (other := experiment[d]) != first:
            fields = sorted(k for k in first.keys() | other.keys() if first.get(k) != other.get(k))
            raise ValueError(
                f"{name}: {first_dir} and {d} are different experiments (config fields "
                f"{fields} differ), so their seeds cannot be pooled; report them separately"
                + (
                    " or with by_skill (--by-skill), a row per skill"
                    if "skill_digest" in fields
                    else ""
                )
            )
    seen: dict = {}
    for d, *_, seeds in segs:
        for seed in seeds:
            if seed in seen:
                raise ValueError(f"{name}: seed {seed} is in both {seen[seed]} and {d}: one run "
                                 "would count twice (a copied directory?)")  # fmt: skip
            seen[seed] = d


def _rank(stats: dict) -> float:
    return -stats["final_mean"] if stats["final_mean"] is not None else math.inf


def _fmt_samples(x: float) -> str:
    for div, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:.3g}{unit}"
    return f"{x:g}"


def _cell(s: dict, bold: bool = False, with_samples: bool = False) -> str:
    m, sd = s["final_mean"], s["final_std"]
    at = f" at {_fmt_samples(s['samples'])}" if with_samples else ""
    if m is None:
        return f"nan ({s['n']}){at}"  # never bold: NaN is no best
    # three significant digits of the mean, the std to the same decimal place
    d = 3 if m == 0 else min(3, max(0, 2 - math.floor(math.log10(abs(m)))))
    text = f"{m:.{d}f} ± {sd:.{d}f} ({s['n']})"
    return (f"**{text}**" if bold else text) + at


def _table(
    results: dict,
    sweep: dict,
    metric: str,
    at_samples: float | None,
    mixed: dict,
    at_task: dict | None = None,
) -> str:
    """`at_task`: {(robot, task): samples} where each task is reported at its own samples."""
    if at_task:
        when = ("each task at the most samples all its methods reached (in its heading; the "
                "nearest evaluation)")  # fmt: skip
    elif at_samples is None:
        when = "final = last evaluation"
    else:
        when = f"at ~{_fmt_samples(at_samples)} samples (the nearest evaluation)"
    out = [f"Mean evaluation {metric}, {when}; mean ± std across seeds (n seeds).", ""]
    any_uneven = any_far = any_short = False

    def far(s: dict, target: float | None) -> bool:  # no evaluation near the target samples
        return target is not None and abs(s["samples"] - target) > 0.1 * target

    for robot, tasks in results.items():
        target = {t: (at_task or {}).get((robot, t), at_samples) for t in tasks}
        heads = [f"{t} (at {_fmt_samples(target[t])})" if at_task else t for t in tasks]
        out += [
            f"## {robot}",
            "",
            "| Method | " + " | ".join(heads) + " |",
            "|---" * (len(tasks) + 1) + "|",
        ]
        best = {t: min(map(_rank, by_m.values())) for t, by_m in tasks.items()}
        # Runs stopped by a time budget end at different samples: then their finals are not
        # comparable, and each cell of that task says where it was taken.
        uneven = {t: len({s["samples"] for s in by_m.values()}) > 1 for t, by_m in tasks.items()}
        any_uneven = any_uneven or any(uneven.values())
        for m in _row_order(k for by_m in tasks.values() for k in by_m):
            row = {t: by_m.get(m) for t, by_m in tasks.items()}
            present = [(t, s) for t, s in row.items() if s is not None]
            any_far = any_far or any(far(s, target[t]) for t, s in present)
            any_short = any_short or any(s["pooled_short"] for _, s in present)
            cells = [
                "–"
                if s is None
                else _cell(
                    s,
                    _rank(s) == best[t] < math.inf,
                    uneven[t] or far(s, target[t]) or s["pooled_short"],
                )
                for t, s in row.items()
            ]
            out.append(f"| {_row_label(m)} | " + " | ".join(cells) + " |")
        for task, entries in sweep.get(robot, {}).items():
            out += [
                "",
                f"### SD* sweep: {robot} {task}",
                "",
                f"| Goal space | final {metric} |",
                "|---|---|",
            ]
            out += [f"| {e['goal_space']} | {_cell(e, i == 0)} |" for i, e in enumerate(entries)]
        out.append("")
    out.append(
        "std: population standard deviation (ddof=0) across seeds; n: number of seeds. "
        "SD*: the goal space with the best final mean in its sweep (bold there)."
    )
    if any_short:
        out.append(
            '\n"at N" also marks seeds pooled from directories that ended at different samples: '
            "the cell is at the last evaluation all of them have (the longer ones ran on)."
        )
    if at_task and (any_uneven or any_far):
        out.append(
            '\n"at N": the environment samples of that evaluation, given where a method has '
            "none at (or within 10% of) its task's samples."
        )
    elif any_uneven and at_samples is None:
        out.append(
            '\n"at N": the environment samples of that evaluation, given where a task\'s '
            "methods ended at different samples (compare them at one with `--at-samples`, "
            "or each task at the samples all its methods reached with `--equal-samples`)."
        )
    elif any_uneven or any_far:
        out.append(
            '\n"at N": the environment samples of the evaluation nearest to '
            f"~{_fmt_samples(at_samples)}, given where a task's methods differ there"
            + (" or where it is more than 10% away (the run ended before)." if any_far else ".")
        )
    if mixed:
        out.append(
            "\nMixed presets in one column (not comparable): "
            + "; ".join(f"{robot}/{task} {names}" for (robot, task), names in mixed.items())
            + "."
        )
    return "\n".join(out) + "\n"


def _plot(results: dict, metric: str, path: Path) -> None:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.ticker import FuncFormatter
    except ImportError as e:
        raise ImportError(
            "curves.png needs matplotlib (pip install matplotlib); "
            "report(..., plot=False) writes the table and summary only"
        ) from e
    panels = [(r, t, by_m) for r, tasks in results.items() for t, by_m in tasks.items()]
    rows = _row_order(k for *_, by_m in panels for k in by_m)  # one colour per row everywhere
    ncols = min(4, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig = Figure(figsize=(4 * ncols, 3.2 * nrows + 0.7))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    legend: dict[str, object] = {}
    for ax, (robot, task, by_m) in zip(axes, panels, strict=False):
        for color, m in enumerate(rows):
            if (s := by_m.get(m)) is None:
                continue
            c = s["curve"]
            x, y = np.array(c["samples"]), np.array(c["mean"], float)
            sd = np.array(c["std"], float)
            (line,) = ax.plot(x, y, color=f"C{color}", lw=1.5, marker="o" if len(x) < 3 else None)
            ax.fill_between(x, y - sd, y + sd, color=f"C{color}", alpha=0.2, lw=0)
            legend.setdefault(_row_label(m), line)
            if m == "sd_star":  # its goal space differs per panel, so it gets its own legend
                ax.legend([line], [f"SD* ({s['goal_space']})"], fontsize=7, loc="best")
        ax.set_title(f"{robot}: {task}")
        ax.set_xlabel("environment samples")
        ax.set_ylabel(metric)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: _fmt_samples(v)))
        ax.grid(alpha=0.3)
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    order = [_row_label(m) for m in rows if _row_label(m) in legend]
    fig.legend(
        [legend[d] for d in order], order, loc="lower center", ncol=len(order), frameon=False
    )
    fig.tight_layout(rect=(0, 0.6 / (3.2 * nrows + 0.7), 1, 1))
    fig.savefig(path, dpi=110)


def report(
    paths: str | Path | Iterable[str | Path],
    out_dir: str | Path,
    metric: str = "return",
    at_samples: float | None = None,
    *,
    equal_samples: bool = False,
    by_skill: bool = False,
    plot: bool = True,
) -> dict:
    """Writes table.md, summary.json and (with `plot`) curves.png to out_dir for the runs at or
    below `paths`; "final" is the last evaluation, or the one whose samples are nearest to
    `at_samples`, or with `equal_samples` the one nearest to the most samples that every method
    (every group) of its task reached, per task: what compares runs that time budgets stopped
    at different samples. With `by_skill` a method's runs with different skills are rows of their
    own, named by `skill_label` (e.g. appendix F.2's single- against multi-task skill).
    Returns {"table", "curves", "summary": paths (curves None without plot), "choices":
    goal_space_choices.json, "unique_states": unique_states.json (each None without such runs),
    "groups": number of (robot, task, method) groups}."""
    if metric not in METRICS:
        raise ValueError(f"metric {metric!r} is not one of {list(METRICS)}")
    if equal_samples and at_samples is not None:
        raise ValueError(
            f"at_samples={at_samples!r} and equal_samples=True exclude each other: one sample "
            "count for every task, or each task at the samples all its methods reached"
        )
    if at_samples is not None and (
        isinstance(at_samples, bool) or not math.isfinite(at_samples) or at_samples < 0
    ):
        raise ValueError(f"at_samples={at_samples!r} must be a finite number of samples >= 0")
    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise ValueError(f"out_dir {str(out_dir)!r} is a file; the report writes a directory")
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    missing = [str(p) for p in paths if not Path(p).exists()]
    if missing:
        raise ValueError(f"no such file or directory: {missing}")
    runs = [r for d in find_runs(paths) if (r := _read_run(d, metric)) is not None]
    if not runs:
        pretraining = any(
            (cfg.parent / "metrics.jsonl").is_file() and not _is_task_run(cfg)
            for p in paths
            for cfg in Path(p).rglob("config.json")
        )
        hint = (
            " (pre-training runs have none: report takes `hsdjax train` runs)"
            if pretraining
            else ""
        )
        raise ValueError(
            f"no run directories (config.json + evaluations.jsonl with evaluations) "
            f"at or below {[str(p) for p in paths]}{hint}"
        )
    # SD*'s goal spaces are separate groups until the best one is picked
    segs: dict[tuple, list[tuple]] = {}
    for r in runs:
        if r["method"] == "sd_star":  # one group per goal space of the sweep
            groups = [("sd_star", g) for g in r["spaces"]]
        else:
            label = f"@{r['skill_label']}" if by_skill and r["skill_label"] else ""
            groups = [(_row_key(r["method"], r["robot"], g) + label, None) for g in r["spaces"]]
        for group in dict.fromkeys(groups):
            cols = [i for i, g in enumerate(groups) if g == group]
            segs.setdefault((r["robot"], r["task"], *group), []).append(
                (r["dir"], r["samples"], r["values"][:, cols], [r["seeds"][i] for i in cols])
            )
    experiment = {r["dir"]: r["experiment"] for r in runs}
    for key, group in segs.items():
        _check_poolable(key, group, experiment)
    # Methods of one task column may differ in method settings, but a column of a `paper` run
    # beside a `smoke` one (the CLI's default) compares nothing: warn and say so in the table.
    presets: dict[tuple, set] = {}
    for r in runs:
        if (name := r["experiment"].get("preset")) is not None:  # None: no "run" config
            presets.setdefault((r["robot"], r["task"]), set()).add(name)
    mixed = {k: sorted(v) for k, v in presets.items() if len(v) > 1}
    for (robot, task), names in mixed.items():
        warnings.warn(f"{robot}/{task}: runs of different presets {names} in one column",
                      stacklevel=2)  # fmt: skip
    at_task: dict[tuple, float] = {}  # equal_samples: per (robot, task), the least last samples
    if equal_samples:
        for key, group in segs.items():
            last = float(_common_samples(key, group)[-1])
            at_task[key[:2]] = min(at_task.get(key[:2], math.inf), last)
    results: dict[str, dict[str, dict[str, dict]]] = {}
    sweep: dict[str, dict[str, list[dict]]] = {}
    for key, group in segs.items():
        robot, task, method, gs = key
        stats = _pool(key, group, at_task.get(key[:2], at_samples))
        by_m = results.setdefault(robot, {}).setdefault(task, {})
        if method != "sd_star":
            by_m[method] = stats
            continue
        entries = sweep.setdefault(robot, {}).setdefault(task, [])
        entries.append({"goal_space": gs, **stats})
        entries.sort(key=_rank)
        by_m["sd_star"] = entries[0]
    order = {t: i for i, t in enumerate(TASK_ORDER)}  # the paper's columns, not disk order
    results = {
        robot: dict(sorted(tasks.items(), key=lambda kv: order.get(kv[0], len(order))))
        for robot, tasks in results.items()
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table, summary, curves = out_dir / "table.md", out_dir / "summary.json", out_dir / "curves.png"
    table.write_text(_table(results, sweep, metric, at_samples, mixed, at_task))
    summary.write_text(json.dumps({**results, "sd_star_sweep": sweep}, indent=1))
    if plot:  # last, so a missing matplotlib still leaves the table and summary
        _plot(results, metric, curves)
    choices = goal_space_choices.write([r["dir"] for r in runs], out_dir, with_plot=plot)
    row_of = {r["dir"]: _dir_row(r, by_skill) for r in runs}
    unique = exploration.write(list(row_of), out_dir, row_of, _row_label, with_plot=plot)
    return {
        "table": table,
        "curves": curves if plot else None,
        "summary": summary,
        "choices": choices,
        "unique_states": unique,
        "groups": sum(len(by_m) for tasks in results.values() for by_m in tasks.values()),
    }
