"""The experiments' host loop refuses to start a fresh run over an existing one."""

import argparse

import jax.numpy as jnp
import pytest

from experiments import common
from skewfit_jax import checkpoint


def test_a_fresh_run_into_a_dir_with_checkpoints_stops_before_any_work(tmp_path):
    checkpoint.save_checkpoint(tmp_path / "checkpoints", 6, {"x": jnp.zeros(3)}, {"completed_chunks": 6})
    args = argparse.Namespace(out=str(tmp_path), resume=None)
    with pytest.raises(SystemExit, match=r"already holds a run \(checkpoint after 6 chunks.*--resume"):
        common.run(None, args, {})  # task=None: it must stop before touching the task
    assert not (tmp_path / "args.json").exists()  # the old run's args are not overwritten


def test_a_fresh_run_into_an_empty_dir_passes_the_check(tmp_path):
    common.refuse_to_overwrite_a_run(str(tmp_path / "new"))
    (tmp_path / "checkpoints").mkdir()
    common.refuse_to_overwrite_a_run(str(tmp_path))  # an empty checkpoints folder holds no run
