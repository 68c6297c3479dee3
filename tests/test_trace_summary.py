"""`experiments.diagnostics.trace_summary`: kernels summed by trace line and name, and a real trace on CPU."""

import jax
import jax.numpy as jnp
import pytest

from experiments.diagnostics import trace_summary


def gpu_like_events():
    meta = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
            {"ph": "M", "pid": 7, "name": "process_name", "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "pid": 7, "tid": 1, "name": "thread_name", "args": {"name": "Stream #13(Compute)"}},
            {"ph": "M", "pid": 7, "tid": 2, "name": "thread_name", "args": {"name": "XLA Ops"}}]
    kernels = [{"ph": "X", "pid": 7, "tid": 1, "ts": t, "dur": d, "name": n, "args": {"hlo_op": n}}
               for t, d, n in ((0, 30.0, "gemm_1"), (40, 10.0, "loop_fusion"), (60, 20.0, "gemm_1"))]
    derived = [{"ph": "X", "pid": 7, "tid": 2, "ts": 0, "dur": 60.0, "name": "gemm_1"}]
    host = [{"ph": "X", "pid": 1, "tid": 5, "ts": 0, "dur": 999.0, "name": "PjitFunction"}]
    return meta + kernels + derived + host


def test_stream_kernels_are_summed_and_derived_lines_not_counted_twice():
    summary = trace_summary.summarize(gpu_like_events())
    assert summary["device_processes"] == ["/device:GPU:0"]
    assert summary["kernels"] == 3 and summary["distinct_kernels"] == 2
    assert summary["device_time_s"] == pytest.approx(60e-6)
    first = summary["top"][0]
    assert (first["line"], first["name"], first["count"]) == ("XLA Ops", "gemm_1", 1) or first["total_ms"] == 0.06
    gemm = next(r for r in summary["top"] if r["line"].startswith("Stream") and r["name"] == "gemm_1")
    assert gemm["count"] == 2 and gemm["total_ms"] == pytest.approx(0.05) and gemm["mean_us"] == pytest.approx(25.0)
    assert summary["scopes_ms"] == {"gemm_1": pytest.approx(0.05), "loop_fusion": pytest.approx(0.01)}
    assert summary["lines_ms"] == {"Stream #13(Compute)": pytest.approx(0.06), "XLA Ops": pytest.approx(0.06)}


def test_a_real_trace_on_cpu_is_summarised(tmp_path):
    f = jax.jit(lambda x: jnp.sin(x @ x).sum())
    x = jnp.ones((128, 128))
    f(x).block_until_ready()
    summary = trace_summary.trace_call(lambda: [f(x).block_until_ready() for _ in range(3)], str(tmp_path))
    assert summary["kernels"] > 0 and summary["traced_wall_s"] > 0
    assert (tmp_path / summary["perfetto_trace"]).exists()
    compiled = f.lower(x).compile()
    path = trace_summary.write_hlo(compiled, str(tmp_path / "f.hlo.txt.gz"))
    import gzip
    with gzip.open(path, "rt") as file:
        assert file.read().startswith("HloModule")
