"""Where the time of the vmapped HSD-3 update goes: GPU kernel time by kernel and by kind.

    python benchmarks/profile_hsd3_update.py --seeds 9 --out OUT     # GPU (the 2-hour target)
    python benchmarks/profile_hsd3_update.py --seeds 2 --updates 2   # CPU: checks the script runs

Compiles the same program as ``hsd3_update.py`` (``--variant``, ``--seeds`` runs vmapped,
``--updates`` updates per call), runs it once to warm up, then traces ``--calls`` calls with
``jax.profiler`` and sums the device events of the trace by kernel (name, HLO op, calls, total
and share of the traced device time), and by kind (matmul, reduction fusion, loop fusion, copy,
other). Written: the JSON of rows (``--top`` kernels) and, beside it, the optimized HLO text
of the program, where each kernel's HLO op can be looked up. On a host with no GPU events the
trace holds only host threads: the rows are then those, with ``"device_events": false``.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_facts, write_rows  # noqa: E402
from hsd3_update import VARIANTS, make_agent, vmapped_inputs  # noqa: E402


def build(variant: str, matmul_dtype, batch: int, updates: int, seeds: int):
    agent = make_agent(variant, matmul_dtype)
    inputs = vmapped_inputs(agent, seeds, updates, batch)
    return jax.jit(jax.vmap(agent.scan_update)).lower(*inputs).compile(), inputs


def kind_of(name: str) -> str:
    lowered = name.lower()
    if any(s in lowered for s in ("gemm", "cublas", "cutlass", "sm90", "xmma", "dot", "matmul")):
        return "matmul"
    if "reduce" in lowered or "reduction" in lowered:
        return "reduction fusion"
    if "copy" in lowered or "transpose" in lowered or "memcpy" in lowered:
        return "copy/transpose"
    if "fusion" in lowered or "loop" in lowered:
        return "loop fusion"
    return "other"


def device_events(trace: dict) -> tuple[list[dict], bool]:
    """The trace's complete events on device streams (or on host threads where there are none)."""
    names = {
        e["pid"]: e.get("args", {}).get("name", "")
        for e in trace.get("traceEvents", [])
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    device_pids = {pid for pid, name in names.items() if "/device:" in name and "CPU" not in name}
    complete = [e for e in trace.get("traceEvents", []) if e.get("ph") == "X" and "dur" in e]
    on_device = [e for e in complete if e["pid"] in device_pids]
    return (on_device, True) if on_device else (complete, False)


def summarize(events: list[dict], calls: int, top: int) -> tuple[list[dict], dict, float, float]:
    by_kernel: dict[tuple[str, str], list[float]] = collections.defaultdict(list)
    for e in events:
        args = e.get("args", {})
        hlo_op = str(args.get("hlo_op", ""))
        by_kernel[(e["name"], hlo_op)].append(float(e["dur"]))
    total_us = sum(sum(d) for d in by_kernel.values())
    rows = []
    for (name, hlo_op), durs in sorted(by_kernel.items(), key=lambda kv: -sum(kv[1])):
        rows.append({
            "kernel": name[:200], "hlo_op": hlo_op, "kind": kind_of(f"{name} {hlo_op}"),
            "calls_per_traced_call": round(len(durs) / calls, 2),
            "us_per_traced_call": round(sum(durs) / calls, 1),
            "share": round(sum(durs) / total_us, 4) if total_us else None,
        })  # fmt: skip
    by_kind: dict[str, float] = collections.defaultdict(float)
    for row in rows:
        by_kind[row["kind"]] += row["share"] or 0.0
    by_kind = {k: round(v, 4) for k, v in sorted(by_kind.items())}
    return rows[:top], by_kind, total_us / calls, sum(map(len, by_kernel.values())) / calls


def main(argv=None) -> None:
    gpu = jax.default_backend() == "gpu"
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--variant", default="factorized", choices=list(VARIANTS))
    p.add_argument("--matmul-dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seeds", type=int, default=9 if gpu else 2)
    p.add_argument("--updates", type=int, default=20 if gpu else 2, help="updates per call")
    p.add_argument("--calls", type=int, default=3, help="calls traced")
    p.add_argument("--top", type=int, default=40)
    p.add_argument("--out", default=None)
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)
    dtype = None if args.matmul_dtype == "float32" else jnp.bfloat16
    compiled, inputs = build(args.variant, dtype, args.batch, args.updates, args.seeds)
    jax.block_until_ready(compiled(*inputs))
    with tempfile.TemporaryDirectory() as log_dir:
        with jax.profiler.trace(log_dir):
            t0 = time.perf_counter()  # inside the trace: not the profiler's start-up
            for _ in range(args.calls):
                jax.block_until_ready(compiled(*inputs))
            wall_s = (time.perf_counter() - t0) / args.calls
        found = sorted(Path(log_dir).glob("plugins/profile/*/*.trace.json.gz"))
        if not found:
            raise SystemExit(f"jax.profiler wrote no trace.json.gz under {log_dir}")
        with gzip.open(found[-1], "rb") as fp:
            trace = json.load(fp)
    events, on_device = device_events(trace)
    rows, by_kind, traced_us, launches = summarize(events, args.calls, args.top)
    per_update_ms = traced_us / 1e3 / args.updates
    print(f"{'device' if on_device else 'host'} time {traced_us / 1e3:.2f} ms per call "
          f"({per_update_ms:.3f} ms per vmapped update, {launches / args.updates:.0f} events), "
          f"wall {wall_s * 1e3:.2f} ms; by kind: {by_kind}", flush=True)  # fmt: skip
    for row in rows[:15]:
        print(f"  {row['share']:6.1%} {row['calls_per_traced_call']:7.1f}x {row['kind']:16s} "
              f"{row['hlo_op'][:40]:40s} {row['kernel'][:70]}")  # fmt: skip
    summary = {
        "kind": "summary", "variant": args.variant, "matmul_dtype": args.matmul_dtype,
        "seeds": args.seeds, "batch_size": args.batch, "updates_per_call": args.updates,
        "device_events": on_device, "traced_ms_per_call": round(traced_us / 1e3, 3),
        "wall_ms_per_call_while_tracing": round(wall_s * 1e3, 3),
        "traced_ms_per_vmapped_update": round(per_update_ms, 4),
        "events_per_vmapped_update": round(launches / args.updates, 1), "share_by_kind": by_kind,
    }  # fmt: skip
    rows = [summary] + [{"kind_row": "kernel", **r} for r in rows]
    path = write_rows("profile_hsd3_update", device_facts(), rows, args)
    hlo = path.with_suffix(".hlo.txt")
    hlo.write_text(compiled.as_text())
    print("wrote", path, "and", hlo)


if __name__ == "__main__":
    main()
