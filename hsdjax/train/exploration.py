"""Unique visited states against samples per method (appendix F.3, Figure 8), from training logs.

Every task run logs `train/unique_states` (the SimHash count of `hsdjax.simhash`, averaged over
the directory's vmapped runs) with each chunk's metrics. Per (robot, task, method) the report
pools directories on the samples they all logged, weighting each by its number of runs.
Pure numpy and JSON, like the report.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

KEY = "train/unique_states"


def _series(run_dir: Path) -> dict[int, float]:
    out: dict[int, float] = {}
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # a half-written last line
            continue
        if KEY in rec and "samples" in rec:
            out[int(rec["samples"])] = float(rec[KEY])  # a resumed run's repeat: the last wins
    return out


def collect(run_dirs: list[Path], row_of: dict[Path, str] | None = None) -> dict:
    """{robot: {task: {row: {"samples", "mean"}}}}; `row_of` names a directory's row (default
    its method)."""
    groups: dict[tuple, list[tuple[dict[int, float], int]]] = {}
    for run_dir in run_dirs:
        cfg = json.loads((run_dir / "config.json").read_text())
        series = _series(run_dir)
        if not series:
            continue
        row = (row_of or {}).get(run_dir, cfg.get("method"))
        key = (cfg.get("robot"), cfg.get("task"), row)
        groups.setdefault(key, []).append((series, len(cfg.get("runs") or [None])))
    out: dict = {}
    for (robot, task, row), members in sorted(groups.items(), key=lambda kv: str(kv[0])):
        common = sorted(set.intersection(*(set(s) for s, _ in members)))
        if not common:
            continue
        weights = np.array([n for _, n in members], float)
        values = np.array([[s[x] for x in common] for s, _ in members])
        mean = weights @ values / weights.sum()
        out.setdefault(robot, {}).setdefault(task, {})[row] = {
            "samples": common,
            "mean": [round(float(v), 2) for v in mean],
        }
    return out


def plot(curves: dict, path: Path, label=lambda row: row) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [(r, t, rows) for r, tasks in curves.items() for t, rows in tasks.items()]
    ncols = min(4, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig = Figure(figsize=(4 * ncols, 3.2 * nrows))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (robot, task, rows) in zip(axes, panels, strict=False):
        for k, (row, c) in enumerate(sorted(rows.items())):
            ax.plot(c["samples"], c["mean"], color=f"C{k}", lw=1.5, label=label(row))
        ax.set_title(f"{robot}: {task}")
        ax.set_xlabel("environment samples")
        ax.set_ylabel("unique SimHash codes")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write(
    run_dirs: list[Path], out_dir: Path, row_of: dict[Path, str] | None = None,
    label=lambda row: row, with_plot: bool = True,
) -> Path | None:  # fmt: skip
    """unique_states.json (and .png) in out_dir, or None when no run logged the count."""
    curves = collect(run_dirs, row_of)
    if not curves:
        return None
    path = out_dir / "unique_states.json"
    path.write_text(json.dumps(curves, indent=1))
    if with_plot:
        plot(curves, out_dir / "unique_states.png", label)
    return path
