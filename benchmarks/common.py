"""Shared helpers for the benchmark scripts: device facts, timing, JSON output."""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import jax

RESULTS = Path(__file__).resolve().parent / "results"


def device_facts() -> dict:
    """The card, library versions and code commit (`hsdjax.train.logging.machine_facts`)."""
    from hsdjax.train.logging import machine_facts

    return machine_facts()


def time_compiled(fn, args, repeats: int = 3) -> tuple[float, float, object]:
    """(compile seconds, median run seconds, last output) of a jitted fn(*args)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    run_s, out = time_runs(compiled, args, repeats)
    return compile_s, run_s, out


def time_runs(compiled, args, repeats: int = 3) -> tuple[float, object]:
    """(median run seconds, last output) of an already compiled function, after a warm-up."""
    out = jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), out


def write_json(name: str, payload: dict, out_dir: Path | None = None) -> Path:
    out_dir = RESULTS if out_dir is None else Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")
    return path


def write_rows(benchmark: str, facts: dict, rows: list[dict], args) -> Path:
    """Writes the rows measured so far (called after each row, so a cut-off run keeps them).

    `args` is the script's argparse namespace; its `name` and `out` choose the file.
    """
    payload = {"benchmark": benchmark, "device": facts, "rows": rows, "settings": vars(args)}
    name = args.name or f"{benchmark}_{facts['platform']}"
    return write_json(name, payload, args.out)
