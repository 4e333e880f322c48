"""Learning curves of a pre-training run from its metrics.jsonl (matplotlib, Agg canvas).

`plot_run(run_dir)` draws, against environment samples:
- evaluation success rate per goal space (one thin line each, the mean bold),
- controllability per goal space (same style),
- training reward per step and the critic loss,
and writes the plotted series beside the PNG, under its name (`curves.png` -> `curves.json`).
Runs without evaluation records get only the training panels. Needs matplotlib (the `plot`
extra); uses its Agg canvas directly, so it does not change the process-wide matplotlib backend.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

SUCCESS_PREFIX = "eval_success/"
CONTROLLABILITY_PREFIX = "controllability/"


def read_metrics(run_dir: str | Path) -> list[dict]:
    """Records of metrics.jsonl, one per iteration (the last one written wins: a resumed run
    logs again the iterations after its checkpoint), sorted by samples. Skips unreadable lines
    (a run killed mid-write can leave half a line)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        raise ValueError(
            f"no metrics.jsonl in {run_dir}: not a run directory (of hsdjax pretrain or train)"
        )
    by_iter: dict[Any, dict] = {}
    for n, line in enumerate(path.read_text().splitlines()):
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict):
            by_iter[rec.get("iteration", f"line{n}")] = rec
    return sorted(by_iter.values(), key=lambda r: _num(r.get("samples"), 0.0))


def _num(v: Any, default: float = math.nan) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return default
    return float(v)


def _json_list(xs: list[float]) -> list[float | None]:
    return [x if math.isfinite(x) else None for x in xs]


def _names(records: list[dict], prefix: str) -> list[str]:
    names: dict[str, None] = {}
    for r in records:
        for k in r:
            if k.startswith(prefix):
                names.setdefault(k[len(prefix) :], None)
    return list(names)


def _eval_curves(records: list[dict]) -> dict | None:
    evals = [r for r in records if "eval/success_mean" in r or any(
        k.startswith(SUCCESS_PREFIX) for k in r)]  # fmt: skip
    if not evals:
        return None
    names = _names(evals, SUCCESS_PREFIX)
    ctrl_names = _names(evals, CONTROLLABILITY_PREFIX)

    def per_space(prefix, space_names):
        return {n: [_num(r.get(prefix + n)) for r in evals] for n in space_names}

    def mean(key, series):
        out = []
        for i, r in enumerate(evals):
            v = _num(r.get(key))
            if not math.isfinite(v):
                vals = [s[i] for s in series.values() if math.isfinite(s[i])]
                v = sum(vals) / len(vals) if vals else math.nan
            out.append(v)
        return out

    success = per_space(SUCCESS_PREFIX, names)
    ctrl = per_space(CONTROLLABILITY_PREFIX, ctrl_names)
    return {
        "samples": [_num(r.get("samples")) for r in evals],
        "goal_spaces": names,
        "success": success,
        "success_mean": mean("eval/success_mean", success),
        "controllability": ctrl,
        "controllability_mean": mean("eval/controllability_mean", ctrl),
    }


def _train_curves(records: list[dict]) -> dict:
    return {
        "samples": [_num(r.get("samples")) for r in records],
        "reward_per_step": [_num(r.get("train/reward_per_step")) for r in records],
        "critic_loss": [_num(r.get("learn/critic_loss")) for r in records],
    }


