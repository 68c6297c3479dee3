"""`experiments.diagnostics.bench_learner`'s --xla-command-buffer: XLA_FLAGS set before the
backend starts, rejected after (in a fresh process: this one's backend is running)."""

import os
import subprocess
import sys

SCRIPT = """
import os
from experiments.diagnostics.bench_learner import set_xla_command_buffer
print(set_xla_command_buffer("FUSION,CUBLAS"))
import jax.numpy as jnp
print(float(jnp.ones(2).sum()))  # the backend starts, with the flag: XLA knows it on any backend
try:
    set_xla_command_buffer("")
except RuntimeError as error:
    print("refused:", error)
"""


def test_the_command_buffer_flag_replaces_an_earlier_one_and_is_refused_once_the_backend_runs():
    env = dict(os.environ, XLA_FLAGS="--xla_backend_optimization_level=0 --xla_gpu_enable_command_buffer=")
    result = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "--xla_backend_optimization_level=0 --xla_gpu_enable_command_buffer=FUSION,CUBLAS"
    assert lines[1] == "2.0"
    assert lines[2].startswith("refused: --xla-command-buffer=''") and "already started" in lines[2]
