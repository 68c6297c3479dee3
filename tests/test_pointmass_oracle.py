"""The point-mass oracle experiment end to end, CPU-sized."""

import json
import math
import os

import jax
import numpy as np
import pytest

from experiments import pointmass_oracle
from skewfit_jax import oracle

SMALL = dict(num_states=1000, buffer_capacity=10_000, epochs_per_iteration=100, batch_size=250)


def test_skewfit_covers_more_of_the_corridor_than_mle():
    config = oracle.OracleConfig(**SMALL)
    problem = pointmass_oracle.corridor_problem()
    carry = oracle.init_grid(jax.random.key(0), [-0.5, 0.0], 2, config, problem)
    carry, out = oracle.make_run_chunk(config, problem, 8)(carry)
    entropy = np.asarray(out.visited_entropy)  # [alpha, seed, iteration]
    assert np.all(np.asarray(out.nonfinite_log_density) == 0)
    # Both start from the same corner model, so iteration 0 is identical.
    np.testing.assert_allclose(entropy[0, :, 0], entropy[1, :, 0], atol=1e-5)
    skewfit_final, mle_final = entropy[0, :, -1].mean(), entropy[1, :, -1].mean()
    assert skewfit_final > mle_final + 1.0, (skewfit_final, mle_final)


@pytest.mark.slow
def test_cli_writes_summary_csv_and_plots(tmp_path):
    out = tmp_path / "run"
    pointmass_oracle.main([
        "--out", str(out), "--iterations", "4", "--iterations-per-call", "2", "--seeds", "2",
        "--num-states", "500", "--buffer-capacity", "2000", "--epochs", "2", "--batch-size", "100",
    ])
    summary = json.loads((out / "summary.json").read_text())
    assert math.isclose(summary["max_entropy"], math.log(2700))
    assert summary["iterations"] == 4 and summary["seeds"] == 2
    assert set(summary["entropy"]) == {"skewfit", "mle"}
    assert all(len(v) == 4 for v in summary["entropy"].values())
    assert summary["wall_seconds"] > 0
    rows = (out / "entropy.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4 * 2 * 2
    for name in ("entropy.png", "visited_states.png"):
        assert os.path.getsize(out / name) > 10_000


@pytest.mark.parametrize("argv, message", [
    (["--alpha", "0.5"], "outside the allowed range"),
    (["--iterations", "5", "--iterations-per-call", "2"], "multiple of"),
    (["--seeds", "0"], "--seeds=0"),
])
def test_cli_rejects_bad_arguments(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit):
        pointmass_oracle.parse_args(["--out", str(tmp_path)] + argv)
    assert message in capsys.readouterr().err


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="buffer_capacity=2500 must be a multiple of num_states=1000"):
        oracle.OracleConfig(num_states=1000, buffer_capacity=2500, batch_size=100)
    with pytest.raises(ValueError, match="batch_size=600 must be <= num_states=500"):
        oracle.OracleConfig(num_states=500, buffer_capacity=1000, batch_size=600)
