"""Test-session settings.

XLA's CPU backend is asked for LLVM optimisation level 0: most of the suite's time is
compilation of programs that then run for a fraction of a second, and level 0 compiles
~20 % faster. It changes how the compiled code is optimised, not what it computes (no
fast-math either way); the experiments themselves run with XLA's defaults. Set
SKEWFIT_TEST_XLA_DEFAULTS=1 to run the tests with the defaults too.
"""

import os

if not os.environ.get("SKEWFIT_TEST_XLA_DEFAULTS"):
    flag = "--xla_backend_optimization_level=0"
    if flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
