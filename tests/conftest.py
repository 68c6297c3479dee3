"""Test-session settings.

XLA's CPU backend is asked for LLVM optimisation level 0: most of the suite's time is
compilation of programs that then run for a fraction of a second, and level 0 compiles
~20 % faster. It changes how the compiled code is optimised, not what it computes (no
fast-math either way); the experiments themselves run with XLA's defaults. Set
SKEWFIT_TEST_XLA_DEFAULTS=1 to run the tests with the defaults too.

The persistent compilation cache is on from the start of the session, in the directory
the experiments use (SKEWFIT_JAX_CACHE, else ~/.cache/skewfit_jax/xla), so a program that
several tests build (Door's evaluation goals, a quick preset's chunk) compiles once; its
keys hold the XLA flags, so the tests' level-0 programs never stand in for a run's.
"""

import os

if not os.environ.get("SKEWFIT_TEST_XLA_DEFAULTS"):
    flag = "--xla_backend_optimization_level=0"
    if flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()

os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo's renderer without a display (envs_mjx.host)

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads them when it starts)

jax.config.update("jax_compilation_cache_dir", os.environ.get(
    "SKEWFIT_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "skewfit_jax", "xla")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
