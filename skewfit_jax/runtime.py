"""Process-wide JAX settings the experiment entry points share: precision and compile cache."""

from __future__ import annotations

import concurrent.futures
import contextlib
import importlib.metadata
import os
import platform

import jax
import numpy as np

MATMUL_PRECISIONS = ("highest", "high", "default", "float32", "tensorfloat32", "bfloat16")

# The packages whose versions can move a run's numbers; recorded in every summary.json.
RECORDED_PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "brax", "orbax-checkpoint")


def configure_jax(matmul_precision: str = "highest", compilation_cache_dir: str | None = None) -> dict:
    """Set the default matmul precision and enable the persistent compilation cache.

    "highest" is full float32 on every backend. H100/H200 GPUs otherwise default to
    TF32 matmuls, which has destabilised RL training elsewhere. Returns the settings
    as a dict, for the run's summary.json.
    """
    if matmul_precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision={matmul_precision!r} is not one of {MATMUL_PRECISIONS}")
    jax.config.update("jax_default_matmul_precision", matmul_precision)
    cache_dir = compilation_cache_dir or os.environ.get(
        "SKEWFIT_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "skewfit_jax", "xla")
    )
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return {"matmul_precision": matmul_precision, "compilation_cache_dir": cache_dir, **environment_record()}


def raw_key(seed: int):
    """The key `jax.random.PRNGKey(seed)` makes (threefry2x32: [0, seed] uint32 for 0 <= seed
    < 2**32), as host numpy: no program is compiled to make it."""

    if not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed={seed!r} must be in [0, 2**32)")
    return np.array([0, int(seed)], np.uint32)


def check_matmul_precision(owner: str, name: str, value) -> None:
    """A phase's precision setting: None (the process's, `configure_jax`) or one of
    MATMUL_PRECISIONS; ValueError naming owner.name and the value otherwise."""
    if value is not None and value not in MATMUL_PRECISIONS:
        raise ValueError(f"{owner}.{name}={value!r}: allowed None or one of {MATMUL_PRECISIONS}")


def matmul_precision_scope(precision: str | None):
    """A context in which the matrix products and convolutions JAX traces take `precision`
    (`jax.default_matmul_precision`; it is read when an operation is traced, so the scope
    must hold the tracing of the phase, its gradients included); None: the process's."""
    if precision is None:
        return contextlib.nullcontext()
    if precision not in MATMUL_PRECISIONS:
        raise ValueError(f"precision={precision!r}: allowed None or one of {MATMUL_PRECISIONS}")
    return jax.default_matmul_precision(precision)


def environment_record() -> dict:
    """What ran a program: JAX backend, devices, host CPU, Python and package versions."""
    return {
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "jax_version": jax.__version__,
        "device_kinds": sorted({d.device_kind for d in jax.devices()}),
        "cpu_model": cpu_model(),
        "python_version": platform.python_version(),
        "package_versions": package_versions(),
    }


def cpu_model() -> str:
    """The host CPU's model name (Linux /proc/cpuinfo; else `platform.processor()`), or "unknown"."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_versions(names: tuple[str, ...] = RECORDED_PACKAGES) -> dict[str, str | None]:
    """{distribution name: installed version, or None where it is not installed}."""
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def compile_programs(programs: dict, *args) -> dict:
    """{name: jitted function} -> {name: its compiled executable for `args`}: each is traced
    and lowered in turn (Python), then `compile_lowered`."""
    return compile_lowered({name: program.lower(*args) for name, program in programs.items()})


def compile_lowered(lowered: dict) -> dict:
    """{name: jax Lowered} -> {name: Compiled}, the backend compiles side by side in threads
    (XLA releases the GIL while it compiles)."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, len(lowered))) as pool:
        futures = {name: pool.submit(program.compile) for name, program in lowered.items()}
        return {name: future.result() for name, future in futures.items()}


# jax.monitoring's duration events of one program's way to an executable: Python tracing to a
# jaxpr, lowering to StableHLO, and the backend compile (a read of the persistent cache on a hit).
COMPILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
                  "/jax/core/compile/backend_compile_duration": "compile_s"}


class CompileLog:
    """Every program JAX traces, lowers and compiles in this process while the log is open.

        with runtime.CompileLog() as log:
            ...
        log.summary()  # {"programs", "trace_s", "lower_s", "compile_s", "by_function": [...]}

    `programs` counts backend compiles (persistent-cache hits included: their `compile_s` is
    the read); JAX's own small programs (array creation, dtype conversion) count too.
    """

    def __init__(self):
        self.events: list[tuple[str, str, float]] = []  # (stage, function name, seconds)

    def _listen(self, event: str, duration: float, **kwargs) -> None:
        if event in COMPILE_EVENTS:
            name = str(kwargs.get("fun_name", "?"))
            self.events.append((COMPILE_EVENTS[event], name.removeprefix("jit(").removesuffix(")"), duration))

    def __enter__(self) -> CompileLog:
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc) -> None:
        jax.monitoring.unregister_event_duration_listener(self._listen)

    def summary(self, top: int = 10) -> dict:
        """Totals per stage, and the `top` functions by compile time: [{"name", "compiles", "compile_s"}]."""
        totals = {stage: 0.0 for stage in COMPILE_EVENTS.values()}
        per_function: dict[str, list] = {}
        for stage, name, seconds in self.events:
            totals[stage] += seconds
            if stage == "compile_s":
                entry = per_function.setdefault(name, [0, 0.0])
                entry[0] += 1
                entry[1] += seconds
        ranked = sorted(per_function.items(), key=lambda item: -item[1][1])[:top]
        return {"programs": sum(count for count, _ in per_function.values()), **totals,
                "by_function": [{"name": name, "compiles": count, "compile_s": seconds}
                                for name, (count, seconds) in ranked]}
