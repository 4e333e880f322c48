"""Run logging: config.json, metrics.jsonl, TensorBoard scalars and one progress line per record.

    out_dir/config.json     the run's configuration, written when the logger is created
    out_dir/metrics.jsonl   one JSON object per record (appended: a resumed run adds to it,
                            after dropping the records past its checkpoint)
    out_dir/tb/             TensorBoard event files (tensorboardX), step = record["samples"]; a
                            resumed run's file hides (purges) the events past its checkpoint

Numbers in metrics.jsonl are floats (ints stay ints); a non-finite value is written as null so
every line is strict JSON. A missing key never raises: the progress line shows what is there.
"""

from __future__ import annotations

import json
import math
import sys
import time
import warnings
from pathlib import Path
from typing import Any

# (record key, label in the progress line)
PROGRESS_METRICS = (
    ("learn/critic_loss", "critic"),
    ("train/reward_per_step", "rew/step"),
    ("eval/success_mean", "success"),
    ("eval/controllability_mean", "ctrl"),
)


def _number(v: Any) -> float | int | None:
    """A JSON-safe number: ints (not bools) stay ints, the rest float, non-finite -> None."""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, int):
        return v
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _clean(record: dict) -> dict:
    out = {}
    for k, v in record.items():
        if isinstance(v, str):
            out[str(k)] = v
        else:
            out[str(k)] = _number(v)
    return out


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _si(x: float) -> str:
    for scale, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.3g}{suffix}"
    return f"{x:.3g}"


def machine_facts() -> dict:
    """Where a result was measured: the accelerator, the library versions and, in a git
    checkout, the commit of this code (with "+dirty" for uncommitted changes). Written beside
    every final evaluation and benchmark row, so that a number names its card and code."""
    import platform
    import subprocess

    import flax
    import jax
    import mujoco

    dev = jax.devices()[0]
    facts = {
        "platform": dev.platform, "device_kind": dev.device_kind,
        "device_count": jax.device_count(), "python": platform.python_version(),
        "jax": jax.__version__, "mujoco": mujoco.__version__, "flax": flax.__version__,
    }  # fmt: skip
    here = Path(__file__).resolve().parent

    def output(*cmd: str) -> str | None:  # a command's stdout, None where it fails
        try:
            out = subprocess.run(cmd, cwd=here, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    # Only this repository's commit: an installed copy may sit inside another project's checkout.
    top = output("git", "rev-parse", "--show-toplevel")
    if top and Path(top).resolve() == here.parents[1]:
        commit = output("git", "rev-parse", "HEAD")
        dirty = output("git", "status", "--porcelain", "--untracked-files=no")  # tracked changes
        facts["commit"] = f"{commit}+dirty" if dirty else commit
    if dev.platform == "gpu":
        smi = output("nvidia-smi", "--query-gpu=name,driver_version,memory.total",
                     "--format=csv,noheader")  # fmt: skip
        if smi is not None:
            facts["nvidia_smi"] = smi
    return facts


def drop_records_after(path: str | Path, iteration: int) -> None:
    """Rewrites a JSONL log without its records past `iteration` (and a half-written last line):
    a run resumed from a checkpoint repeats the iterations it logged after that checkpoint, which
    would otherwise be in the file twice. Lines without an iteration are kept."""
    path = Path(path)
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # killed mid-write
        it = rec.get("iteration") if isinstance(rec, dict) else None
        if not isinstance(it, int) or it <= iteration:
            kept.append(line + "\n")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(kept))
    tmp.replace(path)


def _last_samples(path: Path) -> int:
    """The most samples of a JSONL log's records (0 for none): a resumed run's TensorBoard step."""
    last = 0
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        samples = rec.get("samples") if isinstance(rec, dict) else None
        if isinstance(samples, int | float) and not isinstance(samples, bool):
            last = max(last, int(samples))
    return last


