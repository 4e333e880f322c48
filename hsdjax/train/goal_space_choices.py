"""Which goal spaces HSD-3's high level picks over training, from its evaluations.

Every evaluation of a skill method (HSD-3, HSD-Bandit) records the goal space each episode starts
with (`first_goal_space` in evaluations.jsonl, an index into the robot's 31 subsets). Pooled over
seeds and directories per (robot, task, method), the fractions against samples show whether the
high level settles on a few spaces (the paper's Figure 5) or keeps mixing them.
Pure numpy and JSON, like the report (no JAX).
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np

# Primitive order of each robot's goal space, as its full-space name lists them (the report's
# SD_DEFAULT_SPACE, checked against hsdjax.goal_spaces by the tests).
_FULL_SPACE = {
    "walker": "height+x+pitch+left_foot+right_foot",
    "humanoid": "x+height+pitch+left_foot+right_foot",
}
SKILL_METHODS = ("hsd3", "hsd_bandit")


def subset_names(robot: str) -> tuple[str, ...]:
    """The robot's goal-space names in subset-index order: singles first, then pairs, ..."""
    if robot not in _FULL_SPACE:
        raise ValueError(f"robot {robot!r} is not one of {list(_FULL_SPACE)}")
    prims = _FULL_SPACE[robot].split("+")
    return tuple(
        "+".join(c) for k in range(1, len(prims) + 1) for c in itertools.combinations(prims, k)
    )


def collect(run_dirs: list[Path]) -> dict:
    """{robot: {task: {method: {"samples", "spaces", "fraction"}}}}: per evaluation sample
    count, the fraction of evaluation episodes (all seeds) that started in each goal space."""
    counts: dict[tuple, dict[int, np.ndarray]] = {}
    for run_dir in run_dirs:
        cfg = json.loads((run_dir / "config.json").read_text())
        robot, task, method = cfg.get("robot"), cfg.get("task"), cfg.get("method")
        if method not in SKILL_METHODS or robot not in _FULL_SPACE:
            continue
        n = len(subset_names(robot))
        by_samples = counts.setdefault((robot, task, method), {})
        for line in (run_dir / "evaluations.jsonl").read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a half-written last line; the report warns of it
                continue
            if "first_goal_space" not in rec:
                continue
            first = np.asarray(rec["first_goal_space"], int).ravel()
            if first.size and (first.min() < 0 or first.max() >= n):
                raise ValueError(
                    f"{run_dir}/evaluations.jsonl: first_goal_space holds {first.max()}, "
                    f"outside the {robot}'s {n} goal spaces"
                )
            acc = by_samples.setdefault(int(rec["samples"]), np.zeros(n))
            acc += np.bincount(first, minlength=n)
    out: dict = {}
    for (robot, task, method), by_samples in sorted(counts.items()):
        if not by_samples:
            continue
        samples = sorted(by_samples)
        mat = np.stack([by_samples[s] for s in samples])
        frac = mat / np.maximum(mat.sum(axis=1, keepdims=True), 1)
        out.setdefault(robot, {}).setdefault(task, {})[method] = {
            "samples": samples,
            "spaces": list(subset_names(robot)),
            "fraction": np.round(frac, 4).tolist(),
        }
    return out


def plot(choices: dict, path: Path, top: int = 6) -> None:
    """Stacked fractions of the `top` most chosen goal spaces (the rest as "other"), one panel
    per (robot, task, method)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [
        (r, t, m, c) for r, tasks in choices.items() for t, ms in tasks.items()
        for m, c in ms.items()
    ]  # fmt: skip
    ncols = min(4, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig = Figure(figsize=(4.2 * ncols, 4.6 * nrows))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (robot, task, method, c) in zip(axes, panels, strict=False):
        frac = np.asarray(c["fraction"], float)
        order = np.argsort(-frac.sum(axis=0), kind="stable")[:top]
        keep = [i for i in order if frac[:, i].sum() > 0]
        stack = [frac[:, i] for i in keep] + [1 - frac[:, keep].sum(axis=1)]
        labels = [c["spaces"][i] for i in keep] + ["other"]
        x = np.asarray(c["samples"], float)
        if len(x) == 1:  # one evaluation: a bar, not an area
            bottom = 0.0
            for k, (y, lab) in enumerate(zip(stack, labels, strict=True)):
                ax.bar([0], y, bottom=bottom, color=f"C{k}", label=lab)
                bottom += y[0]
            ax.set_xticks([0], [f"{int(x[0]):,}"])
        else:
            ax.stackplot(x, *stack, labels=labels, colors=[f"C{k}" for k in range(len(stack))])
        ax.set_ylim(0, 1)
        ax.set_title(f"{robot}: {task} ({method})", fontsize=9)
        ax.set_xlabel("environment samples")
        ax.set_ylabel("first goal space, fraction")
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=2,
                  frameon=False)  # fmt: skip
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write(run_dirs: list[Path], out_dir: Path, with_plot: bool = True) -> Path | None:
    """goal_space_choices.json (and .png) in out_dir, or None when no run recorded choices."""
    choices = collect(run_dirs)
    if not choices:
        return None
    path = out_dir / "goal_space_choices.json"
    path.write_text(json.dumps(choices, indent=1))
    if with_plot:
        plot(choices, out_dir / "goal_space_choices.png")
    return path
