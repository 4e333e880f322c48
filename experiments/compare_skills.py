"""Side by side: the final evaluations of several pre-training runs, per goal space.

    python experiments/compare_skills.py RUN_DIR... [--out DIR]

Prints a markdown table (success / final distance / controllability / mean squared action for
the five primitive goal spaces, then the means over all goal spaces) and, with --out, writes it
as table.md with comparison.json (every goal space of every run).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

COLUMNS = ("success", "final_distance", "controllability", "action_sq")


def load(run: Path) -> dict:
    final = json.loads((run / "final_evaluation.json").read_text())
    saved = json.loads((run / "config.json").read_text())
    config = saved.get("config", saved)
    rows = {name: {k: final[k][i] for k in COLUMNS if k in final}
            for i, name in enumerate(final["goal_spaces"])}  # fmt: skip
    return {
        "run": run.name,
        "updates": final["iteration"] * config["updates_per_iter"],
        "samples": final["samples"],
        "wall_clock_s": final["wall_clock_s"],
        "lr": config["actor_lr"],
        "ctrl_cost": config["env_overrides"].get("ctrl_cost", "default"),
        "per_goal_space": rows,
    }


def table(runs: list[dict], primitives: int = 5) -> str:
    names = list(runs[0]["per_goal_space"])
    head = "| goal space | " + " | ".join(r["run"] for r in runs) + " |"
    lines = [head, "|" + "---|" * (len(runs) + 1)]
    cell_format = "{success:.2f} / {final_distance:.2f} / {controllability:.2f} / {action_sq:.3f}"
    for name in names[:primitives]:
        lines.append(
            f"| {name} | "
            + " | ".join(cell_format.format(**r["per_goal_space"][name]) for r in runs)
            + " |"
        )
    means = []
    for r in runs:
        rows = r["per_goal_space"].values()
        means.append({k: sum(v[k] for v in rows) / len(rows) for k in COLUMNS})
    lines.append(
        "| mean of all " + str(len(names)) + " | "
        + " | ".join(cell_format.format(**m) for m in means) + " |"
    )  # fmt: skip
    lines.append(
        "| updates (samples) | "
        + " | ".join(f"{r['updates']:,} ({r['samples']:,})" for r in runs) + " |"
    )  # fmt: skip
    return (
        "\n".join(lines)
        + "\n\nCells: success / final distance / controllability / mean squared action.\n"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    runs = [load(Path(r)) for r in args.runs]
    text = table(runs)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(text)
        (out / "comparison.json").write_text(json.dumps(runs, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