class RunLogger:
    """Writes records to metrics.jsonl and TensorBoard and prints progress (see module doc)."""

    def __init__(
        self,
        out_dir: str | Path,
        config_json: dict,
        progress: bool = True,
        resumed_at: int | None = None,
    ):
        """`resumed_at`: the iteration of the checkpoint a resumed run starts from (its later
        records in metrics.jsonl are dropped, and TensorBoard's events past its samples are
        purged)."""
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.progress = progress
        (self.out_dir / "config.json").write_text(json.dumps(config_json, indent=1, default=str))
        purge_step = None
        if resumed_at is not None:
            drop_records_after(self.out_dir / "metrics.jsonl", resumed_at)
            # TensorBoard hides the events at or after a restart's step: those past the
            # checkpoint's samples, which the resumed run logs again.
            purge_step = _last_samples(self.out_dir / "metrics.jsonl") + 1
        self._metrics = open(self.out_dir / "metrics.jsonl", "a")  # noqa: SIM115
        self._tb = None
        try:
            from tensorboardX import SummaryWriter

            # A resume's own file name: tensorboardX names files by the second, and one opened
            # in the same second would overwrite the first (TensorBoard reads them in name order).
            suffix = "" if resumed_at is None else f".resumed-at-{resumed_at:012d}"
            self._tb = SummaryWriter(str(self.out_dir / "tb"), purge_step=purge_step,
                                     filename_suffix=suffix)  # fmt: skip
        except ImportError:
            warnings.warn("tensorboardX is not installed: no TensorBoard logs", stacklevel=2)
        self._t0 = time.perf_counter()
        self._last_time: float | None = None
        self._last_done: int | None = None
        self._iter_times: list[float] = []  # seconds per iteration, one entry per record
        self._label = f"{config_json.get('robot', '')}/{config_json.get('preset', '')}".strip("/")

    def log(self, record: dict, done_iters: int, total_iters: int) -> None:
        """Appends `record`; `done_iters` of `total_iters` iterations of this call are done."""
        now = time.perf_counter()
        rec = _clean(record)
        rec.setdefault("wall_s", now - self._t0)
        self._metrics.write(json.dumps(rec) + "\n")
        self._metrics.flush()
        step = rec.get("samples")
        step = int(step) if isinstance(step, int | float) else None
        if self._tb is not None:
            for k, v in rec.items():
                if isinstance(v, int | float) and k not in ("samples",):
                    self._tb.add_scalar(k, v, global_step=step)
            self._tb.flush()
        self._update_timing(rec, now, done_iters)
        if self.progress:
            print(self.progress_line(rec, done_iters, total_iters), file=sys.stdout, flush=True)

    def _update_timing(self, rec: dict, now: float, done_iters: int) -> None:
        prev_done = self._last_done if self._last_done is not None else 0
        n = done_iters - prev_done
        if n > 0:
            if self._last_time is None:
                # The first chunk includes compilation: use its own run time, not the wall time.
                chunk_s = rec.get("chunk_s")
                dt = chunk_s if isinstance(chunk_s, int | float) else now - self._t0
            else:
                dt = now - self._last_time  # includes evaluation and checkpointing
            self._iter_times.append(dt / n)
        self._last_time, self._last_done = now, done_iters

    def eta_seconds(self, done_iters: int, total_iters: int) -> float:
        """Remaining iterations times the mean time per iteration so far (first chunk excluded
        once there are others: it holds the compilation)."""
        times = self._iter_times[1:] or self._iter_times
        if not times:
            return float("nan")
        return max(total_iters - done_iters, 0) * sum(times) / len(times)

    def progress_line(self, rec: dict, done_iters: int, total_iters: int) -> str:
        it = rec.get("iteration")
        if isinstance(it, int | float):
            total = int(it) - done_iters + total_iters  # absolute: a resumed run started later
            parts = [f"it {int(it)}/{total}"]
        else:
            parts = [f"it {done_iters}/{total_iters}"]
        if total_iters > 0:
            parts[0] += f" ({100.0 * done_iters / total_iters:.0f}%)"
        if self._label:
            parts[0] = f"[{self._label}] {parts[0]}"
        for key, fmt in (
            ("samples", lambda v: f"{_si(v)} samples"),
            ("env_steps_per_s", lambda v: f"{_si(v)} env steps/s"),
            ("updates_per_s", lambda v: f"{_si(v)} upd/s"),
        ):
            v = rec.get(key)
            if isinstance(v, int | float):
                parts.append(fmt(v))
        parts.append(f"ETA {format_duration(self.eta_seconds(done_iters, total_iters))}")
        for key, label in PROGRESS_METRICS:
            if key in rec:
                v = rec[key]
                parts.append(f"{label} {v:.4g}" if isinstance(v, int | float) else f"{label} nan")
        return " | ".join(parts)

    def close(self) -> None:
        if not self._metrics.closed:
            self._metrics.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
