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

import contextlib
import json
import math
import sys
import threading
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


# What JAX reports of its compilation through jax.monitoring: tracing, lowering, XLA.
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


class SpanUnion:
    """The length of a union of time spans, added one by one (overlaps counted once)."""

    def __init__(self):
        self.total = 0.0
        self._spans: list[tuple[float, float]] = []  # disjoint

    def add(self, start: float, end: float) -> None:
        if end <= start:
            return
        kept, lo, hi, overlap = [], start, end, 0.0
        for a, b in self._spans:
            if b < start or a > end:
                kept.append((a, b))
            else:  # disjoint spans: their overlaps with [start, end] do not overlap
                overlap += max(0.0, min(b, end) - max(a, start))
                lo, hi = min(lo, a), max(hi, b)
        self.total += (end - start) - overlap
        self._spans = [*kept, (lo, hi)]


class _CompileClock:
    """Seconds this process has spent compiling: the union of JAX's compile spans (a trace
    nested in another counts once)."""

    def __init__(self):
        import jax.monitoring

        self._union = SpanUnion()
        self._lock = threading.Lock()
        self.on_start: Any = None  # called once, as the next compilation starts
        jax.monitoring.register_event_time_span_listener(self._span)
        jax.monitoring.register_scalar_listener(self._started)

    @property
    def total(self) -> float:
        return self._union.total

    def _span(self, event: str, start: float, end: float, **_) -> None:
        if event in COMPILE_EVENTS:
            with self._lock:
                self._union.add(start, end)

    def _started(self, event: str, value: float, **_) -> None:  # a span's start time
        if event in COMPILE_EVENTS and self.on_start is not None:
            announce, self.on_start = self.on_start, None
            announce()


_clock: _CompileClock | None = None


def _compile_clock() -> _CompileClock:
    global _clock
    if _clock is None:
        _clock = _CompileClock()
    return _clock


def compile_seconds() -> float:
    """Seconds of tracing and XLA compilation in this process so far (counted from the first
    call of this, of `compilation_notice` or of a `RunLogger`)."""
    return _compile_clock().total


_notice: dict | None = None  # the run of `compilation_notice`, for its RunLogger


@contextlib.contextmanager
def compilation_notice(label: str = "", stream=None):
    """Around a run's setup and loop (e.g. `pretrain(...)`): prints `label` + "compiling ..."
    when JAX starts compiling, and the run's first progress line is preceded by how long the
    compilation took (`RunLogger`): the silent minute before the first chunk ends, explained."""
    global _notice
    if _notice is not None:  # inside another one (a pipeline's stage): that one says it
        yield _notice
        return
    clock = _compile_clock()  # listening from now
    notice = _notice = {"compile_s": compile_seconds(), "said": False}

    def announce():
        notice["said"] = True
        print(f"{label}compiling (JAX tracing and XLA; no progress until the first chunk "
              "ends) ...", file=stream or sys.stdout, flush=True)  # fmt: skip

    clock.on_start = announce
    try:
        yield notice
    finally:
        _notice, clock.on_start = None, None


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


def run_label(config_json: dict) -> str:
    """ "walker/smoke" for a pre-training run, "walker/hurdles sac (smoke)" for a task run."""
    robot, preset = config_json.get("robot", ""), config_json.get("preset", "")
    if "method" in config_json:
        run = config_json.get("run") if isinstance(config_json.get("run"), dict) else {}
        preset = f" ({run['preset']})" if run.get("preset") else ""
        return f"{robot}/{config_json.get('task', '')} {config_json['method']}{preset}"
    return f"{robot}/{preset}".strip("/")


class RunLogger:
    """Writes records to metrics.jsonl and TensorBoard and prints progress (see module doc)."""

    def __init__(
        self,
        out_dir: str | Path,
        config_json: dict,
        progress: bool = True,
        resumed_at: int | None = None,
        clock=time.perf_counter,
    ):
        """`resumed_at`: the iteration of the checkpoint a resumed run starts from (its later
        records in metrics.jsonl are dropped, and TensorBoard's events past its samples are
        purged)."""
        self._now = clock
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
        self._t0 = self._now()
        self._notice = _notice  # the compilation_notice around this run, if any
        self._last_time, self._last_done = self._t0, 0
        self._last_compile = compile_seconds()
        self._iter_times: list[float] = []  # seconds per iteration, one entry per record
        self._label = run_label(config_json)

    def log(self, record: dict, done_iters: int, total_iters: int) -> None:
        """Appends `record`; `done_iters` of `total_iters` iterations of this call are done."""
        now, compiled = self._now(), compile_seconds()
        rec = _clean(record)
        rec.setdefault("wall_s", now - self._t0)
        if compiled - self._last_compile >= 0.01:  # since the last record
            rec.setdefault("compile_s", compiled - self._last_compile)
        self._metrics.write(json.dumps(rec) + "\n")
        self._metrics.flush()
        step = rec.get("samples")
        step = int(step) if isinstance(step, int | float) else None
        if self._tb is not None:
            for k, v in rec.items():
                if isinstance(v, int | float) and k not in ("samples",):
                    self._tb.add_scalar(k, v, global_step=step)
            self._tb.flush()
        self._update_timing(now, compiled, done_iters)
        if self.progress:
            notice = self._notice
            if notice is not None and notice["said"]:  # once: how long the silence was
                notice["said"] = False
                spent = compiled - notice["compile_s"]
                print(f"{self._prefix()}compiled in {spent:.0f} s", file=sys.stdout, flush=True)
            print(self.progress_line(rec, done_iters, total_iters), file=sys.stdout, flush=True)

    def _prefix(self) -> str:
        return f"[{self._label}] " if self._label else ""

    def _update_timing(self, now: float, compiled: float, done_iters: int) -> None:
        """Seconds per iteration since the last record: evaluation and checkpoints included,
        compilation not (it is done once, not per iteration)."""
        n = done_iters - self._last_done
        if n > 0:
            dt = (now - self._last_time) - (compiled - self._last_compile)
            self._iter_times.append(max(dt, 0.0) / n)
        self._last_time, self._last_done, self._last_compile = now, done_iters, compiled

    def eta_seconds(self, done_iters: int, total_iters: int) -> float:
        """Remaining iterations times the mean time per iteration so far (compilation out)."""
        remaining = max(total_iters - done_iters, 0)
        if remaining == 0:
            return 0.0
        if not self._iter_times:
            return float("nan")
        return remaining * sum(self._iter_times) / len(self._iter_times)

    def progress_line(self, rec: dict, done_iters: int, total_iters: int) -> str:
        it = rec.get("iteration")
        if isinstance(it, int | float):
            total = int(it) - done_iters + total_iters  # absolute: a resumed run started later
            parts = [f"it {int(it)}/{total}"]
        else:
            parts = [f"it {done_iters}/{total_iters}"]
        if total_iters > 0:
            parts[0] += f" ({100.0 * done_iters / total_iters:.0f}%)"
        parts[0] = self._prefix() + parts[0]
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
