"""Process-wide JAX settings the experiment entry points share: precision and compile cache."""

from __future__ import annotations

import os

import jax

MATMUL_PRECISIONS = ("highest", "high", "default", "float32", "tensorfloat32", "bfloat16")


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
    return {
        "matmul_precision": matmul_precision,
        "compilation_cache_dir": cache_dir,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "jax_version": jax.__version__,
    }
