"""A compiled program's kernels: one call traced with `jax.profiler`, their time summed per kernel.

    summary = trace_call(lambda: run_chunk(carry), out_dir)

writes `out_dir/trace/` (the profiler's files, openable in Perfetto or TensorBoard's profile
plugin) and returns, from the Perfetto trace, the device's events grouped by name: how many
launches, their total and mean time, and the share of the traced wall time the device was
busy. Kernels are the events of the trace's device processes ("/device:GPU:0" and the like);
on a CPU backend, with no device process, the events XLA tags with an HLO op are summed
instead (nested ones too, so there the busy time can exceed the wall time), which keeps the
summary testable on CPU.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import time

import jax


def trace_call(call, out_dir: str, top: int = 150) -> dict:
    """Runs `call()` (which must block until its outputs are ready) once under the profiler and
    returns `summarize(perfetto_trace)` with the traced wall time added."""
    trace_dir = os.path.join(out_dir, "trace")
    start = time.perf_counter()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        call()
    wall_s = time.perf_counter() - start
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not paths:
        raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(paths[-1], "rt") as f:
        events = json.load(f)["traceEvents"]
    summary = summarize(events, top)
    summary["traced_wall_s"] = wall_s
    summary["device_busy_fraction"] = summary["device_time_s"] / wall_s if wall_s > 0 else None
    summary["perfetto_trace"] = os.path.relpath(paths[-1], out_dir)
    return summary


SCOPE_KEYS = ("tf_op", "name_stack", "long_name", "hlo_op")  # where a kernel's JAX name stack may be


def write_hlo(compiled, path: str) -> str:
    """Writes the compiled program's optimized HLO (gzipped text) to `path`: the kernels' names in
    a trace are its instruction names, and each instruction's metadata names the JAX operation and
    source line it came from. Returns `path`."""
    with gzip.open(path, "wt") as f:
        f.write(compiled.as_text())
    return path


def summarize(events: list[dict], top: int = 60, scope_depth: int = 6) -> dict:
    """{"device_processes", "lines_ms", "kernels", "distinct_kernels", "device_time_s",
    "top": [{"line", "name", "count", "total_ms", "mean_us"}]} over the complete ("X") events of
    the device processes (the HLO-tagged events where no device process exists), grouped by trace
    line and event name, largest total first, `top` rows (each with its first event's args), and
    "scopes_ms": the stream kernels' time summed by the first `scope_depth` parts of their JAX
    name stack where the trace gives one."""
    process_names = {e["pid"]: e["args"]["name"] for e in events
                     if e.get("ph") == "M" and e.get("name") == "process_name"}
    thread_names = {(e["pid"], e.get("tid")): e["args"]["name"] for e in events
                    if e.get("ph") == "M" and e.get("name") == "thread_name"}
    device_pids = {pid for pid, name in process_names.items() if name.startswith("/device:")}
    if device_pids:
        keep = lambda e: e["pid"] in device_pids
    else:
        keep = lambda e: "hlo_op" in e.get("args", {})  # XLA's CPU runtime tags each op it runs
    totals = collections.defaultdict(float)
    counts = collections.Counter()
    sample_args = {}
    scopes = collections.defaultdict(float)
    for event in events:
        if event.get("ph") == "X" and keep(event):
            line = thread_names.get((event["pid"], event.get("tid")), "")
            key = (line, event["name"])
            totals[key] += float(event.get("dur", 0.0))
            counts[key] += 1
            args = event.get("args", {})
            sample_args.setdefault(key, {k: str(v)[:300] for k, v in args.items()})
            scope = next((str(args[k]) for k in SCOPE_KEYS if k in args), "")
            if scope and line.startswith("Stream"):
                scopes["/".join(scope.split("/")[:scope_depth])] += float(event.get("dur", 0.0))
    per_line = collections.defaultdict(float)
    for (line, _), total in totals.items():
        per_line[line] += total
    # a GPU process has one line per stream ("Stream #7(...)") and derived lines ("XLA Ops",
    # "XLA Modules") that repeat the same time: the busy time is the streams' sum alone
    streams = [line for line in per_line if line.startswith("Stream")] or list(per_line)
    rows = sorted(totals, key=totals.get, reverse=True)[:top]
    return {"device_processes": sorted(process_names[pid] for pid in device_pids),
            "lines_ms": {line: total * 1e-3 for line, total in sorted(per_line.items())},
            "kernels": int(sum(count for (line, _), count in counts.items() if line in streams)),
            "distinct_kernels": len({name for (line, name) in counts if line in streams}),
            "device_time_s": sum(per_line[line] for line in streams) * 1e-6,
            "scopes_ms": {scope: total * 1e-3 for scope, total in
                          sorted(scopes.items(), key=lambda item: item[1], reverse=True)[:top]},
            "top": [{"line": line, "name": name, "count": counts[line, name], "total_ms": totals[line, name] * 1e-3,
                     "mean_us": totals[line, name] / counts[line, name], "args": sample_args[line, name]}
                    for line, name in rows]}
