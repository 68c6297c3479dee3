"""`experiments.diagnostics.density_precision`: bfloat16 against float32 in the density pass, as a user runs it."""

import json

import numpy as np
import pytest

from experiments.diagnostics import density_precision


def test_spearman_and_weight_comparison():
    a = np.array([3.0, 1.0, 2.0, 5.0])
    assert density_precision.spearman(a, a) == pytest.approx(1.0)
    assert density_precision.spearman(a, -a) == pytest.approx(-1.0)
    same = density_precision.compare(a, a)
    assert same["abs_difference_max"] == 0.0 and same["weights"]["-0.5"]["total_variation"] == 0.0
    shifted = density_precision.compare(a, a + 1.0)  # the same weights: p̂^alpha is normalised
    assert shifted["abs_difference_mean"] == pytest.approx(1.0)
    assert shifted["weights"]["-1.0"]["total_variation"] == pytest.approx(0.0, abs=1e-6)
    swapped = density_precision.compare(a, a[[1, 0, 2, 3]])
    assert swapped["spearman"] < 1.0 and swapped["weights"]["-1.0"]["total_variation"] > 0.01


def test_validation_names_the_flag(tmp_path):
    with pytest.raises(SystemExit):
        density_precision.main(["--out", str(tmp_path), "--latent-samples", "0"])


@pytest.mark.slow
def test_a_small_run_writes_the_comparison(tmp_path):
    summary = density_precision.main(["--out", str(tmp_path), "--envs", "2", "--steps", "10", "--goal-frames", "30",
                                      "--batches", "5", "--latent-samples", "2"])
    written = json.loads((tmp_path / "density_precision.json").read_text())
    assert written["estimators"] == json.loads(json.dumps(summary["estimators"]))
    assert written["images"] == {"random_policy": 20, "goal_space": 30}
    for row in written["estimators"].values():
        reduced, noise = row["bfloat16_vs_float32"], row["second_key_vs_float32"]
        assert 0.0 < reduced["abs_difference_max"] < noise["abs_difference_max"]
        assert reduced["spearman"] > 0.99 and set(row["pass_seconds"]) == {"float32", "bfloat16"}
