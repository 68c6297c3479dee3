"""`python -m experiments.plot_results`: redraws a figure per run folder, smooths within seeds."""

import json
import os

import numpy as np
import pytest

from experiments import plot_results


def write_run(folder, rows):
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "metrics.jsonl"), "w") as f:
        f.write("".join(json.dumps(row) + "\n" for row in rows))


def door_rows():
    rows = []
    for step in range(0, 5001, 500):
        for alpha in (-0.5, 0.0):
            for seed in (0, 1):
                rows.append({"env_steps": step, "alpha": alpha, "seed": seed, "evaluated": True,
                             "final_angle_difference": float(step / 1000 + seed + (alpha == 0.0))})
    rows.append({"env_steps": 5500, "alpha": 0.0, "seed": 0, "evaluated": False})  # a pre-collection row
    return rows


def test_every_run_folder_becomes_a_figure(tmp_path):
    write_run(tmp_path / "door_a", door_rows())
    write_run(tmp_path / "pusher_b", [{"env_steps": 0, "alpha": -1.0, "seed": 0, "final_puck_distance": 0.1}])
    (tmp_path / "not_a_run").mkdir()
    drawn = plot_results.main([str(tmp_path)])
    assert [d["task"] for d in drawn] == ["door", "pusher"]
    for d in drawn:
        with open(d["figure"], "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_smoothing_is_a_trailing_mean_within_each_seed():
    series = plot_results.curves(door_rows(), "final_angle_difference", smooth_epochs=2)  # window 1,000 steps
    steps, values = series[-0.5]
    assert steps.tolist() == list(range(0, 5001, 500)) and values.shape == (2, 11)
    raw = steps / 1000.0
    np.testing.assert_allclose(values[0, 1:], (raw[1:] + raw[:-1]) / 2)  # the last two evaluations
    np.testing.assert_allclose(values[1], values[0] + 1.0)  # seeds are not mixed
    unsmoothed = plot_results.curves(door_rows(), "final_angle_difference")[-0.5][1]
    np.testing.assert_allclose(unsmoothed[0], raw)


def test_release_references_sit_on_the_env_step_axis():
    assert plot_results.release_epoch_end(0) == 10_500  # the 10K pre-collection, then epoch 0
    assert plot_results.REFERENCES["pusher"]["points"][2] == (60_500, 0.055)


def test_an_empty_directory_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        plot_results.main([str(tmp_path)])
