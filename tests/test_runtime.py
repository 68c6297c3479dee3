"""The runtime record every summary.json carries: precision, devices, CPU and package versions."""

import importlib.metadata
import json

import jax
import pytest

from skewfit_jax import runtime


def test_configure_jax_records_devices_cpu_and_package_versions(tmp_path):
    old_precision = jax.config.jax_default_matmul_precision
    old_cache = jax.config.jax_compilation_cache_dir
    try:
        settings = runtime.configure_jax("highest", compilation_cache_dir=str(tmp_path))
        assert jax.config.jax_default_matmul_precision == "highest"
    finally:
        jax.config.update("jax_default_matmul_precision", old_precision)
        jax.config.update("jax_compilation_cache_dir", old_cache)
    assert settings["matmul_precision"] == "highest"
    assert settings["compilation_cache_dir"] == str(tmp_path)
    assert settings["backend"] == jax.default_backend()
    assert settings["device_kinds"] == sorted({d.device_kind for d in jax.devices()})
    assert isinstance(settings["cpu_model"], str) and settings["cpu_model"]
    versions = settings["package_versions"]
    assert set(versions) == set(runtime.RECORDED_PACKAGES)
    assert versions["jax"] == jax.__version__
    assert versions["numpy"] == importlib.metadata.version("numpy")
    assert versions["flax"] == importlib.metadata.version("flax")


def test_package_versions_marks_missing_as_none():
    assert runtime.package_versions(("no-such-distribution-skewfit",)) == {"no-such-distribution-skewfit": None}


def test_configure_jax_rejects_unknown_precision():
    with pytest.raises(ValueError, match="matmul_precision='tf16'"):
        runtime.configure_jax("tf16")


def test_environment_record_is_what_configure_jax_adds_to_its_settings(tmp_path):
    old_precision = jax.config.jax_default_matmul_precision
    old_cache = jax.config.jax_compilation_cache_dir
    try:
        settings = runtime.configure_jax("highest", compilation_cache_dir=str(tmp_path))
    finally:
        jax.config.update("jax_default_matmul_precision", old_precision)
        jax.config.update("jax_compilation_cache_dir", old_cache)
    record = runtime.environment_record()
    assert set(settings) == set(record) | {"matmul_precision", "compilation_cache_dir"}
    assert {key: settings[key] for key in record} == record


@pytest.mark.slow
def test_bench_envs_json_carries_the_runtime_record(tmp_path):
    from experiments.diagnostics import bench_envs

    old_precision = jax.config.jax_default_matmul_precision
    try:
        report = bench_envs.main(["--out", str(tmp_path), "--tasks", "pusher", "--batch-sizes", "1",
                                  "--steps", "2", "--repeats", "1"])
    finally:
        jax.config.update("jax_default_matmul_precision", old_precision)
    with open(tmp_path / "bench_envs.json") as f:
        written = json.load(f)
    assert written["runtime"] == report["runtime"]
    assert written["runtime"]["matmul_precision"] == "highest"
    assert written["runtime"]["compilation_cache_dir"] is None
    assert written["runtime"]["package_versions"] == runtime.package_versions()
    assert [row["task"] for row in written["results"]] == ["pusher"]


def test_compile_log_counts_each_program_and_stops_listening_on_exit():
    import jax
    import jax.numpy as jnp

    def scaled(x):
        return jnp.sin(x) * 3.0

    with runtime.CompileLog() as log:
        x3, x4 = jnp.ones(3), jnp.ones(4)  # created inside: JAX's own small programs may count too
        jitted = jax.jit(scaled)
        jitted(x3).block_until_ready()
        jitted(x3).block_until_ready()  # the same shape: no new program
        jitted(x4).block_until_ready()  # a new shape: a second program
    jax.jit(lambda x: x - 1.0)(x3).block_until_ready()  # after exit: not logged
    summary = log.summary(top=100)
    by_name = {entry["name"]: entry for entry in summary["by_function"]}
    assert by_name["scaled"]["compiles"] == 2
    assert "<lambda>" not in by_name
    assert summary["programs"] == sum(entry["compiles"] for entry in summary["by_function"])
    assert summary["compile_s"] >= by_name["scaled"]["compile_s"] > 0
    assert summary["trace_s"] > 0 and summary["lower_s"] > 0


def test_compile_programs_compiles_each_for_the_arguments_side_by_side():
    import jax.numpy as jnp

    programs = {"double": jax.jit(lambda x: 2.0 * x), "total": jax.jit(lambda x: x.sum())}
    with runtime.CompileLog() as log:
        compiled = runtime.compile_programs(programs, jnp.arange(3.0))
    assert list(compiled) == ["double", "total"]
    assert compiled["double"](jnp.arange(3.0)).tolist() == [0.0, 2.0, 4.0]
    assert float(compiled["total"](jnp.arange(3.0))) == 3.0
    with pytest.raises(TypeError):  # compiled for [3] float32 only
        compiled["total"](jnp.arange(4.0))
    compiles = {entry["name"]: entry["compiles"] for entry in log.summary()["by_function"]}
    assert compiles["<lambda>"] == 2  # both compiled, each once