def _heatmap(ax, evals: dict, key: str) -> None:
    """One row per goal space (named), one column per evaluation: the per-space view of the
    paper's Figure 9, readable where 31 overlaid curves are not."""
    names = list(evals[key])
    if not names:
        ax.set_axis_off()
        return
    grid = [[v if math.isfinite(v) else float("nan") for v in evals[key][n]] for n in names]
    image = ax.imshow(grid, aspect="auto", cmap="viridis", vmin=0.0, vmax=1.0,
                      interpolation="nearest")  # fmt: skip
    ax.set_yticks(range(len(names)), names, fontsize=6)
    samples = evals["samples"]
    ticks = sorted({0, len(samples) - 1, *range(0, len(samples), max(1, len(samples) // 6))})
    ax.set_xticks(ticks, [f"{samples[i] / 1e6:.2g}M" for i in ticks], fontsize=7)
    ax.set_xlabel("environment samples at each evaluation")
    ax.set_title(f"{key} per goal space")
    ax.figure.colorbar(image, ax=ax, fraction=0.03, pad=0.01)


def plot_run(run_dir: str | Path, out_png: str | Path | None = None) -> Path:
    """Draws the run's curves to `out_png` (default run_dir/curves.png) and their series to the
    .json of the same name; returns the PNG's path."""
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    run_dir = Path(run_dir)
    records = read_metrics(run_dir)
    if not records:
        raise ValueError(f"{run_dir / 'metrics.jsonl'} holds no records yet")
    out_png = Path(out_png) if out_png is not None else run_dir / "curves.png"
    out_png.parent.mkdir(parents=True, exist_ok=True)
    train, evals = _train_curves(records), _eval_curves(records)

    title = str(run_dir)
    config_path = run_dir / "config.json"
    if config_path.is_file():
        try:
            cfg = json.loads(config_path.read_text())
            title = f"{cfg.get('robot', '?')} / {cfg.get('preset', '?')}: {run_dir.name}"
        except (json.JSONDecodeError, AttributeError):
            pass

    rows = 3 if evals is not None else 1
    heights = [1.0, 1.6, 1.0] if evals is not None else [1.0]
    fig = Figure(figsize=(13, 4.2 * sum(heights) + (1.2 if evals is not None else 0)))
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, 2, squeeze=False, gridspec_kw={"height_ratios": heights})

    if evals is not None:
        cmap = colormaps["turbo"]
        n = max(len(evals["goal_spaces"]), 1)
        colors = {name: cmap(i / max(n - 1, 1)) for i, name in enumerate(evals["goal_spaces"])}
        for ax, key, label in (
            (axes[0, 0], "success", "evaluation success rate"),
            (axes[0, 1], "controllability", "controllability"),
        ):
            for name, ys in evals[key].items():
                ax.plot(evals["samples"], ys, lw=0.7, alpha=0.7, color=colors.get(name, "gray"),
                        label=name, marker="." if len(ys) < 3 else None)  # fmt: skip
            ax.plot(evals["samples"], evals[f"{key}_mean"], lw=2.5, color="black", label="mean",
                    marker="o" if len(evals["samples"]) < 3 else None)  # fmt: skip
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{label} per goal space")
            ax.set_xlabel("environment samples")
            ax.grid(alpha=0.3)
        handles, labels = axes[0, 0].get_legend_handles_labels()
        if handles:
            fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=6, frameon=False)
        for ax, key in ((axes[1, 0], "success"), (axes[1, 1], "controllability")):
            _heatmap(ax, evals, key)

    bottom = axes[rows - 1]
    for ax, key, label in (
        (bottom[0], "reward_per_step", "training reward per step"),
        (bottom[1], "critic_loss", "critic loss"),
    ):
        few = len(train["samples"]) < 3
        ax.plot(train["samples"], train[key], lw=1.2, marker="o" if few else None)
        ax.set_title(label)
        ax.set_xlabel("environment samples")
        ax.grid(alpha=0.3)

    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.09 if evals is not None else 0, 1, 0.97))
    fig.savefig(out_png, dpi=110)

    curves = {
        "run_dir": str(run_dir),
        "png": out_png.name,
        "train": {k: _json_list(v) for k, v in train.items()},
        "eval": None,
    }
    if evals is not None:
        curves["eval"] = {
            "samples": _json_list(evals["samples"]),
            "goal_spaces": evals["goal_spaces"],
            "success": {k: _json_list(v) for k, v in evals["success"].items()},
            "success_mean": _json_list(evals["success_mean"]),
            "controllability": {k: _json_list(v) for k, v in evals["controllability"].items()},
            "controllability_mean": _json_list(evals["controllability_mean"]),
        }
    # Named after the PNG, so that two plots in one folder keep their own series.
    out_png.with_suffix(".json").write_text(json.dumps(curves, indent=1))
    return out_png
